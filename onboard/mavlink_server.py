"""The vehicle's MAVLink 2 surface (server side): commands, setpoints, parameters, streams.

Consumes: decoded MAVLink messages from any link; the vehicle's telemetry snapshot each tick.
Publishes: COMMAND_ACK, PARAM_VALUE, AUTOPILOT_VERSION, STATUSTEXT and the telemetry streams
(HEARTBEAT, ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, GLOBAL_POSITION_INT, SYS_STATUS,
EXTENDED_SYS_STATE, HOME_POSITION, SYSTEM_TIME; ACTUATOR_OUTPUT_STATUS when asked for) at rates
set by ``MAV_CMD_SET_MESSAGE_INTERVAL``.

Everything refused - a command or setpoint addressed to another system, a NaN or
out-of-range field, an unknown parameter - is counted by reason in :attr:`rejected`, and
nothing here raises on bad input. The module owns no socket: the caller passes a ``reply``
function for the link a message came on and a ``broadcast`` function for streams.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar

from onboard.commander import Commander, FlightMode, Reply, Result
from onboard.flight_controller import FlightController
from onboard.setpoint import Setpoint6
from tiltswarm import __version__
from tiltswarm.geo import geodetic
from tiltswarm.mavlink import mav, overtaken
from tiltswarm.params import ParamError, ParamTable
from tiltswarm.rotation import euler_from_quat

COMPONENT_ID = mav.MAV_COMP_ID_AUTOPILOT1
#: SYSTEM_TIME.time_unix_usec is this epoch plus simulation time (deterministic logs).
SIM_EPOCH_US = 1_767_225_600_000_000  # 2026-01-01T00:00:00Z

#: Default stream rates [Hz]; 0 = only on request.
DEFAULT_RATES_HZ: dict[int, float] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mav.MAVLINK_MSG_ID_ATTITUDE: 50.0,
    mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 10.0,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 50.0,
    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    mav.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 1.0,
    mav.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mav.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    # off unless asked for: actuator[0:3] rotor speeds [rad/s], [3:6] tilt angles [rad]
    mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 0.0,
}
#: ACTUATOR_OUTPUT_STATUS ``active``: the six outputs it carries (rotors 1-3, tilts 1-3).
ACTUATORS_ACTIVE = 0b111111
#: Messages that MAV_CMD_REQUEST_MESSAGE can produce.
REQUESTABLE = {*DEFAULT_RATES_HZ, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION}

CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
)

_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_GPS
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_SENSOR_BATTERY
)

_PT = mav
_POS_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_X_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_Y_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_Z_IGNORE,
)
_VEL_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_VX_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_VY_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_VZ_IGNORE,
)
_ACC_IGNORE = (
    _PT.POSITION_TARGET_TYPEMASK_AX_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_AY_IGNORE,
    _PT.POSITION_TARGET_TYPEMASK_AZ_IGNORE,
)


@dataclass
class Telemetry:
    """What the streams report, filled by the vehicle process each tick."""

    time_s: float = 0.0
    north_m: float = 0.0
    east_m: float = 0.0
    down_m: float = 0.0
    vn_m_s: float = 0.0
    ve_m_s: float = 0.0
    vd_m_s: float = 0.0
    q_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    p_rad_s: float = 0.0
    q_rad_s: float = 0.0
    r_rad_s: float = 0.0
    voltage_v: float = 0.0
    current_a: float = 0.0
    battery_pct: float = 100.0
    comm_errors: int = 0
    drop_rate_pct: float = 0.0
    rotor_speed_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tilt_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)


Send = Callable[[object], None]
FaultHook = Callable[[int, int, int, float], Reply]


class MavlinkServer:
    """Server side of the vehicle's MAVLink surface.

    ``inject_failure(unit, type, instance, duration_s) -> Reply`` is the simulator's hook for
    ``MAV_CMD_INJECT_FAILURE`` (faults belong to the simulated hardware, not to the flight
    software).
    Kept in one piece: it is the vehicle's whole MAVLink surface (the DESIGN.md contract), one
    handler a message beside the state they share.
    """

    def __init__(
        self,
        sysid: int,
        params: ParamTable,
        commander: Commander,
        fc: FlightController,
        home_lat_lon_alt: tuple[float, float, float],
        inject_failure: FaultHook | None = None,
        on_param_change: Callable[[str, float], None] | None = None,
    ) -> None:
        self.sysid = sysid
        self.params = params
        self.commander = commander
        self.fc = fc
        self.home = home_lat_lon_alt
        self._inject = inject_failure
        self._on_param_change = on_param_change
        self._param_names = list(params)
        self.setpoints_received: list[tuple[float, int]] = []
        self.intervals_s: dict[int, float] = {
            k: (1.0 / v if v > 0 else 0.0) for k, v in DEFAULT_RATES_HZ.items()
        }
        self._next_due: dict[int, float] = dict.fromkeys(self.intervals_s, 0.0)
        self._earliest_due = 0.0
        self.rejected: dict[str, int] = {}
        self.last_rejection = ""
        self.ignored_other_target = 0
        self.accepted_setpoints = 0
        self._pos_target: Setpoint6 | None = None
        self._pos_follow = (False, False, False, False)  # x, y, z, yaw follow the estimate
        self._att_target: tuple[float, float, float] | None = None
        self._last_stamp: dict[tuple, int] = {}  # (kind, sender) -> last setpoint stamp [ms]
        self._text_queue: list[tuple[int, str]] = []
        self.telemetry = Telemetry()

    # ------------------------------------------------------------------------ bookkeeping
    def reject(self, reason: str, detail: str = "") -> None:
        """Count a refusal under ``reason`` (a fixed category); ``detail`` is kept as the last."""
        self.rejected[reason] = self.rejected.get(reason, 0) + 1
        self.last_rejection = f"{reason}: {detail}" if detail else reason

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def statustext(self, severity: int, text: str) -> None:
        """Queue a STATUSTEXT for every link (sent by :meth:`send_due`)."""
        self._text_queue.append((severity, text))

    def _for_us(self, msg) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        if ts not in (0, self.sysid) or tc not in (0, COMPONENT_ID):
            self.ignored_other_target += 1
            return False
        return True

    # ------------------------------------------------------------------------ incoming
    def drain_setpoints_received(self) -> list[tuple[float, int]]:
        """``(time_s, stamp_ms)`` of every position setpoint accepted since the last call:
        the receive time and the sender's ``time_boot_ms`` (the ground station stamps it with
        the time of the telemetry it computed the setpoint from)."""
        out, self.setpoints_received = self.setpoints_received, []
        return out

    def handle(self, msg, reply: Send, now_s: float) -> None:
        """Act on one incoming message; ``reply`` sends on the link it came from."""
        mtype = msg.get_type()
        handler = self._handlers.get(mtype)
        if mtype == "HEARTBEAT":
            if msg.type == mav.MAV_TYPE_GCS:
                self.commander.gcs_heartbeat()
            return
        if handler is None:
            return  # a message we do not act on (telemetry of others, ...)
        if not self._for_us(msg):
            return
        try:
            handler(self, msg, reply, now_s)
        except Exception as exc:  # never let a message take the vehicle down
            self.reject(f"{mtype}: internal error", f"{type(exc).__name__}: {exc}")
            self.statustext(mav.MAV_SEVERITY_ERROR, f"{mtype} refused: {exc}"[:100])

    def _ack(self, reply: Send, msg, command: int, r: Reply) -> None:
        reply(
            mav.MAVLink_command_ack_message(
                command, int(r.result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )
        if r.result != Result.ACCEPTED:
            self.reject(f"command {r.result.name}", f"command {command}: {r.reason}")
            if r.reason:
                self.statustext(
                    mav.MAV_SEVERITY_WARNING, f"cmd {command} {r.result.name}: {r.reason}"
                )

    def _command(self, msg, reply: Send, now_s: float) -> None:
        cmd = msg.command
        params = (msg.param1, msg.param2, msg.param3, msg.param4)
        if msg.get_type() == "COMMAND_INT":
            p5, p6, p7 = float(msg.x), float(msg.y), float(msg.z)
        else:
            p5, p6, p7 = msg.param5, msg.param6, msg.param7
        try:
            r = self._run_command(cmd, (*params, p5, p6, p7), reply)
        except Exception as exc:  # a bug must still answer, and must not stop the vehicle
            r = Reply(Result.FAILED, f"{type(exc).__name__}: {exc}")
        self._ack(reply, msg, cmd, r)

    def _run_command(self, cmd: int, p: tuple[float, ...], reply: Send) -> Reply:
        c = self.commander
        if cmd == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            if not math.isfinite(p[0]) or p[0] not in (0.0, 1.0):
                return Reply(Result.DENIED, f"param1 = {p[0]} must be 0 or 1")
            force = p[1] == 21196.0
            return c.request_arm(force) if p[0] == 1.0 else c.request_disarm(force)
        if cmd == mav.MAV_CMD_NAV_TAKEOFF:
            return c.request_takeoff(p[6])
        if cmd == mav.MAV_CMD_NAV_LAND:
            return c.request_land()
        if cmd == mav.MAV_CMD_NAV_LOITER_UNLIM:
            return c.request_mode(FlightMode.HOLD)
        if cmd == mav.MAV_CMD_DO_SET_MODE:
            if not (math.isfinite(p[0]) and math.isfinite(p[1])):
                return Reply(Result.DENIED, "mode parameters not finite")
            if not int(p[0]) & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                return Reply(Result.DENIED, "only custom modes (base_mode flag 1)")
            return c.request_mode(int(p[1]))
        if cmd == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(p[0], p[1])
        if cmd == mav.MAV_CMD_REQUEST_MESSAGE:
            if not math.isfinite(p[0]) or int(p[0]) not in REQUESTABLE:
                return Reply(Result.DENIED, f"message {p[0]} cannot be requested")
            reply(self._build(int(p[0])))
            return Reply(Result.ACCEPTED)
        if cmd == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            reply(self._build(mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION))
            return Reply(Result.ACCEPTED)
        if cmd == mav.MAV_CMD_INJECT_FAILURE:
            if self._inject is None:
                return Reply(Result.UNSUPPORTED, "no fault injection on this vehicle")
            if not all(math.isfinite(x) for x in p[:3]):
                return Reply(Result.DENIED, "failure parameters not finite")
            dur = p[3] if math.isfinite(p[3]) else 0.0
            return self._inject(int(p[0]), int(p[1]), int(p[2]), dur)
        return Reply(Result.UNSUPPORTED, "")

    def _set_interval(self, msg_id: float, interval_us: float) -> Reply:
        if not (math.isfinite(msg_id) and math.isfinite(interval_us)):
            return Reply(Result.DENIED, "interval parameters not finite")
        mid = int(msg_id)
        if mid not in DEFAULT_RATES_HZ:
            return Reply(Result.DENIED, f"message {mid} is not streamed")
        if interval_us == -1:
            self.intervals_s[mid] = 0.0
        elif interval_us == 0:
            rate = DEFAULT_RATES_HZ[mid]
            self.intervals_s[mid] = 1.0 / rate if rate > 0 else 0.0
        elif interval_us < 1000 or interval_us > 60e6:
            return Reply(Result.DENIED, f"interval {interval_us} us outside [1000, 6e7]")
        else:
            self.intervals_s[mid] = interval_us * 1e-6
        iv = self.intervals_s[mid]
        now = self.telemetry.time_s
        self._next_due[mid] = math.ceil(now / iv - 1e-9) * iv if iv > 0 else 0.0
        self._update_earliest()
        return Reply(Result.ACCEPTED)

    def _set_mode_msg(self, msg, reply: Send, now_s: float) -> None:
        if msg.target_system != self.sysid:
            self.ignored_other_target += 1
            return
        r = self.commander.request_mode(msg.custom_mode)
        if r.result != Result.ACCEPTED:
            self.reject(f"SET_MODE: {r.result.name}")

    # ------------------------------------------------------------------------ setpoints
    def _bad_setpoint(self, what: str, reason: str = "setpoint refused") -> None:
        self.reject(reason, what)
        self.fc.rejected_setpoints += 1
        self.fc.last_rejection = f"setpoint rejected: {what}"

    def _out_of_order(self, kind: str, msg) -> bool:
        """A setpoint older than the last one of its kind from the same sender (overtaken on
        a reordering link) is refused (:func:`tiltswarm.mavlink.overtaken`)."""
        key = (kind, msg.get_srcSystem(), msg.get_srcComponent())
        stamp = msg.time_boot_ms
        last = self._last_stamp.get(key)
        if overtaken(stamp, last):
            self._bad_setpoint(
                f"{msg.get_type()} stamped {stamp} ms after one stamped {last} ms",
                "setpoint: out of order",
            )
            return True
        self._last_stamp[key] = stamp
        return False

    def _position_target(self, msg, reply: Send, now_s: float) -> None:
        if self._out_of_order("position", msg):
            return
        if msg.coordinate_frame != mav.MAV_FRAME_LOCAL_NED:
            self._bad_setpoint(
                f"frame {msg.coordinate_frame} (only MAV_FRAME_LOCAL_NED)",
                "setpoint: unsupported frame",
            )
            return
        mask = msg.type_mask
        if mask & mav.POSITION_TARGET_TYPEMASK_FORCE_SET:
            self._bad_setpoint("force setpoints are not supported", "setpoint: unsupported mask")
            return
        pos = (msg.x, msg.y, msg.z)
        vel = (msg.vx, msg.vy, msg.vz)
        acc = (msg.afx, msg.afy, msg.afz)
        names = ("x", "y", "z"), ("vx", "vy", "vz"), ("afx", "afy", "afz")
        for vals, bits, nm in zip(
            (pos, vel, acc), (_POS_IGNORE, _VEL_IGNORE, _ACC_IGNORE), names, strict=True
        ):
            for v, bit, n in zip(vals, bits, nm, strict=True):
                if not mask & bit and not math.isfinite(v):
                    self._bad_setpoint(
                        f"SET_POSITION_TARGET_LOCAL_NED.{n} is not finite", "setpoint: not finite"
                    )
                    return
        yaw_ignored = bool(mask & mav.POSITION_TARGET_TYPEMASK_YAW_IGNORE)
        if not yaw_ignored and not math.isfinite(msg.yaw):
            self._bad_setpoint(
                "SET_POSITION_TARGET_LOCAL_NED.yaw is not finite", "setpoint: not finite"
            )
            return
        follow = tuple(bool(mask & b) for b in _POS_IGNORE)
        pos = tuple(0.0 if f else v for v, f in zip(pos, follow, strict=True))
        vel = tuple(0.0 if mask & b else v for v, b in zip(vel, _VEL_IGNORE, strict=True))
        acc = tuple(0.0 if mask & b else v for v, b in zip(acc, _ACC_IGNORE, strict=True))
        self._pos_follow = (*follow, yaw_ignored)
        self._pos_target = Setpoint6(
            pos[0],
            pos[1],
            pos[2],
            yaw_rad=0.0 if yaw_ignored else msg.yaw,
            vel_ned_m_s=vel,
            acc_ned_m_s2=acc,
        )
        self.setpoints_received.append((now_s, msg.time_boot_ms))
        self._publish_setpoint()

    def _attitude_target(self, msg, reply: Send, now_s: float) -> None:
        if self._out_of_order("attitude", msg):
            return
        if msg.type_mask & mav.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE:
            self._att_target = None
            return
        q = msg.q
        if not all(math.isfinite(x) for x in q):
            self._bad_setpoint("SET_ATTITUDE_TARGET.q is not finite", "setpoint: not finite")
            return
        n = math.sqrt(sum(x * x for x in q))
        if not 0.9 < n < 1.1:
            self._bad_setpoint(
                f"SET_ATTITUDE_TARGET.q has norm {n:.3g}, not 1", "setpoint: quaternion not unit"
            )
            return
        self._att_target = euler_from_quat(*(x / n for x in q))
        self._publish_setpoint()

    def _publish_setpoint(self) -> None:
        """Combine the latest position and attitude targets into one 6-DOF setpoint."""
        pt, at = self._pos_target, self._att_target
        if pt is None and at is None:
            return
        est = self.commander.est
        follow = self._pos_follow if pt is not None else (True, True, True, True)
        base = pt if pt is not None else Setpoint6()
        n, e, d = base.north_m, base.east_m, base.down_m
        if est is not None:
            n = est.north_m if follow[0] else n
            e = est.east_m if follow[1] else e
            d = est.down_m if follow[2] else d
        roll, pitch = (at[0], at[1]) if at is not None else (0.0, 0.0)
        if follow[3]:
            yaw = at[2] if at is not None else (est.yaw_rad if est is not None else 0.0)
        else:
            yaw = base.yaw_rad
        sp = Setpoint6(n, e, d, roll, pitch, yaw, base.vel_ned_m_s, base.acc_ned_m_s2)
        reason = sp.invalid_field()
        if reason is not None:
            self._bad_setpoint(f"{reason} is not finite", "setpoint: not finite")
            return
        self.accepted_setpoints += 1
        self.commander.offboard_setpoint(sp, follow[:3])

    # ------------------------------------------------------------------------ parameters
    def _param_value(self, name: str) -> object:
        return mav.MAVLink_param_value_message(
            name.encode(),
            float(self.params[name]),
            mav.MAV_PARAM_TYPE_REAL32,
            len(self._param_names),
            self._param_names.index(name),
        )

    def _param_request_list(self, msg, reply: Send, now_s: float) -> None:
        for name in self._param_names:
            reply(self._param_value(name))

    def _param_request_read(self, msg, reply: Send, now_s: float) -> None:
        if msg.param_index >= 0:
            if msg.param_index >= len(self._param_names):
                self.reject("PARAM_REQUEST_READ: index out of range")
                return
            name = self._param_names[msg.param_index]
        else:
            name = _param_id(msg.param_id)
            if name not in self.params:
                self.reject("PARAM_REQUEST_READ: unknown parameter")
                self.statustext(mav.MAV_SEVERITY_WARNING, f"unknown parameter {name!r}")
                return
        reply(self._param_value(name))

    def _param_set(self, msg, reply: Send, now_s: float) -> None:
        name = _param_id(msg.param_id)
        if name not in self.params:
            self.reject("PARAM_SET: unknown parameter")
            self.statustext(mav.MAV_SEVERITY_WARNING, f"unknown parameter {name!r}")
            return
        try:
            if name == "SMC_RATE_HZ":
                raise ParamError("SMC_RATE_HZ takes effect at start only (tiltswarm sitl --param)")
            self.fc.set_param(name, msg.param_value)  # validates, reconfigures SMC and mixer
            if self._on_param_change is not None:
                self._on_param_change(name, self.params[name])
        except ParamError as exc:
            self.reject("PARAM_SET: refused", str(exc))
            self.statustext(mav.MAV_SEVERITY_WARNING, str(exc)[:100])
        reply(self._param_value(name))  # the value in force, new or old

    _handlers: ClassVar[dict[str, Callable]] = {
        "COMMAND_LONG": _command,
        "COMMAND_INT": _command,
        "SET_MODE": _set_mode_msg,
        "SET_POSITION_TARGET_LOCAL_NED": _position_target,
        "SET_ATTITUDE_TARGET": _attitude_target,
        "PARAM_REQUEST_LIST": _param_request_list,
        "PARAM_REQUEST_READ": _param_request_read,
        "PARAM_SET": _param_set,
    }

    # ------------------------------------------------------------------------ outgoing
    def heartbeat(self) -> object:
        c = self.commander
        base = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_STABILIZE_ENABLED
        if c.armed:
            base |= mav.MAV_MODE_FLAG_SAFETY_ARMED | mav.MAV_MODE_FLAG_GUIDED_ENABLED
            if c.mode in (FlightMode.TAKEOFF, FlightMode.LAND):
                base |= mav.MAV_MODE_FLAG_AUTO_ENABLED
        return mav.MAVLink_heartbeat_message(
            mav.MAV_TYPE_TRICOPTER,
            mav.MAV_AUTOPILOT_GENERIC,
            base,
            int(c.mode),
            int(c.system_status),
            3,
        )

    def landed_state(self) -> int:
        c = self.commander
        if not c.armed or c.landed:
            return mav.MAV_LANDED_STATE_ON_GROUND
        if c.mode == FlightMode.TAKEOFF:
            return mav.MAV_LANDED_STATE_TAKEOFF
        if c.mode == FlightMode.LAND:
            return mav.MAV_LANDED_STATE_LANDING
        return mav.MAV_LANDED_STATE_IN_AIR

    def _build(self, mid: int):
        """One telemetry message of id ``mid``. Kept in one piece: every message of a telemetry
        tick is built here, one branch each, in the order they go out."""
        t = self.telemetry
        ms = int(t.time_s * 1000.0 + 1e-6)
        if mid == mav.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        if mid == mav.MAVLINK_MSG_ID_ATTITUDE:
            return mav.MAVLink_attitude_message(
                ms, t.roll_rad, t.pitch_rad, t.yaw_rad, t.p_rad_s, t.q_rad_s, t.r_rad_s
            )
        if mid == mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return mav.MAVLink_attitude_quaternion_message(
                ms, *t.q_wxyz, t.p_rad_s, t.q_rad_s, t.r_rad_s, (0, 0, 0, 0)
            )
        if mid == mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.MAVLink_local_position_ned_message(
                ms, t.north_m, t.east_m, t.down_m, t.vn_m_s, t.ve_m_s, t.vd_m_s
            )
        if mid == mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            lat, lon, alt = self.global_position(t.north_m, t.east_m, t.down_m)
            hdg = round(math.degrees(t.yaw_rad) % 360.0 * 100) % 36000
            return mav.MAVLink_global_position_int_message(
                ms,
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1000),
                round(-t.down_m * 1000),
                _cm_s(t.vn_m_s),
                _cm_s(t.ve_m_s),
                _cm_s(t.vd_m_s),
                hdg,
            )
        if mid == mav.MAVLINK_MSG_ID_SYS_STATUS:
            return mav.MAVLink_sys_status_message(
                _SENSORS,
                _SENSORS,
                _SENSORS if not self.commander.hardware_fault else 0,
                0,
                int(t.voltage_v * 1000),
                int(t.current_a * 100),
                int(t.battery_pct),
                int(min(10000, t.drop_rate_pct * 100)),
                min(65535, t.comm_errors),
                0,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if mid == mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.MAVLink_extended_sys_state_message(
                mav.MAV_VTOL_STATE_UNDEFINED, self.landed_state()
            )
        if mid == mav.MAVLINK_MSG_ID_HOME_POSITION:
            lat, lon, alt = self.home
            return mav.MAVLink_home_position_message(
                round(lat * 1e7),
                round(lon * 1e7),
                round(alt * 1000),
                0.0,
                0.0,
                0.0,
                (1.0, 0.0, 0.0, 0.0),
                0.0,
                0.0,
                0.0,
                int(t.time_s * 1e6),
            )
        if mid == mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS:
            out = [*t.rotor_speed_rad_s, *t.tilt_rad] + [0.0] * 26
            return mav.MAVLink_actuator_output_status_message(
                int(t.time_s * 1e6), ACTUATORS_ACTIVE, out
            )
        if mid == mav.MAVLINK_MSG_ID_SYSTEM_TIME:
            return mav.MAVLink_system_time_message(SIM_EPOCH_US + int(t.time_s * 1e6), ms)
        if mid == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            major, minor, patch = (int(x) for x in __version__.split(".")[:3])
            sw = (major << 24) | (minor << 16) | (patch << 8) | 0xFF  # type: official
            return mav.MAVLink_autopilot_version_message(
                CAPABILITIES,
                sw,
                0,
                0,
                0,
                b"tiltswrm",
                b"\0" * 8,
                b"\0" * 8,
                0,
                0,
                self.sysid,
                [0] * 18,
            )
        raise ValueError(f"message {mid} not built here")

    def global_position(self, north_m: float, east_m: float, down_m: float):
        """Latitude, longitude [deg] and altitude AMSL [m] of a local NED point (flat earth)."""
        return geodetic(self.home, north_m, east_m, down_m)

    @property
    def has_pending_text(self) -> bool:
        """A STATUSTEXT waits for the next :meth:`send_due`."""
        return bool(self._text_queue)

    def next_due_s(self) -> float:
        """Simulation time at which the next stream message falls due."""
        return self._earliest_due

    def _update_earliest(self) -> None:
        due = [self._next_due[m] for m, iv in self.intervals_s.items() if iv > 0.0]
        self._earliest_due = min(due) if due else math.inf

    def send_due(self, t: Telemetry, broadcast: Send) -> None:
        """Send queued STATUSTEXT and every stream whose interval has elapsed at ``t.time_s``."""
        self.telemetry = t
        now = t.time_s
        if now < self.next_due_s() - 1e-9 and not self._text_queue:
            return
        for sev, text in self._text_queue:
            for chunk in _statustext_chunks(text):
                broadcast(mav.MAVLink_statustext_message(sev, chunk, 0, 0))
        self._text_queue.clear()
        for mid, interval in self.intervals_s.items():
            if interval > 0.0 and now >= self._next_due[mid] - 1e-9:
                broadcast(self._build(mid))
                nxt = self._next_due[mid] + interval
                self._next_due[mid] = nxt if nxt > now else now + interval
        self._update_earliest()


def _cm_s(v: float) -> int:
    return max(-32768, min(32767, round(v * 100)))


def _param_id(raw) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")


def _statustext_chunks(text: str) -> list[bytes]:
    data = text.encode("ascii", "replace")
    return [data[i : i + 50] for i in range(0, max(1, len(data)), 50)][:4]
