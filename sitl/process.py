"""``tiltswarm sitl``: one simulated vehicle process speaking MAVLink 2.

Consumes: MAVLink 2 over UDP on every ``--mavlink`` link (commands, setpoints, parameters,
ground-station heartbeats); under ``--clock lockstep`` its ground station's end-of-step
markers (``sitl.lockstep_vehicle``).
Publishes: the MAVLink telemetry streams and replies on every link; an MCAP flight log
(``DIR/vehicle<N>.mcap``, topics of :data:`tiltswarm.flightlog.VEHICLE_TOPICS`).

Inside, one loop on one clock: the physics (``sitl.physics``) steps at ``SIM_RATE_HZ``; every
``SIM_RATE_HZ / SMC_RATE_HZ`` steps a control tick reads the links, runs the commander
(modes, failsafes, fault detection), the SMC and the allocator, streams what is due and logs.
All timestamps are simulation time.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path

from onboard.commander import SEV_EMERGENCY, SEV_WARNING, Commander, FlightMode, Reply, Result
from onboard.flight_controller import ActuatorCommand, FlightController
from onboard.mavlink_server import MavlinkServer, Telemetry
from onboard.params import vehicle_params
from onboard.setpoint import Setpoint6
from sitl.battery import Battery
from sitl.fused import CONTROL, ESTIMATE, PHYSICS, FusedVehicle
from sitl.params import SENS_SPECS, SIM_ALIASES, SIM_SPECS, sensor_params, sim_params
from sitl.physics import RigidBodyState, TricopterPhysics
from sitl.sensors import SensorModel
from sitl.uncertainty import DeltaSpec, OnboardUncertainty
from sitl.wind import needs_seed
from tiltswarm import viewer
from tiltswarm.flightlog import VEHICLE_TOPICS, FlightLogWriter
from tiltswarm.geo import DEFAULT_HOME
from tiltswarm.mavlink import DATA, EMPTY, MavLink, batched, mav
from tiltswarm.params import ParamError, ParamTable
from tiltswarm.rotation import euler_from_quat, quat_from_euler

FAULT_KINDS = ("rotor", "tilt", "sensor", "link", "software")
#: Rate of the commander and the battery model; the inner loop runs at SMC_RATE_HZ.
COMMANDER_RATE_HZ = 100
#: How often a control tick reads the MAVLink links when the loop runs behind the clock (the
#: free-running loop reads them before each batch of steps, see SitlVehicle._run_free).
LINK_POLL_HZ = 200
#: Longest wall-clock sleep of the free-running loop between batches of steps.
WAKE_PERIOD_S = 0.02
#: A batch of steps longer than this (simulation time) reads the links on the way, every
#: ``1 / LINK_POLL_HZ``: the loop is behind the clock (flat out, or the machine is busy), and
#: the answers to the telemetry it sends on the way must not wait for the batch's end.
LONG_BATCH_S = WAKE_PERIOD_S
#: Latest a message read is applied, ahead of the simulation's present (simulation time).
HOLD_S = 2 * WAKE_PERIOD_S
#: Most datagrams the free-running loop reads from one link before it steps on: more than a
#: wake-up period of a flood fills the socket's buffer with (it must not lose what a
#: vehicle woken by every message would have read)
MAX_DATAGRAMS = 8192
#: The vehicle's log topics: :data:`tiltswarm.flightlog.VEHICLE_TOPICS` and the channels of
#: the simulated world's options (written only when the option is on).
SITL_TOPICS: dict[str, object] = {
    **VEHICLE_TOPICS,
    **viewer.VEHICLE_VIEWER_TOPICS,
    "/vehicle/uncertainty": (
        "tiltswarm.Uncertainty",
        {
            "title": "delta(s) perturbations applied on board (--uncertainty)",
            "type": "object",
            "properties": {
                "active": {
                    "type": "boolean",
                    "description": "in OFFBOARD: the filters run (else reset, perturbation 0)",
                },
                "input": {
                    "type": "array",
                    "items": {"type": "number"},
                    "minItems": 6,
                    "maxItems": 6,
                    "unit": "m|rad",
                    "description": "added to the setpoint the inner loop tracks, x y z phi "
                    "theta psi [m|rad]",
                },
                "output": {
                    "type": "array",
                    "items": {"type": "number"},
                    "minItems": 6,
                    "maxItems": 6,
                    "unit": "m|rad",
                    "description": "added to the output reported over MAVLink, x y z phi "
                    "theta psi [m|rad]",
                },
            },
            "required": ["active", "input", "output"],
        },
    ),
    "/vehicle/wind": (
        "tiltswarm.Wind",
        {
            "title": "air velocity the airframe flies in (steady + gust + turbulence)",
            "type": "object",
            "properties": {
                "wind_ned_m_s": {
                    "type": "array",
                    "items": {"type": "number"},
                    "minItems": 3,
                    "maxItems": 3,
                    "unit": "m/s",
                    "description": "air velocity, NED [m/s]",
                },
                "gust_m_s": {
                    "type": "number",
                    "unit": "m/s",
                    "description": "1-cosine gust speed along the gust direction [m/s]",
                },
                "turbulence_ned_m_s": {
                    "type": "array",
                    "items": {"type": "number"},
                    "minItems": 3,
                    "maxItems": 3,
                    "unit": "m/s",
                    "description": "Dryden turbulence, NED [m/s]",
                },
            },
            "required": ["wind_ned_m_s", "gust_m_s", "turbulence_ned_m_s"],
        },
    ),
}


class InjectedSoftwareError(RuntimeError):
    """The ``software`` fault: the flight software raises inside its step."""


@dataclass(frozen=True)
class FaultSpec:
    """A fault scheduled from the command line: ``KIND[:INSTANCE]@T[:DURATION]``.

    ``rotor:2@10`` rotor 2 dead from t = 10 s; ``tilt:1@5`` tilt servo 1 stuck from 5 s;
    ``sensor@8`` state estimate frozen from 8 s; ``link@12:3`` every MAVLink link cut from
    12 s for 3 s; ``software@6`` the flight software raises in its step at 6 s (how a vehicle
    whose software fails is failed without its neighbours in the process, :mod:`sitl.host`).
    """

    kind: str
    instance: int
    at_s: float
    duration_s: float = 0.0

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        try:
            what, when = text.split("@")
            kind, _, inst = what.partition(":")
            at, _, dur = when.partition(":")
            spec = cls(kind, int(inst) if inst else 1, float(at), float(dur) if dur else 0.0)
        except ValueError:
            raise ValueError(
                f"bad --fault {text!r}: expected KIND[:INSTANCE]@T[:DURATION], "
                f"KIND one of {', '.join(FAULT_KINDS)}"
            ) from None
        if spec.kind not in FAULT_KINDS:
            raise ValueError(f"bad --fault {text!r}: kind must be one of {', '.join(FAULT_KINDS)}")
        if spec.kind in ("rotor", "tilt") and not 1 <= spec.instance <= 3:
            raise ValueError(f"bad --fault {text!r}: instance must be 1, 2 or 3")
        if not (math.isfinite(spec.at_s) and spec.at_s >= 0 and spec.duration_s >= 0):
            raise ValueError(f"bad --fault {text!r}: times must be finite and non-negative")
        return spec


@dataclass
class VehicleConfig:
    """Everything ``tiltswarm sitl`` takes from its command line."""

    sysid: int
    mavlink_urls: list[str]
    clock: str = "realtime"
    log_dir: Path | None = Path("logs")
    home: tuple[float, float, float] = DEFAULT_HOME
    start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start_yaw_rad: float = 0.0
    seed: int = 0
    signing_key: bytes | None = None
    params: dict[str, float] = field(default_factory=dict)
    faults: list[FaultSpec] = field(default_factory=list)
    duration_s: float = math.inf
    #: ``--uncertainty`` deltas (:func:`sitl.uncertainty.parse_specs`), at most one a channel
    uncertainty: tuple[DeltaSpec, ...] = ()


def parse_clock(text: str) -> tuple[str, float]:
    """``("realtime", 1)``, ``("speedup", F)`` or ``("lockstep", 0)``."""
    if text == "realtime":
        return "realtime", 1.0
    if text == "lockstep":
        return "lockstep", 0.0
    if text.startswith("speedup:"):
        try:
            f = float(text.split(":", 1)[1])
        except ValueError:
            f = math.nan
        if math.isfinite(f) and 0.0 < f <= 1000.0:
            return "speedup", f
        raise ValueError(f"bad --clock {text!r}: speedup factor must be in (0, 1000]")
    raise ValueError(f"bad --clock {text!r}: expected realtime, speedup:F or lockstep")


def split_params(
    overrides: dict[str, float],
) -> tuple[ParamTable, ParamTable, ParamTable]:
    """Route ``--param NAME=VALUE`` overrides to the simulator, sensor and vehicle tables."""
    sim_names = {s.name for s in SIM_SPECS} | set(SIM_ALIASES)
    sens_names = {s.name for s in SENS_SPECS}
    veh = vehicle_params()
    sim_o = {k: v for k, v in overrides.items() if k in sim_names}
    sens_o = {k: v for k, v in overrides.items() if k in sens_names}
    veh_o = {k: v for k, v in overrides.items() if k not in sim_names and k not in sens_names}
    veh.update(veh_o)
    return sim_params(**sim_o), sensor_params(**sens_o), veh


def check_config(cfg: VehicleConfig) -> tuple[ParamTable, ParamTable, ParamTable]:
    """The vehicle's parameter tables (simulator, sensors, vehicle), checked: raises
    :class:`ParamError` naming the parameter before anything is opened."""
    sim_p, sens_p, veh_p = split_params(cfg.params)
    if cfg.clock == "lockstep" and needs_seed(sim_p) and sim_p["SIM_WIND_SEED"] == 0:
        raise ParamError(
            "SIM_WIND_SEED = 0 (none): gusts or turbulence under --clock lockstep need a "
            "seed in [1, 2147483647] (a lockstep run must repeat)"
        )
    if sim_p["SIM_RATE_HZ"] % veh_p["SMC_RATE_HZ"]:
        raise ParamError(
            f"SMC_RATE_HZ = {veh_p['SMC_RATE_HZ']:g} must divide SIM_RATE_HZ = "
            f"{sim_p['SIM_RATE_HZ']:g}"
        )
    return sim_p, sens_p, veh_p


class SitlVehicle:
    """The vehicle: simulated hardware, flight software, MAVLink links and flight log.
    Kept in one piece: one vehicle's clock, sockets, world and log share its step; split,
    each part would reach into the others every step."""

    def __init__(self, cfg: VehicleConfig) -> None:
        self.cfg = cfg
        sim_p, sens_p, veh_p = check_config(cfg)
        n, e, d = cfg.start_ned
        self.physics = TricopterPhysics(
            sim_p, RigidBodyState.at(n, e, d, yaw_rad=cfg.start_yaw_rad)
        )
        self.sensors = SensorModel(sens_p, seed=cfg.seed)
        self.battery = Battery(sim_p)
        self.params = veh_p
        self.fc = FlightController(veh_p)
        #: the compiled step over the three (None where numba is missing: they run as Python)
        self.fused: FusedVehicle | None = None
        if self.physics.jit and self.sensors.jit and self.fc.jit:
            self.fused = FusedVehicle(self.physics, self.sensors, self.fc)
        self._fc_sp: Setpoint6 | None = None  # the setpoint last handed to the controller
        self.divisor = self.physics.rate_hz // self.fc.rate_hz
        self._rate_hz = self.fc.rate_hz  # SMC_RATE_HZ is fixed at start
        #: the --uncertainty deltas, stepped at the control tick in OFFBOARD; None without
        self.delta: OnboardUncertainty | None = None
        if cfg.uncertainty:
            self.delta = OnboardUncertainty(cfg.uncertainty, self.divisor * self.physics.dt)
        self.commander = Commander(veh_p)
        self.server = MavlinkServer(
            cfg.sysid,
            veh_p,
            self.commander,
            self.fc,
            cfg.home,
            self.inject_failure,
            self._param_changed,
        )
        self.links = [
            MavLink(url, cfg.sysid, mav.MAV_COMP_ID_AUTOPILOT1, cfg.signing_key, link_id=i)
            for i, url in enumerate(cfg.mavlink_urls)
        ]
        self.command: ActuatorCommand | None = None
        self._cmd_w: tuple[float, ...] | None = None
        self._cmd_a: tuple[float, ...] | None = None
        self._faults = sorted(cfg.faults, key=lambda f: f.at_s)
        self._link_cut_until = -math.inf
        self._log_every = max(1, round(self.fc.rate_hz / veh_p["LOG_RATE_HZ"]))
        #: the commander (modes, failsafes, fault detection) and the battery run at
        #: COMMANDER_RATE_HZ; the SMC and allocator at every control tick
        self._commander_every = max(1, self.fc.rate_hz // COMMANDER_RATE_HZ)
        self._commander_dt = self._commander_every * self.divisor * self.physics.dt
        self._sp = None
        self._poll_every = max(1, self.fc.rate_hz // LINK_POLL_HZ)
        self._ticks = 0
        self.log: FlightLogWriter | None = None
        if cfg.log_dir is not None:
            meta = {
                "sysid": cfg.sysid,
                "seed": cfg.seed,
                "clock": cfg.clock,
                "home": ",".join(map(str, cfg.home)),
                "sim_rate_hz": self.physics.rate_hz,
                "smc_rate_hz": self.fc.rate_hz,
                "signing": "on" if cfg.signing_key is not None else "off",
            }
            if self.delta is not None:
                meta["uncertainty"] = self.delta.text
            if self.physics.wind is not None:
                meta["wind_seed"] = self.physics.wind.seed
            self.log = FlightLogWriter(
                _unique(Path(cfg.log_dir) / f"vehicle{cfg.sysid}.mcap"),
                SITL_TOPICS,
                metadata=meta,
                flush_clock=(lambda: self.physics.time_s) if cfg.clock == "lockstep" else None,
            )
        self.running = True
        self.poll_in_ticks = True  # the lockstep clock reads the links at step boundaries
        self._reply_link: dict[int, MavLink] = {}
        #: what the free-running loop read and the control tick of its arrival will handle:
        #: (arrival in simulation time, link, messages, from a new peer), in arrival order
        self._inbox: list[tuple[float, MavLink, list, bool]] = []

    # ------------------------------------------------------------------ faults
    def inject_failure(self, unit: int, ftype: int, instance: int, duration_s: float) -> Reply:
        """``MAV_CMD_INJECT_FAILURE`` (and ``--fault``): break simulated hardware."""
        ph = self.physics
        ok = ftype in (mav.FAILURE_TYPE_OK, mav.FAILURE_TYPE_OFF, mav.FAILURE_TYPE_STUCK)
        if not ok:
            return Reply(Result.UNSUPPORTED, f"failure type {ftype} not simulated")
        clear = ftype == mav.FAILURE_TYPE_OK
        if unit == mav.FAILURE_UNIT_SYSTEM_MOTOR:
            if not 1 <= instance <= 3:
                return Reply(Result.DENIED, f"rotor instance {instance} (1..3)")
            ph.rotor_dead[instance - 1] = not clear
            what = f"rotor {instance} {'restored' if clear else 'dead'}"
        elif unit == mav.FAILURE_UNIT_SYSTEM_SERVO:
            if not 1 <= instance <= 3:
                return Reply(Result.DENIED, f"servo instance {instance} (1..3)")
            ph.tilt_stuck[instance - 1] = not clear
            what = f"tilt servo {instance} {'restored' if clear else 'stuck'}"
        elif unit == mav.FAILURE_UNIT_SENSOR_GPS:
            self.sensors.frozen = None if clear else self.sensors.estimate(ph.time_s, ph._s)
            what = f"state estimate {'restored' if clear else 'frozen'}"
        elif unit == mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL:
            if clear:
                self._link_cut_until = -math.inf
            else:
                dur = duration_s if duration_s > 0 else math.inf
                self._link_cut_until = ph.time_s + dur
            what = "MAVLink restored" if clear else f"MAVLink cut for {duration_s:g} s"
        else:
            return Reply(Result.UNSUPPORTED, f"failure unit {unit} not simulated")
        self._log_event("fault", f"injected: {what}", SEV_WARNING)
        return Reply(Result.ACCEPTED)

    def _apply_scheduled_faults(self) -> None:
        t = self.physics.time_s
        units = {
            "rotor": mav.FAILURE_UNIT_SYSTEM_MOTOR,
            "tilt": mav.FAILURE_UNIT_SYSTEM_SERVO,
            "sensor": mav.FAILURE_UNIT_SENSOR_GPS,
            "link": mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL,
        }
        while self._faults and self._faults[0].at_s <= t + 1e-9:
            f = self._faults.pop(0)
            if f.kind == "software":
                raise InjectedSoftwareError(f"injected software fault at {f.at_s:g} s (--fault)")
            ftype = mav.FAILURE_TYPE_OFF if f.kind in ("rotor", "link") else mav.FAILURE_TYPE_STUCK
            self.inject_failure(units[f.kind], ftype, f.instance, f.duration_s)

    def _param_changed(self, name: str, value: float) -> None:
        if name == "LOG_RATE_HZ":
            self._log_every = max(1, round(self.fc.rate_hz / value))

    # ------------------------------------------------------------------ links
    @property
    def link_cut(self) -> bool:
        return self.physics.time_s < self._link_cut_until

    def poll_links(self) -> int:
        """Read and handle every message waiting on the links; returns how many."""
        cut = self.link_cut
        n = 0
        now = self.physics.time_s
        for link in self.links:
            link.cut = cut
            peers = len(link.peers)
            for msg in link.recv():
                n += 1
                self._reply_link[msg.get_srcSystem()] = link
                self.server.handle(msg, link.send, now)
            if len(link.peers) > peers:  # a new ground station: say who we are at once
                link.send(self.server.heartbeat())
        return n

    def link_for(self, msg) -> MavLink:
        """The link a message's sender talks to us on (the first link if unknown)."""
        return self._reply_link.get(msg.get_srcSystem(), self.links[0])

    def _broadcast(self, msg) -> None:
        for link in self.links:
            link.send(msg)

    def _read_links(self, wall0: float, sim0: float, factor: float, hold_s: float) -> None:
        """Read every datagram waiting on the links into the inbox, each with the simulation
        time of its arrival, at most ``hold_s`` of simulation time ahead of the present step:
        the control tick of that time handles it (:meth:`_handle_inbox`). The arrival is the
        kernel's receive stamp counted from the anchor ``(wall0, sim0)``: the wall time at
        which the simulation last stood at the present (the end of the last batch of steps,
        when its telemetry had left), so a vehicle that woke late does not age the answers to
        its late telemetry by its own delay. Links are read whole here, whatever a link cut
        says: the cut is decided at the tick of arrival."""
        ph = self.physics
        now_sim = ph.time_s
        latest = now_sim + hold_s
        offset = None
        inbox = self._inbox
        n0 = len(inbox)
        for link in self.links:
            sock = link.sock
            link.cut = False
            for _ in range(MAX_DATAGRAMS):
                peers = len(link.peers)
                msgs = link.recv(1)
                got = sock.got
                if got is EMPTY and not msgs:
                    break
                if got is DATA and sock.stamp is not None:
                    if offset is None:
                        offset = time.time() - time.monotonic()
                    arrived = sim0 + (sock.stamp - offset - wall0) * factor
                else:
                    arrived = sim0 + (time.monotonic() - wall0) * factor
                arrived = now_sim if arrived < now_sim else min(arrived, latest)
                new_peer = len(link.peers) > peers
                if msgs or new_peer:
                    inbox.append((arrived, link, msgs, new_peer))
                if got is EMPTY:
                    break
            link.cut = self.link_cut
        if len(self.links) > 1 and len(inbox) > n0 + 1:
            inbox.sort(key=_arrival)

    def _handle_inbox(self, t: float) -> None:
        """Handle what arrived before the control tick at ``t`` (half a step past it: the tick
        at t runs once the clock is half a step past t); a link cut at t drops it."""
        inbox = self._inbox
        limit = t + 0.5 * self.physics.dt
        cut = self.link_cut
        n = 0
        with batched(self.links):
            for arrived, link, msgs, new_peer in inbox:
                if arrived >= limit:
                    break
                n += 1
                if cut:
                    continue
                for msg in msgs:
                    self._reply_link[msg.get_srcSystem()] = link
                    self.server.handle(msg, link.send, t)
                if new_peer:  # a new ground station: say who we are at once
                    link.send(self.server.heartbeat())
        del inbox[:n]

    # ------------------------------------------------------------------ the loop
    def step(self) -> None:
        """One physics step, preceded by a control tick when one is due."""
        ph = self.physics
        if ph.steps % self.divisor == 0:
            self._control_tick()
        if self.fused is not None:
            self.fused.run(PHYSICS)
        elif self.command is not None:
            ph.step(self.command.rotor_speed_rad_s, self.command.tilt_rad)
        else:
            ph.step((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))

    def steps_to(self, target_s: float) -> None:
        """Step until simulation time reaches ``target_s`` (to the nearest step)."""
        ph = self.physics
        half = 0.5 * ph.dt
        while ph.time_s + half < target_s:
            self.advance(round((target_s - ph.time_s) / ph.dt))

    def advance(self, max_steps: int) -> int:
        """At most ``max_steps`` (>= 1) physics steps: the control ticks from here on that do
        nothing but estimate, control and step (:meth:`_quiet_ticks`) in one compiled call,
        else one :meth:`step`. Returns the steps taken. The same flight either way: a quiet
        tick is one whose Python part (commander, log, telemetry, faults, messages) has
        nothing to do."""
        ph, f, div = self.physics, self.fused, self.divisor
        if f is None or ph.steps % div:
            self.step()
            return 1
        n = self._quiet_ticks(max_steps // div)
        if n == 0:
            self.step()
            return 1
        f.steps(n * div, div)
        self._ticks += n
        # the last tick's commands, as the next commander tick reads them (self.command, the
        # whole ActuatorCommand, is built again at the next tick that reads it)
        w0, w1, w2, a0, a1, a2 = f.cmd.tolist()
        self._cmd_w, self._cmd_a = (w0, w1, w2), (a0, a1, a2)
        if not self.poll_in_ticks:  # the links' cut as the last tick set it
            cut = (ph.steps - div) * ph.dt < self._link_cut_until
            for link in self.links:
                link.cut = cut
        return n * div

    def _quiet_ticks(self, most: int) -> int:
        """How many control ticks from the present one (at most ``most``) would do nothing
        but estimate, control and step: no commander or battery tick, no log record, no
        telemetry or text due, no fault due, no message to apply, no delta to step, a
        setpoint the controller tracks."""
        c, server = self.commander, self.server
        if (
            most <= 0
            or self.poll_in_ticks
            or self.delta is not None
            or self._sp is None
            or self._sp is not self._fc_sp
            or c.blind_descent
            or c.events
            or server.setpoints_received
            or server.has_pending_text
        ):
            return 0
        k = self._ticks
        every = [self._commander_every]
        if self.log is not None:
            every += [self._log_every, self._rate_hz]
        n = min(min(-(-k // m) * m for m in every) - k, most)
        ph = self.physics
        due = server.next_due_s() - 1e-9
        fault = self._faults[0].at_s - 1e-9 if self._faults else math.inf
        arrival = self._inbox[0][0] if self._inbox else math.inf
        half = 0.5 * ph.dt
        for j in range(n):
            t = (ph.steps + j * self.divisor) * ph.dt
            if t >= due or t >= fault or arrival < t + half:
                return j
        return n

    def _control_tick(self) -> None:
        ph, c = self.physics, self.commander
        t = ph.time_s
        if self._faults:
            self._apply_scheduled_faults()
        if self.poll_in_ticks:
            if self._ticks % self._poll_every == 0:
                self.poll_links()
        else:
            cut = self.link_cut
            for link in self.links:
                link.cut = cut
            if self._inbox and self._inbox[0][0] < t + 0.5 * ph.dt:
                self._handle_inbox(t)
        f = self.fused
        if f is not None:
            f.run(ESTIMATE)
            est = f.estimate()
        else:
            est = self.sensors.estimate(t, ph._s)
        if self._ticks % self._commander_every == 0:
            act = ph.actuators
            self.battery.step(self._commander_dt, act.rotor_speed_rad_s)
            self._sp = c.tick(
                t,
                est,
                self._cmd_w,
                tuple(act.rotor_speed_rad_s),
                self._cmd_a,
                tuple(act.tilt_rad),
                self.battery.remaining_pct,
            )
            ph.armed = c.armed
            self.fc.set_airborne(c.armed and not c.landed)  # the SMC's integral gate
        sp = self._command(est)
        if self.command is None:
            self._cmd_w = self._cmd_a = None
        else:
            self._cmd_w = self.command.rotor_speed_rad_s
            self._cmd_a = self.command.tilt_rad
        if c.events:
            for ev in c.drain_events():
                self._log_event(ev.kind, ev.text, ev.severity, ev.mode.name)
        if self.server.setpoints_received:  # drained with or without a log
            received = self.server.drain_setpoints_received()
            if self.log is not None:
                for rx_s, stamp_ms in received:
                    self.log.write(
                        "/vehicle/setpoint_rx",
                        round(rx_s * 1e9),
                        {"stamp_ms": stamp_ms, "age_ms": rx_s * 1e3 - stamp_ms},
                    )
        if self.log is not None:
            if self._ticks % self._log_every == 0:
                self._log_tick(est, sp)
            if self._ticks % self._rate_hz == 0:
                self._log_slow()
        self._ticks += 1
        if t >= self.server.next_due_s() - 1e-9 or self.server.has_pending_text:
            with batched(self.links):  # what falls due together leaves in one datagram a link
                self.server.send_due(self._telemetry(est), self._broadcast)

    def _command(self, est) -> Setpoint6 | None:
        """The control tick's actuator commands (:attr:`command`, held over the steps to the
        next tick): a blind descent, rotors off without a setpoint, else the flight
        controller's tick on ``est``. Returns the setpoint tracked (the perturbed one)."""
        c, f, sp = self.commander, self.fused, self._sp
        if c.blind_descent or sp is None:
            self.command = self.fc.blind_descent() if c.blind_descent else None
            if f is not None:
                cmd = self.command
                f.hold(*((cmd.rotor_speed_rad_s, cmd.tilt_rad) if cmd else ((0.0,) * 3,) * 2))
            if self.delta is not None:
                self.delta.idle()
            return sp
        if self.delta is not None:
            sp = self._perturb(sp, est)
        if sp is not self._fc_sp:
            self.fc.setpoint = self._fc_sp = sp
        if f is not None:
            f.run(CONTROL)
            self.command = f.command()
        else:
            self.command = self.fc.update(est)
        return sp

    def _perturb(self, sp: Setpoint6, est) -> Setpoint6:
        """Step the deltas in OFFBOARD (reset them elsewhere); the setpoint the inner loop
        tracks: ``sp`` plus the input perturbation."""
        d = self.delta
        if self.commander.mode != FlightMode.OFFBOARD:
            d.idle()
            return sp
        d.tick(sp.values6, est.outputs6)
        if not d.has_input:
            return sp
        di = d.input
        return Setpoint6(
            sp.north_m + di[0],
            sp.east_m + di[1],
            sp.down_m + di[2],
            sp.roll_rad + di[3],
            sp.pitch_rad + di[4],
            sp.yaw_rad + di[5],
            sp.vel_ned_m_s,
            sp.acc_ned_m_s2,
            sp.euler_rate_rad_s,
            sp.euler_acc_rad_s2,
        )

    def _telemetry(self, est) -> Telemetry:
        s = self.physics._s
        bad = sum(link.stats.bad_frames for link in self.links)
        q = (s[6], s[7], s[8], s[9])
        n, e, d, roll, pitch, yaw = est.outputs6
        dl = self.delta
        if dl is not None and dl.active and dl.has_output:  # the output the vehicle reports
            do = dl.output
            n, e, d = n + do[0], e + do[1], d + do[2]
            if do[3] or do[4] or do[5]:
                roll, pitch, yaw = roll + do[3], pitch + do[4], yaw + do[5]
                q = quat_from_euler(roll, pitch, yaw)
        return Telemetry(
            self.physics.time_s,
            n,
            e,
            d,
            est.vn_m_s,
            est.ve_m_s,
            est.vd_m_s,
            q,
            roll,
            pitch,
            yaw,
            est.p_rad_s,
            est.q_rad_s,
            est.r_rad_s,
            self.battery.voltage_v,
            self.battery.current_a,
            self.battery.remaining_pct,
            bad,
            rotor_speed_rad_s=tuple(self.physics.actuators.rotor_speed_rad_s),
            tilt_rad=tuple(self.physics.actuators.tilt_rad),
        )

    # ------------------------------------------------------------------ logging
    def _log_event(self, kind: str, text: str, severity: int, mode: str | None = None) -> None:
        self.server.statustext(severity, text)
        if self.log is not None:
            self.log.write(
                "/vehicle/events",
                self._now_ns(),
                {
                    "kind": kind,
                    "text": text,
                    "severity": severity,
                    "mode": mode or self.commander.mode.name,
                },
            )
            t = self._now_ns()
            name = f"vehicle{self.cfg.sysid}"
            self.log.write("/vehicle/log", t, viewer.log_entry(t, name, text, severity))

    def _now_ns(self) -> int:
        return self.physics.steps * round(1e9 / self.physics.rate_hz)

    def _log_tick(self, est, sp) -> None:
        log, ph = self.log, self.physics
        assert log is not None
        t = self._now_ns()
        if sp is not None:
            log.write(
                "/vehicle/setpoint",
                t,
                {
                    "x_m": sp.north_m,
                    "y_m": sp.east_m,
                    "z_m": sp.down_m,
                    "roll_rad": sp.roll_rad,
                    "pitch_rad": sp.pitch_rad,
                    "yaw_rad": sp.yaw_rad,
                    "vel_ned_m_s": list(sp.vel_ned_m_s),
                    "acc_ned_m_s2": list(sp.acc_ned_m_s2),
                    "mode": self.commander.mode.name,
                },
            )
        log.write(
            "/vehicle/output",
            t,
            {
                "x_m": est.north_m,
                "y_m": est.east_m,
                "z_m": est.down_m,
                "roll_rad": est.roll_rad,
                "pitch_rad": est.pitch_rad,
                "yaw_rad": est.yaw_rad,
                "vel_ned_m_s": [est.vn_m_s, est.ve_m_s, est.vd_m_s],
                "euler_rate_rad_s": [est.roll_rate_rad_s, est.pitch_rate_rad_s, est.yaw_rate_rad_s],
            },
        )
        if self._ticks % (5 * self._log_every) == 0:  # the full state at a fifth of the rate
            self._log_state(t)
        if self.delta is not None:
            dl = self.delta
            log.write(
                "/vehicle/uncertainty",
                t,
                {"active": dl.active, "input": dl.input, "output": dl.output},
            )
        cmd = self.command
        log.write(
            "/vehicle/actuators",
            t,
            {
                "rotor_speed_rad_s": list(ph.actuators.rotor_speed_rad_s),
                "tilt_rad": list(ph.actuators.tilt_rad),
                "rotor_cmd_rad_s": list(cmd.rotor_speed_rad_s) if cmd else [0.0, 0.0, 0.0],
                "tilt_cmd_rad": list(cmd.tilt_rad) if cmd else list(ph.actuators.tilt_rad),
                "wrench_cmd": list(cmd.smc.wrench) if cmd else [0.0] * 6,
                "saturated": bool(cmd.allocation.saturated) if cmd else False,
            },
        )

    def _log_state(self, t: int) -> None:
        ph = self.physics
        s = ph._s
        self._log_scene(t)
        self.log.write(
            "/vehicle/state",
            t,
            {
                "position_ned_m": s[0:3],
                "velocity_ned_m_s": s[3:6],
                "q_wxyz": s[6:10],
                "body_rate_rad_s": s[10:13],
                "euler_rad": list(euler_from_quat(*s[6:10])),
                "on_ground": ph.on_ground,
            },
        )
        w = ph.wind
        if w is not None:
            self.log.write(
                "/vehicle/wind",
                t,
                {
                    "wind_ned_m_s": list(w.ned),
                    "gust_m_s": w.gust_m_s,
                    "turbulence_ned_m_s": list(w.turbulence_ned),
                },
            )

    def _log_scene(self, t: int) -> None:
        """The vehicle as it flies, for a 3D view: its true pose, its airframe with the rotors at
        their tilt angles, its place on the globe (Foxglove's schemas, :mod:`tiltswarm.viewer`)."""
        ph = self.physics
        s = ph._s
        for topic, msg in viewer.vehicle_scene(
            t, self.cfg.sysid, s[0:3], s[6:10], ph.geometry, ph.actuators.tilt_rad, self.cfg.home
        ):
            self.log.write(topic, t, msg)

    def _log_slow(self) -> None:
        log = self.log
        assert log is not None
        t = self._now_ns()
        b = self.battery
        log.write(
            "/vehicle/battery",
            t,
            {
                "voltage_v": b.voltage_v,
                "current_a": b.current_a,
                "remaining_pct": b.remaining_pct,
                "consumed_mah": b.consumed_mah,
            },
        )
        by_reason: dict[str, int] = dict(self.server.rejected)
        for link in self.links:
            for k, v in link.stats.by_reason.items():
                by_reason[k] = by_reason.get(k, 0) + v
        log.write(
            "/vehicle/link",
            t,
            {
                "rx_messages": sum(lk.stats.rx_messages for lk in self.links),
                "tx_messages": sum(lk.stats.tx_messages for lk in self.links),
                "bad_frames": sum(lk.stats.bad_frames for lk in self.links),
                "bad_signature": sum(lk.stats.bad_signature for lk in self.links),
                "rejected": self.server.rejected_total,
                "ignored_other_target": self.server.ignored_other_target,
                "by_reason": by_reason,
            },
        )

    # ------------------------------------------------------------------ clocks
    def run(self) -> int:
        """Fly alone in this process (:class:`sitl.host.VehicleHost` of one vehicle)."""
        from sitl.host import VehicleHost

        return VehicleHost([self]).run()

    def free_run(self, factor: float):
        """Realtime (factor 1) or speedup: simulation time follows the wall clock x factor.

        The loop sleeps in ``WAKE_PERIOD_S`` batches of wall time: each wake-up costs about
        0.1 ms of CPU on the project's machine, with cold caches on top, so waking at every
        2.5 ms control tick would cost more than the simulation itself. A batch ends early
        when a telemetry message falls due, so telemetry leaves at its timestamp (the streams'
        periods are multiples of the batch: no more wake-ups than the batches, and the ground
        station's setpoint comes back within a few ms instead of up to a batch later).

        Simulation time starts on the machine-wide grid of ``WAKE_PERIOD_S / factor`` of the
        monotonic clock (:func:`_on_grid`): every vehicle of a swarm sends its telemetry of a
        period at the same wall-clock instants, so the ground station takes the swarm's
        telemetry in a few wake-ups instead of one per vehicle (30 vehicles in real time: 39
        setpoints a second each instead of 29, and 4.7 % of a core a vehicle instead of 5.4 %).

        A message does not wake the loop: the kernel stamps each datagram as it arrives
        (``SO_TIMESTAMPNS``), the loop reads the links when it wakes, before it catches the
        simulation up to the present, and the control tick of each message's arrival handles
        it on the way - the same tick as if the message had woken the loop, for the price of
        no wake-up (a setpoint and a heartbeat of the ground station each cost one before).
        Replies (COMMAND_ACK, PARAM_VALUE, ...) leave at that wake-up, at most a batch after
        their arrival. Arrivals count from the end of the last batch of steps (``anchor``),
        when the simulation stood at the present and its telemetry had left. Behind the clock
        (flat out, or a busy machine) a batch of steps longer than a wake-up's reads the links
        on the way, every ``1 / LINK_POLL_HZ`` of simulation time, and what it reads is applied
        at the next tick, as a vehicle woken by each message did.

        A generator: each ``next()`` flies one batch and yields the wall time (monotonic) at
        which it wants the next (now or earlier: at once), so that one process can fly several
        vehicles (:mod:`sitl.host`); it returns when the flight is over.
        """
        ph = self.physics
        dt = ph.dt
        self.poll_in_ticks = False
        for link in self.links:
            link.stamp_arrivals()
        read_every = self._poll_every * self.divisor
        long_batch = max(read_every, round(LONG_BATCH_S / dt))
        hold_s = HOLD_S  # 0 while behind the clock: what is read is applied at the next tick
        # simulation time 0 on the machine-wide grid of WAKE_PERIOD_S / factor (the monotonic
        # clock is one for every process): the vehicles of a swarm then send their telemetry
        # of a period together, and a ground station takes them in one wake-up, not N
        wall0 = _on_grid(time.monotonic(), ph.time_s, factor)
        sim0 = ph.time_s
        anchor = (wall0, sim0)  # (wall, simulation) time when the simulation last was now
        while self.running and ph.time_s < self.cfg.duration_s:
            now = time.monotonic()
            target = min(sim0 + (now - wall0) * factor, self.cfg.duration_s)
            if target - ph.time_s > 0.5 * max(1.0, factor):  # fell far behind: do not spiral
                wall0, sim0 = _on_grid(now, ph.time_s, factor), ph.time_s
                target = ph.time_s + dt * self.divisor
            self._read_links(*anchor, factor, hold_s)
            n = 0
            while ph.time_s + 0.5 * dt < target and n < 4000:
                if n >= long_batch and n % read_every == 0:  # behind: at the next tick
                    self._read_links(*anchor, factor, 0.0)
                # up to the next read of the links, the batch's end or the target
                reads = max(long_batch, (n // read_every + 1) * read_every)
                left = round((target - ph.time_s) / dt)
                n += self.advance(max(1, min(reads - n, 4000 - n, left)))
            anchor = (time.monotonic(), ph.time_s)
            if ph.time_s + 0.5 * dt < target:
                hold_s = 0.0
                yield 0.0  # behind the clock: no sleep
                continue
            hold_s = HOLD_S
            next_tick_sim = (ph.steps // self.divisor + 1) * self.divisor * dt
            # sleep a batch, but wake for the next telemetry message that falls due, so it
            # leaves at its timestamp (a 50 Hz stream: as many wake-ups as the batches); the
            # tick at time T runs once the clock is half a step past it
            due_sim = max(self.server.next_due_s(), next_tick_sim) + 0.6 * dt
            wake = max(
                wall0 + (next_tick_sim - sim0) / factor,
                min(now + WAKE_PERIOD_S, wall0 + (due_sim - sim0) / factor),
            )
            yield wake

    def close(self) -> None:
        self.running = False
        if self.log is not None:
            self.log.close()
        for link in self.links:
            link.close()

    def kill(self) -> None:
        """End as SIGKILL ends a vehicle's process: silent on every link at once, the log
        left as far as it had reached the file (no footer: a reader sees it cut off)."""
        self.running = False
        if self.log is not None:
            self.log.abandon()
            self.log = None
        for link in self.links:
            link.close()

    def fail(self, why: str) -> None:
        """The vehicle's software failed in its step (``why``): EMERGENCY and the reason on
        every link, the reason in the log, the log closed whole; then the vehicle is silent."""
        c = self.commander
        c.hardware_fault = f"internal error: {why}"
        text = f"flight software failed: {why}"
        try:
            if self.log is not None:
                self.log.write(
                    "/vehicle/events",
                    self._now_ns(),
                    {"kind": "fault", "text": text, "severity": SEV_EMERGENCY, "mode": c.mode.name},
                )
            hb = self.server.heartbeat()
            data = text.encode("ascii", "replace")
            chunks = [data[i : i + 50] for i in range(0, min(len(data), 200), 50)]
            for link in self.links:
                link.send(hb)
                for chunk in chunks:
                    link.send(mav.MAVLink_statustext_message(SEV_EMERGENCY, chunk, 0, 0))
        finally:
            self.close()


def _arrival(entry: tuple) -> float:
    return entry[0]


def _on_grid(now: float, t_sim: float, factor: float) -> float:
    """The wall time, not before ``now``, for simulation time ``t_sim`` such that every multiple
    of :data:`WAKE_PERIOD_S` of simulation time falls on the machine-wide grid of
    ``WAKE_PERIOD_S / factor`` of the monotonic clock (one clock for every process)."""
    grid = WAKE_PERIOD_S / factor
    phase = (t_sim % WAKE_PERIOD_S) / factor
    return math.ceil((now - phase) / grid) * grid + phase


def _unique(path: Path) -> Path:
    if not path.exists():
        return path
    for i in range(1, 10000):
        p = path.with_name(f"{path.stem}-{i}{path.suffix}")
        if not p.exists():
            return p
    raise FileExistsError(path)


def main(cfg: VehicleConfig) -> int:
    """One vehicle alone in this process (:func:`sitl.host.main` flies several)."""
    from sitl.host import main as host_main

    return host_main([cfg])
