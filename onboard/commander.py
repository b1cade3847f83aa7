"""Commander: arming, flight modes, failsafes and fault detection (pure, no I/O).

Consumes (each control tick): the state estimate, actuator commands and feedback (rotor
speeds from ESC telemetry, tilt angles from servo feedback), battery state, and the time of
the last ground-station heartbeat. Consumes (any time): arm / disarm / takeoff / land /
set-mode requests and offboard setpoints.
Publishes: the 6-DOF setpoint for the flight controller (or None: motors off), the mode,
``system_status`` and events (mode changes, failsafes, faults) for STATUSTEXT and the log.

Modes (``custom_mode`` of HEARTBEAT, see ``docs/sitl.md``):

======== ============================================================================
DISARMED motors off (the vehicle is disarmed)
TAKEOFF  climb at ``TKO_SPEED`` to the commanded altitude above the arming point, then HOLD
HOLD     hold the position (and yaw) the vehicle had when it entered HOLD
OFFBOARD track external 6-DOF setpoints; none for ``FS_SP_TIMEOUT`` -> HOLD
LAND     descend at ``LND_SPEED``; ground contact -> disarm
FAILSAFE hold after the ground-station heartbeat was lost; ``FS_GCS_LAND_T`` later -> LAND
======== ============================================================================

Failsafes: ground-station heartbeat lost for ``FS_GCS_TIMEOUT`` (armed, after a ground station
was seen) -> FAILSAFE; battery below ``FS_BAT_LOW_PCT`` -> LAND; geofence: setpoints clamped to
the box. Hardware faults (a rotor whose speed does not follow its command, a tilt servo that
does not follow, an estimate that stops updating) -> ``system_status`` EMERGENCY and LAND, as
well as the remaining actuators allow (paper Section 6.2).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import IntEnum

from onboard.estimate import StateEstimate
from onboard.setpoint import Setpoint6
from tiltswarm.params import ParamTable


class FlightMode(IntEnum):
    """``custom_mode`` values of the HEARTBEAT."""

    DISARMED = 0
    TAKEOFF = 1
    HOLD = 2
    OFFBOARD = 3
    LAND = 4
    FAILSAFE = 5


class SystemStatus(IntEnum):
    """Subset of MAV_STATE used by the vehicle (values are MAVLink's)."""

    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5
    EMERGENCY = 6


class Result(IntEnum):
    """Subset of MAV_RESULT (values are MAVLink's)."""

    ACCEPTED = 0
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


#: MAVLink's magic number for "force" in MAV_CMD_COMPONENT_ARM_DISARM param2.
FORCE_MAGIC = 21196.0

SEV_EMERGENCY, SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 0, 2, 4, 5, 6


@dataclass(frozen=True)
class Event:
    """Something the operator must hear about (STATUSTEXT) and the log must keep."""

    time_s: float
    kind: str  # mode | failsafe | fault | command | text
    text: str
    severity: int
    mode: FlightMode


@dataclass(frozen=True)
class Reply:
    """Answer to a request (becomes COMMAND_ACK)."""

    result: Result
    reason: str = ""


class Commander:
    """The vehicle's mode and failsafe state machine."""

    def __init__(self, params: ParamTable) -> None:
        self.params = params
        self.mode = FlightMode.DISARMED
        self.armed = False
        self.events: list[Event] = []
        self.time_s = 0.0
        self.est: StateEstimate | None = None
        self.hardware_fault: str | None = None
        self.failsafe: str | None = None
        self.gcs_seen = False
        self.last_gcs_heartbeat_s = -math.inf
        self.landed = True
        self.battery_pct = 100.0
        self._hold_sp: Setpoint6 | None = None
        self._offboard_sp: Setpoint6 | None = None
        self._offboard_time_s = -math.inf
        self._offboard_follow = (False, False, False)
        self._takeoff_target_down = 0.0
        self._takeoff_xy = (0.0, 0.0, 0.0)  # north, east, yaw
        self._takeoff_start = (0.0, 0.0)  # start time, start down
        self._land_start = (0.0, 0.0)
        self._failsafe_since = 0.0
        self._fence_breach = False
        self.fence_clamps = 0
        self._rotor_err_since = [None, None, None]
        self._tilt_err_since = [None, None, None]
        self._last_est_time = -math.inf
        self._est_stale_since: float | None = None
        self._blind_until: float | None = None
        self._ground_contact_since: float | None = None
        self.setpoint: Setpoint6 | None = None

    # ---------------------------------------------------------------- helpers
    def _emit(self, kind: str, text: str, severity: int = SEV_INFO) -> None:
        self.events.append(Event(self.time_s, kind, text, severity, self.mode))

    def _set_mode(self, mode: FlightMode, why: str = "") -> None:
        if mode == self.mode:
            return
        self.mode = mode
        est = self.est
        if mode in (FlightMode.HOLD, FlightMode.FAILSAFE) and est is not None:
            self._hold_sp = Setpoint6(est.north_m, est.east_m, est.down_m, yaw_rad=est.yaw_rad)
        if mode == FlightMode.LAND and est is not None:
            self._land_start = (self.time_s, est.down_m)
            self._hold_sp = Setpoint6(est.north_m, est.east_m, est.down_m, yaw_rad=est.yaw_rad)
            self._ground_contact_since = None
        text = f"mode {mode.name}" + (f": {why}" if why else "")
        self._emit("mode", text, SEV_NOTICE)

    def drain_events(self) -> list[Event]:
        ev, self.events = self.events, []
        return ev

    @property
    def system_status(self) -> SystemStatus:
        if self.hardware_fault:
            return SystemStatus.EMERGENCY
        if self.failsafe:
            return SystemStatus.CRITICAL
        return SystemStatus.ACTIVE if self.armed else SystemStatus.STANDBY

    @property
    def blind_descent(self) -> bool:
        """True while landing without a usable estimate (sensor fault)."""
        return self._blind_until is not None

    # ---------------------------------------------------------------- requests
    def request_arm(self, force: bool = False) -> Reply:
        if self.armed:
            return Reply(Result.ACCEPTED, "already armed")
        if not force:
            if self.hardware_fault:
                return Reply(Result.DENIED, f"hardware fault: {self.hardware_fault}")
            if not self.landed:
                return Reply(Result.DENIED, "not on the ground")
            if self.battery_pct < self.params["FS_BAT_LOW_PCT"]:
                return Reply(Result.DENIED, f"battery low ({self.battery_pct:.0f} %)")
            if self.est is None:
                return Reply(Result.DENIED, "no state estimate")
        self.armed = True
        self.failsafe = None
        self._set_mode(FlightMode.HOLD, "armed")
        self._emit("command", "armed", SEV_INFO)
        return Reply(Result.ACCEPTED)

    def request_disarm(self, force: bool = False) -> Reply:
        if not self.armed:
            return Reply(Result.ACCEPTED, "already disarmed")
        if not self.landed and not force:
            return Reply(Result.DENIED, "in the air (force with param2 = 21196)")
        self._disarm("disarm command" + (" (forced)" if force else ""))
        return Reply(Result.ACCEPTED)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._blind_until = None
        self._set_mode(FlightMode.DISARMED, why)
        self._emit("command", f"disarmed: {why}", SEV_INFO)

    def request_takeoff(self, altitude_m: float) -> Reply:
        if not self.armed:
            return Reply(Result.DENIED, "not armed")
        if self.hardware_fault:
            return Reply(Result.DENIED, f"hardware fault: {self.hardware_fault}")
        if self.mode == FlightMode.LAND or self.failsafe:
            return Reply(Result.DENIED, f"not while in {self.mode.name}")
        if not math.isfinite(altitude_m) or altitude_m <= 0.0:
            altitude_m = self.params["TKO_ALT"]
        if altitude_m > self.params["FENCE_ALT_MAX"]:
            return Reply(Result.DENIED, f"takeoff altitude {altitude_m} m above the geofence")
        est = self.est
        assert est is not None
        self._takeoff_target_down = -altitude_m
        self._takeoff_xy = (est.north_m, est.east_m, est.yaw_rad)
        self._takeoff_start = (self.time_s, est.down_m)
        self.mode = FlightMode.HOLD  # force a fresh transition
        self._set_mode(FlightMode.TAKEOFF, f"to {altitude_m:.2f} m")
        return Reply(Result.ACCEPTED)

    def request_land(self) -> Reply:
        if not self.armed:
            return Reply(Result.DENIED, "not armed")
        self._set_mode(FlightMode.LAND, "land command")
        return Reply(Result.ACCEPTED)

    def request_mode(self, mode: int) -> Reply:
        try:
            m = FlightMode(int(mode))
        except ValueError:
            return Reply(Result.DENIED, f"unknown custom mode {mode}")
        if m == self.mode:
            return Reply(Result.ACCEPTED)
        if m in (FlightMode.DISARMED, FlightMode.FAILSAFE):
            return Reply(Result.DENIED, f"{m.name} is not selectable")
        if not self.armed:
            return Reply(Result.DENIED, "not armed")
        if self.hardware_fault and m != FlightMode.LAND:
            return Reply(Result.DENIED, f"hardware fault: {self.hardware_fault}")
        if self.mode == FlightMode.LAND and self.failsafe and m != FlightMode.HOLD:
            return Reply(Result.DENIED, f"failsafe: {self.failsafe}")
        if m == FlightMode.TAKEOFF:
            return self.request_takeoff(math.nan)
        if m == FlightMode.OFFBOARD and not self._offboard_fresh():
            return Reply(Result.DENIED, "no offboard setpoint stream")
        if m == FlightMode.HOLD and self.failsafe and self.failsafe.startswith("battery"):
            return Reply(Result.DENIED, f"failsafe: {self.failsafe}")
        self.failsafe = None if m == FlightMode.HOLD else self.failsafe
        self._set_mode(m, "commanded")
        return Reply(Result.ACCEPTED)

    def offboard_setpoint(
        self, sp: Setpoint6, follow: tuple[bool, bool, bool] = (False, False, False)
    ) -> None:
        """Store an external setpoint (already validated); used in OFFBOARD.

        ``follow[i]``: position axis i was not given (velocity control on that axis): at each
        tick the setpoint takes the estimate's position there, so only the velocity and
        acceleration feed-forward act.
        """
        self._offboard_sp = sp
        self._offboard_follow = follow
        self._offboard_time_s = self.time_s

    def gcs_heartbeat(self) -> None:
        self.gcs_seen = True
        self.last_gcs_heartbeat_s = self.time_s
        if self.failsafe == "ground station lost":
            self.failsafe = None
            self._emit("failsafe", "ground station regained", SEV_NOTICE)

    def _offboard_fresh(self) -> bool:
        return (
            self._offboard_sp is not None
            and self.time_s - self._offboard_time_s <= self.params["FS_SP_TIMEOUT"]
        )

    # ---------------------------------------------------------------- each tick
    def tick(
        self,
        time_s: float,
        est: StateEstimate,
        rotor_cmd: tuple[float, ...] | None,
        rotor_meas: tuple[float, ...],
        tilt_cmd: tuple[float, ...] | None,
        tilt_meas: tuple[float, ...],
        battery_pct: float,
    ) -> Setpoint6 | None:
        """Advance to ``time_s``; returns the setpoint to fly, or None for motors off.
        Kept in one piece: the order of its checks is the failsafes' priority, read top to
        bottom."""
        p = self.params
        self.time_s = time_s
        self.battery_pct = battery_pct
        self._check_estimate(est)
        if self._est_stale_since is None:
            self.est = est
        est = self.est
        if self.armed:
            self._check_actuators(rotor_cmd, rotor_meas, tilt_cmd, tilt_meas)
            self._check_failsafes()
        if not self.armed:
            self.landed = True
            self.setpoint = None
            return None
        if self._blind_until is not None:
            if time_s >= self._blind_until:
                self._disarm("blind descent finished")
                self.setpoint = None
                return None
            self.setpoint = None
            return None
        mode = self.mode
        sp: Setpoint6
        if mode == FlightMode.TAKEOFF:
            t0, d0 = self._takeoff_start
            n, e, yaw = self._takeoff_xy
            climb = p["TKO_SPEED"]
            d = d0 - climb * (time_s - t0)
            vd = -climb
            if d <= self._takeoff_target_down:
                d, vd = self._takeoff_target_down, 0.0
            sp = Setpoint6(n, e, d, yaw_rad=yaw, vel_ned_m_s=(0.0, 0.0, vd))
            self.landed = False
            if vd == 0.0 and abs(est.down_m - d) < 0.05:
                self._set_mode(FlightMode.HOLD, "takeoff complete")
                self._hold_sp = sp
        elif mode == FlightMode.OFFBOARD:
            if not self._offboard_fresh():
                self._set_mode(FlightMode.HOLD, "offboard setpoints lost")
                self._emit("failsafe", "offboard setpoints lost: holding", SEV_WARNING)
                sp = self._hold_sp  # type: ignore[assignment]
            else:
                sp = self._offboard_sp  # type: ignore[assignment]
                fn, fe, fd = self._offboard_follow
                if fn or fe or fd:
                    sp = replace(
                        sp,
                        north_m=est.north_m if fn else sp.north_m,
                        east_m=est.east_m if fe else sp.east_m,
                        down_m=est.down_m if fd else sp.down_m,
                    )
            self.landed = False
        elif mode == FlightMode.LAND:
            t0, d0 = self._land_start
            h = self._hold_sp
            assert h is not None
            speed = p["LND_SPEED"]
            sp = Setpoint6(
                h.north_m,
                h.east_m,
                d0 + speed * (time_s - t0),
                yaw_rad=h.yaw_rad,
                vel_ned_m_s=(0.0, 0.0, speed),
            )
            self._detect_touchdown(est, speed)
            if not self.armed:
                self.setpoint = None
                return None
        else:  # HOLD, FAILSAFE
            sp = (
                self._hold_sp
                if self._hold_sp is not None
                else Setpoint6(est.north_m, est.east_m, est.down_m, yaw_rad=est.yaw_rad)
            )
            if mode == FlightMode.FAILSAFE and time_s - self._failsafe_since >= p["FS_GCS_LAND_T"]:
                self._set_mode(FlightMode.LAND, "failsafe: ground station lost")
        sp = self._fence(sp)
        self.setpoint = sp
        return sp

    def _detect_touchdown(self, est: StateEstimate, speed: float) -> None:
        """Ground contact while landing: the descent stalls although the setpoint descends."""
        if abs(est.vd_m_s) < 0.25 * speed:
            if self._ground_contact_since is None:
                self._ground_contact_since = self.time_s
            elif self.time_s - self._ground_contact_since >= 1.0:
                self.landed = True
                self._disarm("landed")
        else:
            self._ground_contact_since = None

    def _fence(self, sp: Setpoint6) -> Setpoint6:
        p = self.params
        if not p["FENCE_ENABLE"]:
            return sp
        n_lo, n_hi, e_lo, e_hi = (
            p["FENCE_N_MIN"],
            p["FENCE_N_MAX"],
            p["FENCE_E_MIN"],
            p["FENCE_E_MAX"],
        )
        d_lo = -p["FENCE_ALT_MAX"]
        if n_lo <= sp.north_m <= n_hi and e_lo <= sp.east_m <= e_hi and sp.down_m >= d_lo:
            self._fence_breach = False
            return sp
        n = min(max(sp.north_m, n_lo), n_hi)
        e = min(max(sp.east_m, e_lo), e_hi)
        d = max(sp.down_m, d_lo)
        self.fence_clamps += 1
        if not self._fence_breach:
            self._fence_breach = True
            self._emit(
                "failsafe",
                f"geofence: setpoint ({sp.north_m:.1f}, {sp.east_m:.1f}, "
                f"{sp.down_m:.1f}) clamped to ({n:.1f}, {e:.1f}, {d:.1f})",
                SEV_WARNING,
            )
        return Setpoint6(
            n,
            e,
            d,
            sp.roll_rad,
            sp.pitch_rad,
            sp.yaw_rad,
            (0.0, 0.0, 0.0),
            (0.0, 0.0, 0.0),
            sp.euler_rate_rad_s,
            sp.euler_acc_rad_s2,
        )

    def _check_failsafes(self) -> None:
        p = self.params
        if (
            p["FS_GCS_ENABLE"]
            and self.gcs_seen
            and not self.landed
            and self.failsafe is None
            and self.mode not in (FlightMode.LAND, FlightMode.FAILSAFE)
            and self.time_s - self.last_gcs_heartbeat_s > p["FS_GCS_TIMEOUT"]
        ):
            self.failsafe = "ground station lost"
            self._failsafe_since = self.time_s
            self._set_mode(FlightMode.FAILSAFE, "ground station lost")
            self._emit("failsafe", "ground station heartbeat lost: holding", SEV_CRITICAL)
        if (
            self.battery_pct < p["FS_BAT_LOW_PCT"]
            and not (self.failsafe or "").startswith("battery")
            and not self.landed
        ):
            self.failsafe = f"battery low ({self.battery_pct:.0f} %)"
            self._set_mode(FlightMode.LAND, self.failsafe)
            self._emit("failsafe", f"{self.failsafe}: landing", SEV_CRITICAL)

    def _fault(self, what: str) -> None:
        if self.hardware_fault is None:
            self.hardware_fault = what
            self._emit("fault", f"hardware fault: {what}", SEV_EMERGENCY)
            if self._est_stale_since is not None and self.est is not None:
                # no estimate: descend blind at a fixed thrust, long enough to reach the ground
                height = max(0.0, -self.est.down_m)
                self._blind_until = self.time_s + math.sqrt(2.0 * height / 0.5) + 3.0
                self._set_mode(FlightMode.LAND, "blind descent")
            elif self.mode != FlightMode.LAND:
                self._set_mode(FlightMode.LAND, f"hardware fault: {what}")

    def _check_actuators(self, rotor_cmd, rotor_meas, tilt_cmd, tilt_meas) -> None:
        if rotor_cmd is None or tilt_cmd is None:
            return
        p = self.params
        tol_w, tol_a, dwell = p["FD_ROTOR_TOL"], p["FD_TILT_TOL"], p["FD_TIME"]
        for i in range(3):
            if abs(rotor_cmd[i] - rotor_meas[i]) > tol_w:
                since = self._rotor_err_since[i]
                if since is None:
                    self._rotor_err_since[i] = self.time_s
                elif self.time_s - since >= dwell:
                    self._fault(f"rotor {i + 1} not following its command")
            else:
                self._rotor_err_since[i] = None
            if abs(tilt_cmd[i] - tilt_meas[i]) > tol_a:
                since = self._tilt_err_since[i]
                if since is None:
                    self._tilt_err_since[i] = self.time_s
                elif self.time_s - since >= dwell:
                    self._fault(f"tilt servo {i + 1} stuck")
            else:
                self._tilt_err_since[i] = None

    def _check_estimate(self, est: StateEstimate) -> None:
        if est.time_s > self._last_est_time:
            self._last_est_time = est.time_s
            self._est_stale_since = None
            return
        if self._est_stale_since is None:
            self._est_stale_since = self.time_s
        if self.armed and self.time_s - self._est_stale_since >= self.params["FD_EST_TIMEOUT"]:
            self._fault("state estimate frozen")
