"""One simulated vehicle: physics, sensors and the onboard flight software on one clock.

Consumes: a reference (a :class:`~onboard.setpoint.Setpoint6`, or a function of simulation
time returning one).
Publishes: :class:`FlightRecord` time histories of the true output, reference and actuators.

The physics steps at ``SIM_RATE_HZ``; the flight controller runs every
``SIM_RATE_HZ / SMC_RATE_HZ`` physics steps (an integer), reading the sensor model's estimate
and holding its actuator commands until its next tick - one clock for both.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from onboard.allocation import allocation_saturated
from onboard.estimate import StateEstimate
from onboard.flight_controller import ActuatorCommand, FlightController
from onboard.setpoint import Setpoint6
from sitl.fused import CONTROL, ESTIMATE, PHYSICS, FusedVehicle
from sitl.physics import RigidBodyState, TricopterPhysics
from sitl.sensors import SensorModel
from tiltswarm.params import ParamError, ParamTable
from tiltswarm.rotation import euler_from_quat

Reference = Callable[[float], Setpoint6]


@dataclass(frozen=True)
class FlightRecord:
    """Time histories sampled at the control ticks.

    ``t_s`` (N,); ``output`` (N, 6) true ``(x, y, z, phi, theta, psi)`` [m, rad];
    ``reference`` (N, 6) the setpoint in force; ``rotor_speed_rad_s`` (N, 3);
    ``tilt_rad`` (N, 3); ``saturated`` (N,) allocator saturation flags.
    """

    t_s: np.ndarray
    output: np.ndarray
    reference: np.ndarray
    rotor_speed_rad_s: np.ndarray
    tilt_rad: np.ndarray
    saturated: np.ndarray

    @property
    def error(self) -> np.ndarray:
        """Output minus reference, (N, 6); the yaw column wrapped to [-pi, pi)."""
        e = self.output - self.reference
        e[:, 5] = (e[:, 5] + np.pi) % (2 * np.pi) - np.pi
        return e


class VehicleSim:
    """Physics + sensor model + :class:`~onboard.flight_controller.FlightController`.

    ``jit`` (default): every step is one compiled call (:class:`sitl.fused.FusedVehicle`);
    ``jit=False`` runs the same kernels as plain Python - the same flight, sample for sample.
    """

    def __init__(
        self,
        sim: ParamTable | None = None,
        sensors: ParamTable | None = None,
        onboard: ParamTable | None = None,
        seed: int = 0,
        state: RigidBodyState | None = None,
        jit: bool = True,
    ) -> None:
        self.physics = TricopterPhysics(sim, state, jit=jit)
        self.sensors = SensorModel(sensors, seed=seed, jit=jit)
        self.fc = FlightController(onboard, jit=jit)
        rate = self.physics.rate_hz
        if rate % self.fc.rate_hz != 0:
            raise ParamError(f"SMC_RATE_HZ = {self.fc.rate_hz} must divide SIM_RATE_HZ = {rate}")
        self.control_divisor = rate // self.fc.rate_hz
        #: the fused compiled step, None in a plain run
        self.fused: FusedVehicle | None = None
        if self.physics.jit:
            self.fused = FusedVehicle(self.physics, self.sensors, self.fc)
            self.step = self._fused_stepper()  # type: ignore[method-assign]
        self.jit = self.fused is not None
        self._command: ActuatorCommand | None = None
        self._estimate: StateEstimate | None = None
        self._ticked = False  # a fused tick ran since the objects were last built

    @property
    def time_s(self) -> float:
        return self.physics.time_s

    @property
    def command(self) -> ActuatorCommand | None:
        """The flight controller's last output (None before its first tick)."""
        if self._ticked:
            self._refresh()
        return self._command

    @property
    def estimate(self) -> StateEstimate | None:
        """The estimate of the last control tick (None before the first)."""
        if self._ticked:
            self._refresh()
        return self._estimate

    def _refresh(self) -> None:
        f = self.fused
        self._command = f.command()
        fr = self.sensors.frozen
        self._estimate = fr if fr is not None else f.estimate()
        self._ticked = False

    def hover_at(self, north_m: float, east_m: float, down_m: float, yaw_rad: float = 0.0) -> None:
        """Place the vehicle armed and in trimmed hover at a point, holding it."""
        ph = self.physics
        ph.state = RigidBodyState.at(north_m, east_m, down_m, yaw_rad=yaw_rad)
        ph.armed = True
        ph.on_ground = False
        w, a = ph.hover_rotor_speed_rad_s, ph.hover_tilt_rad
        ph.actuators.rotor_speed_rad_s[:] = [w, w, w]
        ph.actuators.tilt_rad[:] = [a, a, a]
        self.fc.set_setpoint(Setpoint6(north_m, east_m, down_m, yaw_rad=yaw_rad))

    def step(self) -> None:
        """One physics step, with a control tick first when one is due."""
        f = self.fused
        if f is not None:
            if self.physics.steps % self.control_divisor == 0 or (
                self._command is None and not self._ticked
            ):
                self._ticked = True
                f.run(ESTIMATE | CONTROL | PHYSICS)
            else:
                f.run(PHYSICS)
            return
        ph = self.physics
        if ph.steps % self.control_divisor == 0 or self._command is None:
            self._tick()
        ph.step(self._command.rotor_speed_rad_s, self._command.tilt_rad)

    def _fused_stepper(self) -> Callable[[], None]:
        """:meth:`step` for the fused vehicle, with everything it reads bound once: the Python
        around the compiled call is most of what is left of a step's cost."""
        f, ph, sens = self.fused, self.physics, self.sensors
        kernel, buf, kon, est = f._kernel, f.buf, f.kon, f.est
        div, dt = self.control_divisor, ph.dt
        tick_mode = ESTIMATE | CONTROL | PHYSICS
        noisy = sens._noisy  # fixed at construction
        started = False

        def step() -> None:
            """One physics step, with a control tick first when one is due."""
            nonlocal started
            s = ph.steps
            row = 0
            block = sens._block
            if s % div == 0 or (not started and self._command is None and not self._ticked):
                started = self._ticked = True
                mode = tick_mode
                if sens.frozen is not None:
                    est[:] = sens.frozen
                    mode = CONTROL | PHYSICS
                elif noisy:  # SensorModel.noise_row, inline
                    row = sens._next
                    if row < len(block):
                        sens._next = row + 1
                    else:
                        row = sens.noise_row()
                        block = sens._block
            else:
                mode = PHYSICS
            if ph.wind is not None:
                ph.next_wind()
            kernel(buf, kon, block, row, s * dt, mode)
            s += 1
            ph.steps = s
            ph.time_s = s * dt

        return step

    def steps(self, n: int) -> None:
        """``n`` calls of :meth:`step`; compiled, in one call (or a few: one per noise block)."""
        f = self.fused
        if f is None or n <= 0:
            for _ in range(n):
                self.step()
            return
        if self._command is None and not self._ticked:
            self.step()  # the first tick, due whatever the step number
            n -= 1
        f.steps(n, self.control_divisor)
        self._ticked = True

    def _tick(self) -> None:
        """The flight controller's tick: read the sensors, command the actuators."""
        if self.fused is not None:
            self.fused.run(ESTIMATE | CONTROL)
            self._ticked = True
            return
        self._estimate = self.sensors.estimate(self.physics.time_s, self.physics._x)
        self._command = self.fc.update(self._estimate)

    def run(
        self, duration_s: float, reference: Reference | Setpoint6 | None = None
    ) -> FlightRecord:
        """Fly for ``duration_s`` seconds; ``reference`` is re-evaluated at every control tick."""
        n_steps = round(duration_s * self.physics.rate_hz)
        div = self.control_divisor
        t: list[float] = []
        out: list[tuple[float, ...]] = []
        ref: list[tuple[float, ...]] = []
        rotor: list[tuple[float, ...]] = []
        tilt: list[tuple[float, ...]] = []
        sat: list[bool] = []
        ph, fc, f = self.physics, self.fc, self.fused
        if reference is not None and not callable(reference):
            fc.set_setpoint(reference)
        for _ in range(n_steps):
            if ph.steps % div == 0:
                if callable(reference):
                    fc.set_setpoint(reference(ph.time_s))
                s = ph._s
                t.append(ph.time_s)
                out.append((s[0], s[1], s[2], *euler_from_quat(s[6], s[7], s[8], s[9])))
                ref.append(fc.setpoint.values6)
                act = ph._act
                a = act if type(act) is list else act.tolist()
                rotor.append((a[0], a[1], a[2]))
                tilt.append((a[3], a[4], a[5]))
                if f is not None:
                    f.run(ESTIMATE | CONTROL | PHYSICS)
                    self._ticked = True
                    sat.append(allocation_saturated(fc.allocator._out))
                    continue
                self._tick()
                sat.append(self._command.allocation.saturated)
            if f is not None:
                f.run(PHYSICS)
            else:
                ph.step(self._command.rotor_speed_rad_s, self._command.tilt_rad)
        return FlightRecord(
            np.array(t),
            np.array(out).reshape(-1, 6),
            np.array(ref).reshape(-1, 6),
            np.array(rotor).reshape(-1, 3),
            np.array(tilt).reshape(-1, 3),
            np.array(sat, dtype=bool),
        )
