"""A shard's vehicles, one by one (:class:`VehicleSequence`, a part of
:class:`~ground_station.runtime.shard.Shard`): what each one's messages say of its health
(:meth:`~VehicleSequence.observe`), its sequence - connect, configure its streams, arm, take
off, land - with the reasons a start fails, and the faults injected on it. ``_AgentSeq`` is
what the shard keeps of each vehicle between periods."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from ground_station.mission import Fault
from ground_station.runtime.station import (
    ACTUATOR_STREAM_S,
    ALT_TOLERANCE_M,
    CONFIGURE_RETRY_S,
    CONFIGURE_TIMEOUT_S,
    FAULT_UNITS,
    MODE_HOLD,
    MODE_LAND,
    MODE_TAKEOFF,
    RETRY_S,
    TAKEOFF_TIMEOUT_S,
    Stage,
    StartError,
)
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import SIGNING_KEY_ENV
from tiltswarm.mavlink import mav
from tiltswarm.swarm_keys import AgentHealthReport


@dataclass
class _AgentSeq:
    """Per-vehicle sequencing state and health (what the report says of it)."""

    last_sent_s: float = -math.inf  # last command sent (retried every RETRY_S)
    configured: bool = False
    hold_setpoint: tuple[float, ...] | None = None
    heartbeats_seen: int = 0  # HEARTBEATs / all messages already taken into the health
    messages_seen: int = 0
    stale: set[int] = field(default_factory=set)  # neighbours the node leaves out (silent)
    law_stamp_ms: int = -1  # telemetry stamp the law last ran on
    last_heartbeat_s: float = -math.inf  # ground-station time of the last HEARTBEAT
    last_heard_s: float = -math.inf  # ... and of the last message of any kind
    system_status: int = -1
    mode: int = -1


def health_report(seq: dict[int, _AgentSeq], now_s: float) -> dict[int, AgentHealthReport]:
    """The vehicles' health as a report says it at ``now_s`` (ages, not times: the
    coordinator's clock may start elsewhere)."""
    return {
        a: AgentHealthReport(
            now_s - s.last_heartbeat_s if s.heartbeats_seen else None,
            now_s - s.last_heard_s if s.messages_seen else None,
            s.system_status,
            s.mode,
            s.heartbeats_seen,
        )
        for a, s in seq.items()
    }


class VehicleSequence:
    """The shard's vehicles through their stages (module doc)."""

    def observe(self, agents=None) -> None:
        """Take what arrived into the vehicles' health (the realtime driver calls this as
        messages arrive, for the vehicles it heard from, :meth:`tick` once a period for all).
        In realtime each message counts at its arrival (the kernel's receive stamp, mapped to
        ground-station time by :attr:`station_time`), so a station that read its sockets late
        does not age what had come in meanwhile; under lockstep, at the step's time."""
        now, at = self.now_s, self.station_time
        for a in self.links if agents is None else agents:
            lk = self.links[a]
            st = lk.state
            s = self.seq[a]
            hb = st.latest.get("HEARTBEAT")
            if hb is not None and st.counts["HEARTBEAT"] != s.heartbeats_seen:
                s.heartbeats_seen = st.counts["HEARTBEAT"]
                t = now if at is None else min(now, at(st.heartbeat_wall_s))
                s.last_heartbeat_s = t
                s.last_heard_s = max(s.last_heard_s, t)
                s.system_status, s.mode = int(hb.system_status), int(hb.custom_mode)
            if st.received != s.messages_seen:
                s.messages_seen = st.received
                t = now if at is None else min(now, at(st.heard_wall_s))
                s.last_heard_s = max(s.last_heard_s, t)
                if not self._stamps_said and at is not None and lk.kernel_stamps is False:
                    self._stamps_said = True
                    self._event(
                        "warning",
                        "no kernel receive stamps on this platform (SO_TIMESTAMPNS): messages "
                        "count as arrived when read, so a station that pauses sees its vehicles "
                        "late (the loss rule still leaves out the time it was not listening)",
                    )

    def _all(self, pred) -> bool:
        return all(pred(a, lk) for a, lk in self.links.items())

    def _check_start(self) -> None:
        why = self.start_check() if self.start_check is not None else None
        if why:
            raise StartError(why)

    def _connect(self) -> None:
        self._check_start()
        if self.signing_key is None:
            signed = [
                a
                for a, lk in self.links.items()
                if "HEARTBEAT" in lk.state.latest
                and lk.state.latest["HEARTBEAT"]._header.incompat_flags & mav.MAVLINK_IFLAG_SIGNED
            ]
            if signed:
                raise StartError(
                    f"vehicle {', '.join(map(str, signed))} signs its MAVLink (MAVLink 2 "
                    "signing) and refuses unsigned commands: give the ground station the key "
                    f"(--signing-key or {SIGNING_KEY_ENV})"
                )
        if self._all(lambda a, lk: "HEARTBEAT" in lk.state.latest):
            self._set_stage(Stage.CONFIGURE)
        elif self._start_clock() - self._stage_since_wall > self.mission.connect_timeout_s:
            missing = [a for a, lk in self.links.items() if "HEARTBEAT" not in lk.state.latest]
            hint = "is tiltswarm sitl running on its MAVLink URL?"
            if self.signing_key is None:
                hint += (
                    " A vehicle that signs (MAVLink 2 signing) answers only a ground station "
                    f"with its key: --signing-key or {SIGNING_KEY_ENV}"
                )
            raise StartError(
                f"vehicle {', '.join(map(str, missing))} unreachable: no HEARTBEAT in "
                f"{self.mission.connect_timeout_s:g} s ({hint})"
            )

    def _configure(self) -> None:
        self._check_start()
        m = self.mission
        rates = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: 1e6 / m.heartbeat_rate_hz,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1e6 * m.control_period_s,
            mav.MAVLINK_MSG_ID_ATTITUDE: 1e6 * m.control_period_s,
            mav.MAVLINK_MSG_ID_ACTUATOR_OUTPUT_STATUS: 1e6 * ACTUATOR_STREAM_S,
        }
        for a, lk in self.links.items():
            s = self.seq[a]
            acks = [k for k in lk.state.acks if k.command == mav.MAV_CMD_SET_MESSAGE_INTERVAL]
            s.configured = sum(k.accepted for k in acks) >= len(rates)
            retry = RETRY_S if self.lockstep else CONFIGURE_RETRY_S
            if not s.configured and self._due(a, retry):
                lk.state.acks[:] = [k for k in lk.state.acks if k not in acks]
                for mid, iv in rates.items():
                    lk.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, iv)
        if all(s.configured for s in self.seq.values()):
            self._set_stage(Stage.READY, "waiting for the coordinator's take-off")
            if self.state is not None:
                self.follow(self.state)  # it may have said so already
        elif self._start_clock() - self._stage_since_wall > CONFIGURE_TIMEOUT_S:
            late = [a for a, s in self.seq.items() if not s.configured]
            raise StartError(
                f"vehicle {', '.join(map(str, late))} did not accept its stream rates in "
                f"{CONFIGURE_TIMEOUT_S:g} s"
            )

    def _arm(self) -> None:
        for a, lk in self.links.items():
            if not lk.armed and self._due(a):
                lk.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
            refused = [
                k
                for k in lk.state.acks
                if k.command == mav.MAV_CMD_COMPONENT_ARM_DISARM and not k.accepted
            ]
            if refused and self.now_s - self._stage_since > 3.0:
                texts = "; ".join(t for _, t in lk.state.texts[-3:])
                raise StartError(f"vehicle {a} refuses to arm ({texts})")
        if self._all(lambda a, lk: lk.armed):
            self._set_stage(Stage.TAKEOFF)

    def _altitude_ok(self, lk: VehicleLink) -> bool:
        p = lk.position_ned
        return p is not None and abs(-p[2] - self.mission.takeoff_altitude_m) < ALT_TOLERANCE_M

    def _holding(self) -> bool:
        return self._all(lambda a, lk: lk.mode == MODE_HOLD and self._altitude_ok(lk))

    def _takeoff(self) -> None:
        alt = self.mission.takeoff_altitude_m
        for a, lk in self.links.items():
            climbing = lk.mode == MODE_TAKEOFF
            there = lk.mode == MODE_HOLD and self._altitude_ok(lk)
            if not (climbing or there) and self._due(a):
                lk.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, alt)
        if not self._holding() and self.now_s - self._stage_since > TAKEOFF_TIMEOUT_S:
            raise StartError(f"{self.name}: take-off did not complete")

    def _inject(self, f: Fault) -> None:
        self.injected.setdefault(f.agent, self.t_mission_s)
        if f.kind == "kill":
            if self.kill_hook is None:
                self._event("warning", f"kill -9 of vehicle {f.agent}: no launcher here", f.agent)
                return
            try:
                self.kill_hook(f.agent)
            except Exception as exc:  # a fault not injected is said, not a crash
                self._event("warning", f"kill -9 of vehicle {f.agent} not done: {exc}", f.agent)
                return
            self._event("fault", f"kill -9 of vehicle {f.agent}", f.agent)
            self.killed.add(f.agent)  # no lockstep step waits for it
            return
        lk = self.links[f.agent]
        unit, ftype = FAULT_UNITS[f.kind]
        lk.command(mav.MAV_CMD_INJECT_FAILURE, unit, ftype, f.instance, f.duration_s)
        what = f"{f.kind} {f.instance}" + (f" for {f.duration_s:g} s" if f.duration_s else "")
        self._event("fault", f"injected on vehicle {f.agent}: {what}", f.agent)

    def _flying(self) -> list[int]:
        return [
            a
            for a, lk in self.links.items()
            if lk.armed and self.now_s - self.seq[a].last_heartbeat_s < 2.0
        ]

    def _land(self) -> None:
        for a, lk in self.links.items():
            hb = lk.state.latest.get("HEARTBEAT")
            alive = hb is not None and self.now_s - self.seq[a].last_heartbeat_s < 2.0
            if alive and lk.armed and lk.mode != MODE_LAND and self._due(a):
                lk.command(mav.MAV_CMD_NAV_LAND)
        if not self._coordinator_seen or (self.orphaned and not self._flying()):
            self._finish()  # no coordinator to say done: landed is done

    def _due(self, a: int, period_s: float = RETRY_S) -> bool:
        s = self.seq[a]
        if self.now_s - s.last_sent_s >= period_s:
            s.last_sent_s = self.now_s
            return True
        return False


def _tilts(lk: VehicleLink) -> list[float] | None:
    """The tilt angles [rad] its vehicle last streamed (ACTUATOR_OUTPUT_STATUS ``actuator[3:6]``,
    onboard.mavlink_server), None before the first."""
    act = lk.state.latest.get("ACTUATOR_OUTPUT_STATUS")
    return list(act.actuator[3:6]) if act is not None else None
