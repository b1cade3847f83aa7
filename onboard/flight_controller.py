"""The onboard control core: setpoint guard, sliding-mode controller and tilt allocator.

Consumes: :class:`~onboard.estimate.StateEstimate` (each control tick) and
:class:`~onboard.setpoint.Setpoint6` (whenever a new reference arrives).
Publishes: :class:`ActuatorCommand` - rotor-speed and tilt commands with the SMC and
allocation reports behind them.

Pure: the caller owns the clock and calls :meth:`FlightController.update` at
``SMC_RATE_HZ``. The mode and failsafe state machine and the MAVLink surface wrap this core.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from onboard.allocation import (
    A_SIZE,
    R_SIZE,
    AllocationResult,
    Allocator,
    allocate_kernel,
    allocation_result,
)
from onboard.estimate import StateEstimate
from onboard.params import onboard_params
from onboard.setpoint import Setpoint6
from onboard.smc import (
    EST_SIZE,
    G_SIZE,
    I_SIZE,
    O_SIZE,
    SP_SIZE,
    SlidingModeController,
    SmcOutput,
    setpoint_array,
    smc_kernel,
    smc_output,
)
from tiltswarm.airframe import GRAVITY_M_S2
from tiltswarm.jit import entry, kernel, pick
from tiltswarm.params import ParamTable


class ActuatorCommand(NamedTuple):
    """Commands for the three rotors [rad/s] and the three tilt servos [rad]."""

    rotor_speed_rad_s: tuple[float, float, float]
    tilt_rad: tuple[float, float, float]
    allocation: AllocationResult
    smc: SmcOutput


@kernel
def fc_kernel(est, sp, integ, g, ac, smc_out, alloc_out) -> None:
    """One control tick on arrays: :func:`~onboard.smc.smc_kernel` then
    :func:`~onboard.allocation.allocate_kernel` on its wrench."""
    smc_kernel(est, sp, integ, g, smc_out)
    allocate_kernel(smc_out[0:6], ac, alloc_out)


@entry(
    example=lambda: tuple(
        np.zeros(n) for n in (EST_SIZE, SP_SIZE, I_SIZE, G_SIZE, A_SIZE, O_SIZE, R_SIZE)
    )
)
def fc_entry(est, sp, integ, g, ac, smc_out, alloc_out) -> None:
    """:func:`fc_kernel`, called from Python."""
    fc_kernel(est, sp, integ, g, ac, smc_out, alloc_out)


class FlightController:
    """SMC + allocation with a guard that keeps the last valid setpoint.

    ``jit``: run the tick compiled (:mod:`tiltswarm.jit`; the same numbers)."""

    def __init__(self, params: ParamTable | None = None, jit: bool = True) -> None:
        self.params = params if params is not None else onboard_params()
        self.smc = SlidingModeController(self.params, jit=jit)
        self.jit = self.smc.jit
        self.allocator = Allocator.from_params(self.params, jit=jit)
        new = self.smc._sp.copy if self.jit else None
        #: the setpoint in force as the kernels read it (``onboard.smc.SP_*``), in place
        self._sp = new() if new is not None else [0.0] * SP_SIZE
        self.setpoint = Setpoint6()
        self.rejected_setpoints = 0
        self.last_rejection: str | None = None
        self._tick = pick(fc_entry, self.jit)

    @property
    def setpoint(self) -> Setpoint6:
        return self._setpoint

    @setpoint.setter
    def setpoint(self, sp: Setpoint6) -> None:
        self._setpoint = sp
        self._sp[:] = setpoint_array(sp)

    @property
    def rate_hz(self) -> int:
        return int(self.params["SMC_RATE_HZ"])

    def set_param(self, name: str, value: float) -> float:
        """Change one parameter (validated) and reconfigure the controller and allocator."""
        v = self.params.set(name, value)
        self.smc.configure(self.params)
        self.allocator.configure_from_params(self.params)
        return v

    def set_airborne(self, airborne: bool) -> None:
        """Whether the vehicle is taking off or flying: the SMC's integral action runs only
        then and is reset on the ground (see :meth:`SlidingModeController.set_airborne`)."""
        self.smc.set_airborne(airborne)

    def set_setpoint(self, sp: Setpoint6) -> str | None:
        """Take a new setpoint. A setpoint with a NaN or infinite field is refused: the last
        valid one stays, the refusal is counted, and the reason is returned."""
        bad = sp.invalid_field()
        if bad is not None:
            self.rejected_setpoints += 1
            self.last_rejection = f"setpoint rejected: {bad} is not finite"
            return self.last_rejection
        self.setpoint = sp
        return None

    def blind_descent(self, descent_accel_m_s2: float = 0.5) -> ActuatorCommand:
        """Level, torque-free thrust a little below hover: how a vehicle whose estimate froze
        comes down (it cannot close any loop)."""
        m = self.params["SMC_MASS"]
        wrench = (0.0, 0.0, -m * (GRAVITY_M_S2 - descent_accel_m_s2), 0.0, 0.0, 0.0)
        alloc = self.allocator.allocate(wrench)
        smc = SmcOutput(wrench, (0.0,) * 6, (0.0,) * 6)
        return ActuatorCommand(alloc.rotor_speed_rad_s, alloc.tilt_rad, alloc, smc)

    def update(self, est: StateEstimate) -> ActuatorCommand:
        """One control tick."""
        smc, alloc = self.smc, self.allocator
        smc._est[:] = est
        self._tick(smc._est, self._sp, smc._integ, smc._g, alloc._ac, smc._out, alloc._out)
        return command_from(smc._out, alloc._out)


def command_from(smc_out, alloc_out) -> ActuatorCommand:
    """:class:`ActuatorCommand` from the kernels' output arrays (``onboard.smc.O_*``,
    ``onboard.allocation.R_*``)."""
    a = allocation_result(alloc_out)
    return ActuatorCommand(a.rotor_speed_rad_s, a.tilt_rad, a, smc_output(smc_out))
