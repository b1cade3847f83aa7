"""Ground-station side of one MAVLink 2 vehicle link.

Consumes: the vehicle's telemetry (every message is kept as the latest of its type), its
COMMAND_ACKs, PARAM_VALUEs and STATUSTEXTs.
Publishes: GCS heartbeats, commands (COMMAND_LONG), setpoints (SET_POSITION_TARGET_LOCAL_NED
with SET_ATTITUDE_TARGET), parameter requests.

:meth:`VehicleLink.poll` never blocks; the ``wait_*`` helpers poll until a condition holds or
a wall-clock deadline passes (sending heartbeats meanwhile), and raise ``TimeoutError`` naming
what did not arrive.
"""

from __future__ import annotations

import math
import select
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from tiltswarm.clock_rate import RateMeter
from tiltswarm.mavlink import MavLink, SkippedMessage, mav, overtaken
from tiltswarm.rotation import quat_from_euler

#: What :meth:`VehicleLink.absorb` itself keeps of a vehicle (acks, texts, parameters).
ALWAYS_READ = ("HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE")

GCS_SYSID = 255
GCS_COMPID = mav.MAV_COMP_ID_MISSIONPLANNER


@dataclass
class Ack:
    command: int
    result: int

    @property
    def accepted(self) -> bool:
        return self.result == mav.MAV_RESULT_ACCEPTED


@dataclass
class VehicleState:
    """Latest telemetry by message type, plus what came in since the link opened."""

    latest: dict[str, object] = field(default_factory=dict)
    acks: list[Ack] = field(default_factory=list)
    texts: list[tuple[int, str]] = field(default_factory=list)
    params: dict[str, float] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    #: arrival (monotonic clock; the kernel's receive stamp where the platform gives one) of
    #: the last HEARTBEAT, of the last message of any kind and of the last LOCAL_POSITION_NED
    heartbeat_wall_s: float = -math.inf
    heard_wall_s: float = -math.inf
    position_wall_s: float = -math.inf
    #: stamped messages that arrived after a newer one of their type (kept out of latest)
    out_of_order: int = 0
    received: int = 0  # every message taken in
    #: every message of the types named in ``VehicleLink(history=...)``, in arrival order
    history: dict[str, list] = field(default_factory=dict)
    #: the vehicle's achieved clock factor: LOCAL_POSITION_NED stamps against arrival wall time
    clock: RateMeter = field(default_factory=RateMeter)


class VehicleLink:
    """A link to vehicle ``target_sysid`` over a pymavlink-style URL (udpout to its udpin)."""

    def __init__(
        self,
        url: str,
        target_sysid: int,
        *,
        sysid: int = GCS_SYSID,
        compid: int = GCS_COMPID,
        signing_key: bytes | None = None,
        heartbeat_period_s: float = 0.2,
        history: tuple[str, ...] = (),
        reads: tuple[str, ...] | None = None,
    ) -> None:
        """``reads``: the message types the caller reads from :attr:`state` (``latest``,
        ``history``); the others are counted (``counts``, ``received``, the arrival times)
        but not decoded (:meth:`tiltswarm.mavlink.MavLink.skip_unread`), and the types in
        ``reads`` (not in ``history``) are kept as read-only records of their fields
        (:meth:`tiltswarm.mavlink.MavLink.decode_light`). None: every type is decoded and kept
        as pymavlink's message."""
        self.link = MavLink(url, sysid, compid, signing_key)
        if reads is not None:
            self.link.skip_unread((*reads, *history, *ALWAYS_READ))
            self.link.decode_light(t for t in reads if t not in history)
        self.link.stamp_arrivals()  # health reads when a message arrived, not when it was read
        self.target = target_sysid
        self.state = VehicleState(history={t: [] for t in history})
        self.heartbeat_period_s = heartbeat_period_s
        self._last_hb = -math.inf
        self.send_heartbeats = True

    def close(self) -> None:
        self.link.close()

    def __enter__(self) -> VehicleLink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ receive
    def poll(self) -> int:
        """Take in everything waiting; send a heartbeat if one is due. Returns messages read."""
        now = time.monotonic()
        if self.send_heartbeats and now - self._last_hb >= self.heartbeat_period_s:
            self.heartbeat()
            self._last_hb = now
        n = 0
        stamps: list[float] = []
        target = self.target
        for m, arrived in zip(self.link.recv(stamps=stamps), stamps, strict=True):
            if m.get_srcSystem() == target:
                self.absorb(m, arrived)
                n += 1
        return n

    @property
    def kernel_stamps(self) -> bool | None:
        """Whether this link's datagrams carry the kernel's receive stamp (None: none read
        yet)."""
        return self.link.kernel_stamps

    def absorb(self, m, wall_s: float | None = None) -> None:
        """Take one message from the vehicle into :attr:`state`, arrived at ``wall_s`` on the
        monotonic clock (None: now)."""
        st = self.state
        st.received += 1
        if wall_s is None:
            wall_s = time.monotonic()
        if wall_s > st.heard_wall_s:
            st.heard_wall_s = wall_s
        t = m.get_type()
        if type(m) is SkippedMessage:  # a type no one here reads: heard and counted only
            st.counts[t] = st.counts.get(t, 0) + 1
            return
        prev = st.latest.get(t)
        stamp = getattr(m, "time_boot_ms", None)
        if prev is not None and stamp is not None and overtaken(stamp, prev.time_boot_ms):
            st.out_of_order += 1  # overtaken on the way: older than the one in hand
            st.counts[t] = st.counts.get(t, 0) + 1
            return
        st.latest[t] = m
        st.counts[t] = st.counts.get(t, 0) + 1
        if t in st.history:
            st.history[t].append(m)
        if t == "LOCAL_POSITION_NED":
            st.clock.add(m.time_boot_ms / 1000.0, wall_s)
            st.position_wall_s = wall_s
        elif t == "HEARTBEAT":
            st.heartbeat_wall_s = wall_s
        elif t == "COMMAND_ACK":
            st.acks.append(Ack(m.command, m.result))
        elif t == "STATUSTEXT":
            st.texts.append((m.severity, m.text))
        elif t == "PARAM_VALUE":
            st.params[m.param_id] = m.param_value

    def wait_for(
        self, what: str, pred: Callable[[VehicleState], bool], timeout_s: float = 10.0
    ) -> VehicleState:
        """Poll until ``pred(state)`` holds; ``TimeoutError`` names ``what`` otherwise."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            if pred(self.state):
                return self.state
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"vehicle {self.target}: {what} within {timeout_s} s")
            select.select([self.link.sock], [], [], min(left, 0.02))

    def wait_message(self, mtype: str, pred: Callable | None = None, timeout_s: float = 10.0):
        """Wait for a new message of ``mtype`` (arriving after this call) matching ``pred``."""
        start = self.state.counts.get(mtype, 0)

        def ok(st: VehicleState) -> bool:
            if st.counts.get(mtype, 0) <= start:
                return False
            m = st.latest[mtype]
            return pred is None or bool(pred(m))

        self.wait_for(f"no {mtype}", ok, timeout_s)
        return self.state.latest[mtype]

    # ------------------------------------------------------------------ send
    def send(self, msg) -> None:
        self.link.send(msg)

    def heartbeat(self) -> None:
        self.link.send(
            mav.MAVLink_heartbeat_message(
                mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE, 3
            )
        )

    def command(self, command: int, *params: float, confirmation: int = 0) -> None:
        p = [*params, *([0.0] * (7 - len(params)))]
        self.link.send(mav.MAVLink_command_long_message(self.target, 1, command, confirmation, *p))

    def command_ack(self, command: int, *params: float, timeout_s: float = 5.0) -> Ack:
        """Send a command and wait for its COMMAND_ACK."""
        n0 = len(self.state.acks)
        self.command(command, *params)
        self.wait_for(
            f"no COMMAND_ACK for command {command}",
            lambda st: any(a.command == command for a in st.acks[n0:]),
            timeout_s,
        )
        return next(a for a in self.state.acks[n0:] if a.command == command)

    def arm(self, force: bool = False) -> Ack:
        return self.command_ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 21196.0 if force else 0.0)

    def disarm(self, force: bool = False) -> Ack:
        return self.command_ack(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 21196.0 if force else 0.0)

    def takeoff(self, altitude_m: float) -> Ack:
        return self.command_ack(
            mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, altitude_m
        )

    def land(self) -> Ack:
        return self.command_ack(mav.MAV_CMD_NAV_LAND)

    def set_mode(self, custom_mode: int) -> Ack:
        return self.command_ack(
            mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode
        )

    def set_mode_async(self, custom_mode: int) -> None:
        """Ask for a mode without waiting for the COMMAND_ACK (it lands in ``state.acks``)."""
        self.command(mav.MAV_CMD_DO_SET_MODE, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def set_message_interval(self, msg_id: int, interval_us: float) -> Ack:
        return self.command_ack(mav.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us)

    def setpoint(
        self,
        north_m: float,
        east_m: float,
        down_m: float,
        roll_rad: float = 0.0,
        pitch_rad: float = 0.0,
        yaw_rad: float = 0.0,
        vel_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
        time_boot_ms: int = 0,
    ) -> None:
        """One 6-DOF setpoint: position + yaw (+ velocity) and roll / pitch; the two messages
        leave in one datagram."""
        mask = (
            mav.POSITION_TARGET_TYPEMASK_AX_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_AY_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_AZ_IGNORE
            | mav.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
        )
        self.link.begin_batch()
        vn, ve, vd = vel_ned_m_s
        self.link.send_fields(  # wire order (ordered_fieldnames)
            mav.MAVLink_set_position_target_local_ned_message,
            (
                time_boot_ms,
                north_m,
                east_m,
                down_m,
                vn,
                ve,
                vd,
                0.0,
                0.0,
                0.0,
                yaw_rad,
                0.0,
                mask,
                self.target,
                1,
                mav.MAV_FRAME_LOCAL_NED,
            ),
        )
        q = quat_from_euler(roll_rad, pitch_rad, yaw_rad)
        amask = (
            mav.ATTITUDE_TARGET_TYPEMASK_BODY_ROLL_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_PITCH_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_BODY_YAW_RATE_IGNORE
            | mav.ATTITUDE_TARGET_TYPEMASK_THROTTLE_IGNORE
        )
        self.link.send_fields(
            mav.MAVLink_set_attitude_target_message,
            (time_boot_ms, q, 0.0, 0.0, 0.0, 0.0, self.target, 1, amask),
        )
        self.link.end_batch()

    # ------------------------------------------------------------------ telemetry helpers
    @property
    def mode(self) -> int | None:
        hb = self.state.latest.get("HEARTBEAT")
        return None if hb is None else hb.custom_mode

    @property
    def armed(self) -> bool:
        hb = self.state.latest.get("HEARTBEAT")
        return hb is not None and bool(hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def position_ned(self) -> tuple[float, float, float] | None:
        m = self.state.latest.get("LOCAL_POSITION_NED")
        return None if m is None else (m.x, m.y, m.z)
