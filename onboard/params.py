"""Declared parameters of the flight software.

``SMC_`` - sliding-mode controller (eq. 15-17, 21-23): one sliding-surface slope ``LAM``
(lambda), one reaching gain ``K`` and one boundary-layer width ``BL`` per channel, the
airframe model the controller assumes, and the loop rate. The paper's gains are the defaults
except z's reaching gain: lambda = 1.4 (position), 1.3 (attitude); k = 1 (x, y), 2.5 (attitude);
z's k = 3.5 instead of the paper's 1.5, so that the switching gain alone lifts (and holds down) a
vehicle whose weight differs from ``SMC_MASS`` by up to 3.5 / 9.81 = 35 % (the paper's 1.5 covers
15 %; ``docs/smc.md``). The translational channels carry an integral term ``b' = I s`` on the
sliding variable (``SMC_<X|Y|Z>_I``, clamped to ``SMC_<X|Y|Z>_IMAX``), on in z by default: it
removes the steady offset that a wrong mass or a steady force leaves.

``MIX_`` - control allocation: the airframe geometry the allocator assumes and its limits.

The boundary-layer widths make every channel's reaching law linear inside the layer with a
corner at k / BL = 20 rad/s (``docs/smc.md``; z's BL = 0.175 keeps 3.5 / 0.175 = 20);
``BL = 0`` gives the pure ``sgn`` law.
"""

from __future__ import annotations

from tiltswarm.params import Ordering, ParamSpec, ParamTable

#: The six channels of the inner loop, in the order of the paper's output y = (xi, eta).
CHANNELS: tuple[str, ...] = ("X", "Y", "Z", "ROLL", "PITCH", "YAW")
_CHANNEL_UNITS = ("m", "m", "m", "rad", "rad", "rad")
_PAPER_LAMBDA = (1.4, 1.4, 1.4, 1.3, 1.3, 1.3)
_DEFAULT_K = (1.0, 1.0, 3.5, 2.5, 2.5, 2.5)
_DEFAULT_BL = (0.05, 0.05, 0.175, 0.125, 0.125, 0.125)
#: Integral gains and clamps of the translational channels (x, y, z): ``b' = I s``, |b| <= IMAX.
_DEFAULT_I = (0.0, 0.0, 8.0)
_DEFAULT_IMAX = (1.0, 1.0, 4.0)


def _channel_specs() -> list[ParamSpec]:
    specs: list[ParamSpec] = []
    for ch, unit, lam, k, bl in zip(
        CHANNELS, _CHANNEL_UNITS, _PAPER_LAMBDA, _DEFAULT_K, _DEFAULT_BL, strict=True
    ):
        name = ch.lower()
        specs += [
            ParamSpec(f"SMC_{ch}_LAM", lam, 0.01, 100.0, "1/s", f"{name} sliding-surface slope"),
            ParamSpec(f"SMC_{ch}_K", k, 0.0, 1000.0, f"{unit}/s^2", f"{name} reaching gain"),
            ParamSpec(
                f"SMC_{ch}_BL", bl, 0.0, 100.0, f"{unit}/s", f"{name} boundary-layer width (0: sgn)"
            ),
        ]
    for ch, ki, imax in zip(CHANNELS[:3], _DEFAULT_I, _DEFAULT_IMAX, strict=True):
        name = ch.lower()
        specs += [
            ParamSpec(
                f"SMC_{ch}_I",
                ki,
                0.0,
                100.0,
                "1/s^2",
                f"{name} integral gain on the sliding variable (0: no integral action)",
            ),
            ParamSpec(
                f"SMC_{ch}_IMAX",
                imax,
                0.0,
                20.0,
                "m/s^2",
                f"{name} integral clamp (largest acceleration bias it makes up)",
            ),
        ]
    return specs


ONBOARD_SPECS: tuple[ParamSpec, ...] = (
    *_channel_specs(),
    ParamSpec("SMC_MASS", 1.5, 0.05, 100.0, "kg", "mass the controller assumes"),
    ParamSpec("SMC_JXX", 0.030, 1e-5, 10.0, "kg m^2", "roll inertia the controller assumes"),
    ParamSpec("SMC_JYY", 0.031, 1e-5, 10.0, "kg m^2", "pitch inertia the controller assumes"),
    ParamSpec("SMC_JZZ", 0.059, 1e-5, 10.0, "kg m^2", "yaw inertia the controller assumes"),
    ParamSpec("SMC_ATT_MAX", 0.6, 0.0, 1.2, "rad", "roll / pitch setpoint limit"),
    ParamSpec(
        "SMC_FORCE_LAW",
        0,
        0,
        1,
        "",
        "0: exact force inversion of eq. 7; 1: eq. 21-23 as printed",
        integer=True,
    ),
    ParamSpec("SMC_RATE_HZ", 400, 50, 2000, "Hz", "onboard control-loop rate", integer=True),
    ParamSpec("MIX_ARM", 0.30, 0.02, 5.0, "m", "arm length l0 the allocator assumes"),
    ParamSpec("MIX_KT", 1.2e-5, 1e-9, 1e-2, "N/(rad/s)^2", "thrust constant k_t"),
    ParamSpec("MIX_KD", 1.9e-7, 0.0, 1e-3, "N m/(rad/s)^2", "drag-torque constant k_d"),
    ParamSpec("MIX_W_MIN", 150.0, 0.0, 10000.0, "rad/s", "lowest rotor speed commanded"),
    ParamSpec("MIX_W_MAX", 1100.0, 1.0, 10000.0, "rad/s", "highest rotor speed commanded"),
    ParamSpec("MIX_TILT_MAX", 0.785, 0.01, 1.57, "rad", "largest tilt commanded"),
)

ONBOARD_ORDERINGS = (Ordering("MIX_W_MIN", "MIX_W_MAX"),)


def onboard_params(**overrides: float) -> ParamTable:
    """The flight software's parameter table, with optional overrides by name."""
    return ParamTable(ONBOARD_SPECS, overrides, ONBOARD_ORDERINGS)


#: Commander (modes, failsafes, fault detection), battery and logging parameters.
COMMANDER_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec(
        "FS_GCS_ENABLE", 1, 0, 1, "", "1: ground-station heartbeat loss is a failsafe", integer=True
    ),
    ParamSpec(
        "FS_GCS_TIMEOUT",
        3.0,
        0.2,
        120.0,
        "s",
        "ground-station heartbeat lost this long -> failsafe hold",
    ),
    ParamSpec("FS_GCS_LAND_T", 5.0, 0.0, 600.0, "s", "failsafe hold this long -> land"),
    ParamSpec("FS_SP_TIMEOUT", 1.0, 0.05, 60.0, "s", "offboard setpoint lost this long -> hold"),
    ParamSpec("FS_BAT_LOW_PCT", 15.0, 0.0, 90.0, "%", "battery below this -> land"),
    ParamSpec("FENCE_ENABLE", 1, 0, 1, "", "1: clamp setpoints to the geofence box", integer=True),
    ParamSpec("FENCE_N_MIN", -200.0, -1e4, 1e4, "m", "geofence, lowest north"),
    ParamSpec("FENCE_N_MAX", 200.0, -1e4, 1e4, "m", "geofence, highest north"),
    ParamSpec("FENCE_E_MIN", -200.0, -1e4, 1e4, "m", "geofence, lowest east"),
    ParamSpec("FENCE_E_MAX", 200.0, -1e4, 1e4, "m", "geofence, highest east"),
    ParamSpec("FENCE_ALT_MAX", 60.0, 0.5, 1e4, "m", "geofence, highest altitude above home"),
    ParamSpec("TKO_ALT", 2.0, 0.3, 100.0, "m", "takeoff altitude when the command gives none"),
    ParamSpec("TKO_SPEED", 0.5, 0.05, 5.0, "m/s", "takeoff climb rate"),
    ParamSpec("LND_SPEED", 0.4, 0.05, 3.0, "m/s", "landing descent rate"),
    ParamSpec(
        "FD_ROTOR_TOL",
        150.0,
        10.0,
        5000.0,
        "rad/s",
        "rotor-speed feedback error that counts as a rotor failure",
    ),
    ParamSpec(
        "FD_TILT_TOL", 0.15, 0.01, 1.5, "rad", "tilt feedback error that counts as a stuck servo"
    ),
    ParamSpec("FD_TIME", 0.3, 0.02, 10.0, "s", "how long an actuator error must last"),
    ParamSpec("FD_EST_TIMEOUT", 0.2, 0.01, 10.0, "s", "estimate not updated -> sensor fault"),
    ParamSpec(
        "LOG_RATE_HZ",
        50,
        1,
        400,
        "Hz",
        "flight-log rate of setpoint / output / state",
        integer=True,
    ),
)

COMMANDER_ORDERINGS = (
    Ordering("FENCE_N_MIN", "FENCE_N_MAX"),
    Ordering("FENCE_E_MIN", "FENCE_E_MAX"),
)


def vehicle_params(**overrides: float) -> ParamTable:
    """Every parameter the vehicle's flight software exposes (PARAM protocol)."""
    return ParamTable(
        (*ONBOARD_SPECS, *COMMANDER_SPECS), overrides, (*ONBOARD_ORDERINGS, *COMMANDER_ORDERINGS)
    )
