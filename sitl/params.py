"""Declared parameters of the simulated world: airframe truth (``SIM_``) and sensors (``SENS_``).

The values describe a 1.5 kg multi-tilt tricopter with 0.30 m arms and 10-inch propellers;
``docs/airframe.md`` says where each number comes from. The flight software keeps its own copy
of what it believes the airframe is (``onboard.params``); by default the two agree.
"""

from __future__ import annotations

from tiltswarm.airframe import GRAVITY_M_S2
from tiltswarm.params import Ordering, ParamSpec, ParamTable

__all__ = ["GRAVITY_M_S2", "SIM_ALIASES", "noiseless_sensor_params", "sensor_params", "sim_params"]

SIM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("SIM_MASS", 1.5, 0.05, 100.0, "kg", "vehicle mass m"),
    ParamSpec("SIM_JXX", 0.030, 1e-5, 10.0, "kg m^2", "roll inertia J_x"),
    ParamSpec("SIM_JYY", 0.031, 1e-5, 10.0, "kg m^2", "pitch inertia J_y"),
    ParamSpec("SIM_JZZ", 0.059, 1e-5, 10.0, "kg m^2", "yaw inertia J_z"),
    ParamSpec("SIM_ARM", 0.30, 0.02, 5.0, "m", "arm length l0"),
    ParamSpec("SIM_KT", 1.2e-5, 1e-9, 1e-2, "N/(rad/s)^2", "rotor thrust constant k_t"),
    ParamSpec("SIM_KD", 1.9e-7, 0.0, 1e-3, "N m/(rad/s)^2", "rotor drag-torque constant k_d"),
    ParamSpec("SIM_W_MIN", 150.0, 0.0, 10000.0, "rad/s", "lowest rotor speed when armed"),
    ParamSpec("SIM_W_MAX", 1100.0, 1.0, 10000.0, "rad/s", "highest rotor speed"),
    ParamSpec("SIM_MOT_TAU", 0.04, 0.001, 1.0, "s", "rotor-speed time constant"),
    ParamSpec("SIM_TILT_MAX", 0.785, 0.01, 1.57, "rad", "tilt-servo mechanical limit"),
    ParamSpec("SIM_TILT_RATE", 6.0, 0.1, 100.0, "rad/s", "tilt-servo slew-rate limit"),
    ParamSpec("SIM_TILT_TAU", 0.02, 0.001, 1.0, "s", "tilt-servo time constant"),
    ParamSpec("SIM_DRAG", 0.1, 0.0, 10.0, "N/(m/s)", "linear aerodynamic drag coefficient"),
    ParamSpec("SIM_WIND_N", 0.0, -30.0, 30.0, "m/s", "steady wind, north"),
    ParamSpec("SIM_WIND_E", 0.0, -30.0, 30.0, "m/s", "steady wind, east"),
    ParamSpec("SIM_WIND_D", 0.0, -10.0, 10.0, "m/s", "steady wind, down"),
    ParamSpec(
        "SIM_WIND_GUST", 0.0, 0.0, 30.0, "m/s", "1-cosine gust amplitude along the wind (0: none)"
    ),
    ParamSpec("SIM_WIND_GUST_T", 10.0, 0.1, 3600.0, "s", "mean quiet time between gusts"),
    ParamSpec("SIM_WIND_GUSTDUR", 2.0, 0.05, 60.0, "s", "duration of one gust"),
    ParamSpec(
        "SIM_WIND_TURB", 0.0, 0.0, 10.0, "m/s", "Dryden turbulence intensity, 1 sigma (0: off)"
    ),
    ParamSpec("SIM_WIND_TURB_L", 20.0, 1.0, 1000.0, "m", "Dryden turbulence length scale"),
    ParamSpec(
        "SIM_WIND_SEED", 0, 0, 2**31 - 1, "", "gust and turbulence seed (0: none)", integer=True
    ),
    ParamSpec("SIM_RATE_HZ", 400, 400, 10000, "Hz", "physics integration rate (RK4)", integer=True),
    ParamSpec("SIM_GROUND", 1, 0, 1, "", "1: ground plane at z = 0 (NED), 0: none", integer=True),
    ParamSpec("SIM_BAT_CAP", 3300.0, 1.0, 1e5, "mAh", "battery capacity"),
    ParamSpec("SIM_BAT_START", 100.0, 0.0, 100.0, "%", "battery charge at start"),
    ParamSpec("SIM_BAT_CELLS", 4, 1, 14, "", "battery cells in series", integer=True),
    ParamSpec("SIM_BAT_R", 0.02, 0.0, 1.0, "ohm", "battery internal resistance"),
    ParamSpec("SIM_MOT_EFF", 0.7, 0.1, 1.0, "", "motor + ESC efficiency"),
    ParamSpec("SIM_AVIONICS_W", 5.0, 0.0, 200.0, "W", "power drawn besides the rotors"),
)

SENS_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("SENS_POS_NSE", 0.003, 0.0, 10.0, "m", "position estimate noise (1 sigma)"),
    ParamSpec("SENS_VEL_NSE", 0.01, 0.0, 10.0, "m/s", "velocity estimate noise (1 sigma)"),
    ParamSpec("SENS_ATT_NSE", 0.002, 0.0, 1.0, "rad", "attitude estimate noise (1 sigma)"),
    ParamSpec("SENS_GYR_NSE", 0.005, 0.0, 10.0, "rad/s", "body-rate noise (1 sigma)"),
    ParamSpec("SENS_POS_BIAS", 0.0, 0.0, 10.0, "m", "position bias, drawn once (1 sigma)"),
    ParamSpec("SENS_ATT_BIAS", 0.0, 0.0, 1.0, "rad", "attitude bias, drawn once (1 sigma)"),
    ParamSpec("SENS_GYR_BIAS", 0.0, 0.0, 1.0, "rad/s", "body-rate bias, drawn once (1 sigma)"),
)

SIM_ORDERINGS = (Ordering("SIM_W_MIN", "SIM_W_MAX"),)

#: Longer names accepted for a declared parameter (a declared name has at most 16 characters,
#: MAVLink's ``param_id``): ``--param SIM_WIND_GUST_DUR=2`` sets ``SIM_WIND_GUSTDUR``.
SIM_ALIASES: dict[str, str] = {"SIM_WIND_GUST_DUR": "SIM_WIND_GUSTDUR"}


def sim_params(**overrides: float) -> ParamTable:
    """The simulated airframe's parameter table, with optional overrides by name (or by an
    alias of :data:`SIM_ALIASES`)."""
    named = {SIM_ALIASES.get(k, k): v for k, v in overrides.items()}
    return ParamTable(SIM_SPECS, named, SIM_ORDERINGS)


def sensor_params(**overrides: float) -> ParamTable:
    """The sensor model's parameter table, with optional overrides by name."""
    return ParamTable(SENS_SPECS, overrides)


def noiseless_sensor_params() -> ParamTable:
    """Sensors that report the true state exactly."""
    return ParamTable(SENS_SPECS, {s.name: 0.0 for s in SENS_SPECS})
