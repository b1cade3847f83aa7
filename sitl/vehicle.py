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

from onboard.flight_controller import ActuatorCommand, FlightController
from onboard.setpoint import Setpoint6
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
    """Physics + sensor model + :class:`~onboard.flight_controller.FlightController`."""

    def __init__(
        self,
        sim: ParamTable | None = None,
        sensors: ParamTable | None = None,
        onboard: ParamTable | None = None,
        seed: int = 0,
        state: RigidBodyState | None = None,
    ) -> None:
        self.physics = TricopterPhysics(sim, state)
        self.sensors = SensorModel(sensors, seed=seed)
        self.fc = FlightController(onboard)
        rate = self.physics.rate_hz
        if rate % self.fc.rate_hz != 0:
            raise ParamError(f"SMC_RATE_HZ = {self.fc.rate_hz} must divide SIM_RATE_HZ = {rate}")
        self.control_divisor = rate // self.fc.rate_hz
        self.command: ActuatorCommand | None = None
        self.estimate = None

    @property
    def time_s(self) -> float:
        return self.physics.time_s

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
        ph = self.physics
        if ph.steps % self.control_divisor == 0 or self.command is None:
            self._tick()
        ph.step(self.command.rotor_speed_rad_s, self.command.tilt_rad)

    def _tick(self) -> None:
        """The flight controller's tick: read the sensors, command the actuators."""
        self.estimate = self.sensors.estimate(self.physics.time_s, self.physics._s)
        self.command = self.fc.update(self.estimate)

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
        ph, fc = self.physics, self.fc
        if reference is not None and not callable(reference):
            fc.set_setpoint(reference)
        for _ in range(n_steps):
            if ph.steps % div == 0:
                if callable(reference):
                    fc.set_setpoint(reference(ph.time_s))
                self._tick()
                s = ph._s
                t.append(ph.time_s)
                out.append((s[0], s[1], s[2], *euler_from_quat(s[6], s[7], s[8], s[9])))
                ref.append(fc.setpoint.values6)
                rotor.append(tuple(ph.actuators.rotor_speed_rad_s))
                tilt.append(tuple(ph.actuators.tilt_rad))
                sat.append(self.command.allocation.saturated)
            ph.step(self.command.rotor_speed_rad_s, self.command.tilt_rad)
        return FlightRecord(
            np.array(t),
            np.array(out).reshape(-1, 6),
            np.array(ref).reshape(-1, 6),
            np.array(rotor).reshape(-1, 3),
            np.array(tilt).reshape(-1, 3),
            np.array(sat, dtype=bool),
        )
