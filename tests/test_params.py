import math

import pytest

from onboard.params import COMMANDER_SPECS, ONBOARD_SPECS, onboard_params
from sitl.params import SENS_SPECS, SIM_SPECS, sim_params
from sitl.physics import TricopterPhysics
from sitl.vehicle import VehicleSim
from tiltswarm.params import ParamError, ParamSpec, ParamTable


def test_every_name_fits_mavlink_and_is_prefixed():
    for spec in (*SIM_SPECS, *SENS_SPECS, *ONBOARD_SPECS, *COMMANDER_SPECS):
        assert len(spec.name) <= 16
        assert spec.name.split("_")[0] in {
            "SIM",
            "SENS",
            "SMC",
            "MIX",
            "FS",
            "FENCE",
            "TKO",
            "LND",
            "FD",
            "LOG",
        }
        assert spec.unit is not None


def test_paper_gains_are_the_defaults():
    """The paper's gains, except z's reaching gain: 3.5 (not 1.5) with the boundary layer
    widened with it (k / BL = 20 / s), so that a vehicle 0.7-1.3 x the believed mass lifts
    off and holds (docs/smc.md, tests/test_smc_integral.py)."""
    p = onboard_params()
    assert [p[f"SMC_{c}_LAM"] for c in ("X", "Y", "Z")] == [1.4, 1.4, 1.4]
    assert [p[f"SMC_{c}_LAM"] for c in ("ROLL", "PITCH", "YAW")] == [1.3, 1.3, 1.3]
    assert [p[f"SMC_{c}_K"] for c in ("X", "Y", "Z")] == [1.0, 1.0, 3.5]
    assert p["SMC_Z_K"] / p["SMC_Z_BL"] == pytest.approx(20.0)
    assert [p[f"SMC_{c}_K"] for c in ("ROLL", "PITCH", "YAW")] == [2.5, 2.5, 2.5]


@pytest.mark.parametrize("name", ["SIM_MASS", "SIM_JXX", "SIM_JYY", "SIM_JZZ"])
@pytest.mark.parametrize("value", [0.0, -1.0])
def test_non_positive_mass_or_inertia_fails_at_load_naming_the_range(name, value):
    with pytest.raises(ParamError) as err:
        TricopterPhysics(sim_params(**{name: value}))
    msg = str(err.value)
    spec = dict((s.name, s) for s in SIM_SPECS)[name]
    assert name in msg
    assert f"[{spec.minimum}, {spec.maximum}]" in msg


@pytest.mark.parametrize(
    ("lower", "upper", "make"),
    [("SIM_W_MIN", "SIM_W_MAX", sim_params), ("MIX_W_MIN", "MIX_W_MAX", onboard_params)],
)
def test_inverted_limits_fail_naming_both(lower, upper, make):
    with pytest.raises(ParamError) as err:
        make(**{lower: 900.0, upper: 800.0})
    assert lower in str(err.value) and upper in str(err.value)


@pytest.mark.parametrize("value", [math.nan, math.inf, "fast"])
def test_non_numbers_refused(value):
    with pytest.raises(ParamError, match="SMC_X_K"):
        onboard_params(SMC_X_K=value)


def test_unknown_parameter_refused():
    with pytest.raises(ParamError, match="SMC_NOPE"):
        onboard_params(SMC_NOPE=1.0)


def test_refused_update_leaves_table_unchanged():
    p = onboard_params()
    with pytest.raises(ParamError):
        p.update({"SMC_X_K": 2.0, "SMC_Y_K": -5.0})
    assert p["SMC_X_K"] == 1.0


def test_integer_parameters_take_whole_numbers():
    with pytest.raises(ParamError, match="whole"):
        sim_params(SIM_RATE_HZ=400.5)
    assert sim_params(SIM_RATE_HZ=800)["SIM_RATE_HZ"] == 800


def test_control_rate_must_divide_physics_rate():
    with pytest.raises(ParamError, match="SMC_RATE_HZ"):
        VehicleSim(onboard=onboard_params(SMC_RATE_HZ=300))


def test_spec_rejects_its_own_bad_declaration():
    with pytest.raises(ValueError):
        ParamSpec("A_VERY_LONG_PARAMETER_NAME", 1.0, 0.0, 2.0, "", "")
    with pytest.raises(ValueError):
        ParamSpec("X_A", 5.0, 0.0, 2.0, "", "")
    with pytest.raises(ValueError, match="twice"):
        ParamTable([ParamSpec("X_A", 1.0, 0.0, 2.0, "", "")] * 2)
