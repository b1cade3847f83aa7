"""One vehicle step in one compiled call: sensor estimate, SMC, allocation and physics fused.

Consumes: a :class:`~sitl.physics.TricopterPhysics`, a :class:`~sitl.sensors.SensorModel`
and a :class:`~onboard.flight_controller.FlightController`, all built with ``jit=True``.
Publishes: :class:`FusedVehicle` - their state gathered into one float64 buffer (``B_*``) and
their constants into another (``K_*``), the components left working on views of them, and
:meth:`FusedVehicle.run` stepping them by one call of :func:`vehicle_step`. The Python objects
(:class:`~onboard.estimate.StateEstimate`, :class:`~onboard.flight_controller.ActuatorCommand`)
are built from the buffer only when asked.

A numba call costs about 0.1 us per array argument, which is why the state travels as two
arrays and not as the dozen the components own: the fused step costs a few us where the
separate calls cost several times that.
"""

from __future__ import annotations

import numpy as np

from onboard.allocation import A_SIZE, R_SIZE
from onboard.estimate import StateEstimate
from onboard.flight_controller import ActuatorCommand, FlightController, command_from, fc_kernel
from onboard.smc import G_SIZE, I_SIZE, O_SIZE, SP_SIZE
from sitl.physics import (
    PC_DT,
    PC_SIZE,
    PM_SIZE,
    PM_WIND,
    STATE_SIZE,
    TricopterPhysics,
    physics_step,
)
from sitl.sensors import EST_SIZE, SC_SIZE, SensorModel, estimate_kernel
from tiltswarm.jit import direct, entry

#: The state buffer: ``(owner, attribute, size)`` in order; the ``B_*`` offsets follow.
STATE_LAYOUT = (
    ("physics", "_x", STATE_SIZE),
    ("physics", "_act", 6),
    ("physics", "_pm", PM_SIZE),
    ("smc", "_est", EST_SIZE),
    ("fc", "_sp", SP_SIZE),
    ("smc", "_integ", I_SIZE),
    ("smc", "_out", O_SIZE),
    ("allocator", "_out", R_SIZE),
    (None, "cmd", 6),  # the actuator commands held over the physics step (rotor, tilt)
)
#: The constants buffer, likewise (``K_*``).
CONST_LAYOUT = (
    ("physics", "_pc", PC_SIZE),
    ("sensors", "_sc", SC_SIZE),
    ("smc", "_g", G_SIZE),
    ("allocator", "_ac", A_SIZE),
)


def _offsets(layout) -> list[int]:
    out, at = [], 0
    for _, _, n in layout:
        out.append(at)
        at += n
    return [*out, at]


B_X, B_ACT, B_PM, B_EST, B_SP, B_INTEG, B_SMC, B_ALLOC, B_CMD, B_SIZE = _offsets(STATE_LAYOUT)
K_PC, K_SENS, K_GAINS, K_ALLOC, K_SIZE = _offsets(CONST_LAYOUT)

#: :func:`vehicle_step` modes, or-ed: a fresh estimate, a control tick, a physics step
ESTIMATE, CONTROL, PHYSICS = 1, 2, 4


@entry(example=lambda: (np.zeros(B_SIZE), np.zeros(K_SIZE), np.zeros((256, 12)), 0, 0.0, 0))
def vehicle_step(buf, kon, noise, row: int, t: float, mode: int) -> None:
    """What ``mode`` asks, in this order: the estimate of the true state at time ``t`` (with
    row ``row`` of the noise block ``noise``), the flight controller's tick on the estimate
    in the buffer (its commands become the held commands), one physics step with the held
    commands. ``buf``: the state (``B_*``), ``kon``: the constants (``K_*``)."""
    x = buf[B_X : B_X + STATE_SIZE]
    est = buf[B_EST : B_EST + EST_SIZE]
    if mode & ESTIMATE:
        estimate_kernel(t, x, kon[K_SENS : K_SENS + SC_SIZE], noise, row, est)
    if mode & CONTROL:
        alloc_out = buf[B_ALLOC : B_ALLOC + R_SIZE]
        fc_kernel(
            est,
            buf[B_SP : B_SP + SP_SIZE],
            buf[B_INTEG : B_INTEG + I_SIZE],
            kon[K_GAINS : K_GAINS + G_SIZE],
            kon[K_ALLOC : K_ALLOC + A_SIZE],
            buf[B_SMC : B_SMC + O_SIZE],
            alloc_out,
        )
        for i in range(6):
            buf[B_CMD + i] = alloc_out[i]
    if mode & PHYSICS:
        physics_step(
            x,
            buf[B_ACT : B_ACT + 6],
            buf[B_PM : B_PM + PM_SIZE],
            kon[K_PC : K_PC + PC_SIZE],
            buf[B_CMD : B_CMD + 3],
            buf[B_CMD + 3 : B_CMD + 6],
        )


@entry(
    example=lambda: (
        np.zeros(B_SIZE),
        np.zeros(K_SIZE),
        np.zeros((256, 12)),
        0,
        0,
        0,
        1,
        np.zeros((0, 3)),
        0,
    )
)
def vehicle_steps(buf, kon, noise, row: int, step0: int, n: int, divisor: int, wind, mode: int):
    """``n`` physics steps from step number ``step0``, with ``mode``'s control tick (estimate
    and control, or control alone on a frozen estimate) at every step number that
    ``divisor`` divides. Tick estimates read the noise rows from ``row`` on; ``wind`` (n, 3)
    is the air velocity of each step, or (0, 3) to keep the one in the buffer. Returns the
    next unused noise row."""
    dt = kon[K_PC + PC_DT]
    for j in range(n):
        s = step0 + j
        if wind.shape[0] > 0:
            for i in range(3):
                buf[B_PM + PM_WIND + i] = wind[j, i]
        if s % divisor == 0:
            vehicle_step(buf, kon, noise, row, s * dt, mode | PHYSICS)
            if mode & ESTIMATE:
                row += 1
        else:
            vehicle_step(buf, kon, noise, row, s * dt, PHYSICS)
    return row


class FusedVehicle:
    """The components' state in two buffers and the fused step over them.

    After construction the components work on views of :attr:`buf` and :attr:`kon` (their
    own methods still work, and see what the fused step did, and the other way round). Their
    constants change in place (``configure``), so a parameter change reaches the fused step.

    :class:`~sitl.vehicle.VehicleSim` runs ``ESTIMATE | CONTROL | PHYSICS`` in one call. A loop
    with work of its own between the estimate and the control (the SITL process: commander,
    perturbations, telemetry and log read the estimate and the state before the step) calls
    the parts, each one call::

        f = FusedVehicle(physics, sensors, fc)   # once, the three built with jit=True
        # a control tick, at physics.time_s:
        f.run(ESTIMATE)                # or ESTIMATE | CONTROL when nothing runs between
        est = f.estimate()             # the StateEstimate (the frozen one while frozen)
        fc.setpoint = sp               # (the commander, as today)
        f.run(CONTROL)                 # fc's tick on the estimate; its commands are held
        cmd = f.command()              # the ActuatorCommand, when it is needed
        f.hold(w, a)                   # instead of CONTROL: other commands (a blind descent,
                                       # zeros while no setpoint)
        # every step, after the tick's bookkeeping:
        f.run(PHYSICS)                 # the wind, the step count and the time advance here
    """

    def __init__(
        self, physics: TricopterPhysics, sensors: SensorModel, fc: FlightController
    ) -> None:
        if not (physics.jit and sensors.jit and fc.jit and fc.allocator.jit):
            raise ValueError("a fused vehicle needs components built with jit=True")
        self.physics, self.sensors, self.fc = physics, sensors, fc
        owners = {
            "physics": physics,
            "sensors": sensors,
            "fc": fc,
            "smc": fc.smc,
            "allocator": fc.allocator,
        }
        self.buf = np.zeros(B_SIZE)
        self.kon = np.zeros(K_SIZE)
        for arr, layout in ((self.buf, STATE_LAYOUT), (self.kon, CONST_LAYOUT)):
            at = 0
            for owner, attr, n in layout:
                view = arr[at : at + n]
                if owner is not None:
                    obj = owners[owner]
                    view[:] = getattr(obj, attr)
                    setattr(obj, attr, view)
                at += n
        physics._bind_views()
        self.cmd = self.buf[B_CMD : B_CMD + 6]
        self.est = self.buf[B_EST : B_EST + EST_SIZE]
        self._kernel = direct(vehicle_step, self.buf, self.kon, sensors._block, 0, 0.0, 0)
        self._no_wind = np.zeros((0, 3))
        self._steps = direct(
            vehicle_steps, self.buf, self.kon, sensors._block, 0, 0, 0, 1, self._no_wind, 0
        )

    def run(self, mode: int) -> None:
        """One call of :func:`vehicle_step` (``ESTIMATE | CONTROL | PHYSICS`` or a part).

        A fresh estimate draws the next noise row; with the sensors frozen the frozen
        estimate stands in. A physics step advances the wind first and the clock after.
        """
        ph, sens = self.physics, self.sensors
        row = 0
        if mode & ESTIMATE:
            if sens.frozen is not None:
                self.est[:] = sens.frozen
                mode &= ~ESTIMATE
            elif sens._noisy:  # SensorModel.noise_row, inline
                row = sens._next
                if row < len(sens._block):
                    sens._next = row + 1
                else:
                    row = sens.noise_row()
        if mode & PHYSICS:
            if ph.wind is not None:
                ph.next_wind()
            self._kernel(self.buf, self.kon, sens._block, row, ph.time_s, mode)
            ph.steps += 1
            ph.time_s = ph.steps * ph.dt
        else:
            self._kernel(self.buf, self.kon, sens._block, row, ph.time_s, mode)

    def steps(self, n: int, divisor: int) -> None:
        """``n`` physics steps with a control tick (estimate and control) at every step number
        that ``divisor`` divides, in as few calls of :func:`vehicle_steps` as the noise block
        and the wind allow: the same as ``n`` calls of :meth:`run`, without the Python between
        them."""
        ph, sens = self.physics, self.sensors
        while n > 0:
            s0 = ph.steps
            m = n
            mode = ESTIMATE | CONTROL
            if sens.frozen is not None:
                self.est[:] = sens.frozen
                mode = CONTROL
            elif sens._noisy:
                if sens._next >= len(sens._block):
                    sens.noise_row()
                    sens._next = 0
                left = len(sens._block) - sens._next
                first = -(-s0 // divisor) * divisor  # the first tick at or after s0
                m = min(n, first + left * divisor - s0)
            w = ph.wind
            wind = np.array([w.step() for _ in range(m)]) if w is not None else self._no_wind
            row = self._steps(
                self.buf, self.kon, sens._block, sens._next, s0, m, divisor, wind, mode
            )
            if mode & ESTIMATE and sens._noisy:
                sens._next = row
            if w is not None:
                self.buf[B_PM + PM_WIND : B_PM + PM_WIND + 3] = wind[-1]
            ph.steps = s0 + m
            ph.time_s = ph.steps * ph.dt
            n -= m

    def estimate(self) -> StateEstimate:
        """The estimate in the buffer (the last one computed, or the frozen one)."""
        return StateEstimate(*self.est.tolist())

    def command(self) -> ActuatorCommand:
        """The flight controller's last tick, as :meth:`FlightController.update` returns it."""
        b = self.buf
        return command_from(b[B_SMC : B_SMC + O_SIZE], b[B_ALLOC : B_ALLOC + R_SIZE])

    def hold(self, rotor_cmd_rad_s, tilt_cmd_rad) -> None:
        """Hold other commands over the next physics steps (a blind descent, rotors off)."""
        c = self.cmd
        c[0], c[1], c[2] = rotor_cmd_rad_s
        c[3], c[4], c[5] = tilt_cmd_rad
