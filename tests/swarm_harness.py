"""A realtime swarm on real processes, for the tests that start ``tiltswarm gs`` themselves.

:class:`Swarm` starts three ``tiltswarm sitl`` vehicles (realtime clock, MCAP logs), each with
a second MAVLink link watched by a passive :class:`Observer` (it never sends a GCS HEARTBEAT,
so it never stands in for the ground station), writes a short triangle mission for them, starts
``tiltswarm gs`` on it and cleans everything up, whatever happened. The children inherit the
test's environment without ``TILTSWARM_SIGNING_KEY`` / ``TILTSWARM_ZENOH_AUTH`` (a test says
when it wants them).
"""

from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import tomli_w

from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import free_tcp_port, free_udp_port, sitl_argv, tiltswarm_argv
from tiltswarm.mavlink import mav

ALT_M = 1.5
#: formation slots (north, east) around the reference, and the take-off points (0.4 m out)
SLOTS = {1: (1.0, 0.0), 2: (-0.5, 0.866), 3: (-0.5, -0.866)}
STARTS = {a: (1.4 * n, 1.4 * e) for a, (n, e) in SLOTS.items()}
OBSERVER_SYSID = 250  # not the ground station's 255: the vehicles reply to it on its own link
#: environment variables of the swarm's secrets, kept from the children unless asked for
SECRET_ENV = ("TILTSWARM_SIGNING_KEY", "TILTSWARM_ZENOH_AUTH")


def triangle_mission(
    gs_ports: Mapping[int, int],
    swarm: str,
    name: str,
    duration_s: float,
    connect_timeout_s: float = 20.0,
) -> dict:
    """The three agents of :data:`SLOTS` in a triangle at :data:`ALT_M`, agent 1 pinned."""
    k = {"num": [1.0, 3.0], "den": [1.0, 1.0]}
    return {
        "name": name,
        "swarm": swarm,
        "duration_s": duration_s,
        "law": {"form": "incremental", "sigma": "auto", "gain_margin": 2.0},
        "controller": dict.fromkeys(("x", "y", "z", "phi", "theta", "psi"), k),
        "agents": [
            {"sysid": a, "mavlink": f"udpout:127.0.0.1:{gs_ports[a]}", "start": list(STARTS[a])}
            for a in SLOTS
        ],
        "graph": {"edges": [[1, 2, 1.0], [2, 3, 1.0], [1, 3, 1.0]], "pinning": {"1": 1.0}},
        "reference": [{"t": 0.0, "r": [0.0, 0.0, -ALT_M, 0.0, 0.0, 0.0]}],
        "formation": [
            {
                "t": 0.0,
                "name": "triangle",
                "offsets": {str(a): [n, e, 0.0, 0.0, 0.0, 0.0] for a, (n, e) in SLOTS.items()},
            }
        ],
        "health": {
            "heartbeat_rate_hz": 10.0,
            "missed_heartbeats": 3,
            "connect_timeout_s": connect_timeout_s,
        },
    }


@dataclass
class Observer:
    """A passive MAVLink listener on a vehicle's second link: it announces itself with a
    non-GCS HEARTBEAT (the vehicle answers only peers that have talked to it) and records the
    wall time of every mode change it sees. ``signing_key``: for a vehicle that signs (its
    HEARTBEATs would be refused, and counted as bad signatures, without it)."""

    sysid: int
    port: int
    signing_key: bytes | None = None
    link: VehicleLink = field(init=False)
    modes: list[tuple[float, int, bool]] = field(default_factory=list)  # wall, mode, armed
    _last_beat: float = -math.inf

    def __post_init__(self) -> None:
        self.link = VehicleLink(
            f"udpout:127.0.0.1:{self.port}",
            self.sysid,
            sysid=OBSERVER_SYSID,
            signing_key=self.signing_key,
        )
        self.link.send_heartbeats = False

    def poll(self) -> None:
        now = time.monotonic()
        if now - self._last_beat >= 0.5:
            self._last_beat = now
            self.link.send(
                mav.MAVLink_heartbeat_message(
                    mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3
                )
            )
        self.link.poll()
        hb = self.link.state.latest.get("HEARTBEAT")
        if hb is not None and (
            not self.modes or self.modes[-1][1:] != (hb.custom_mode, self.link.armed)
        ):
            self.modes.append((self.link.state.heartbeat_wall_s, hb.custom_mode, self.link.armed))

    @property
    def mode(self) -> int | None:
        return self.link.mode

    @property
    def armed(self) -> bool:
        return self.link.armed

    @property
    def altitude_m(self) -> float:
        p = self.link.position_ned
        return math.nan if p is None else -p[2]

    @property
    def vehicle_time_s(self) -> float:
        """The vehicle's clock as its latest stamped telemetry says (-inf: none yet)."""
        stamps = [
            m.time_boot_ms
            for t in ("ATTITUDE", "LOCAL_POSITION_NED")
            if (m := self.link.state.latest.get(t)) is not None
        ]
        return max(stamps) / 1000.0 if stamps else -math.inf

    def first(self, mode: int, after: float) -> float | None:
        return next((t for t, m, _ in self.modes if m == mode and t >= after), None)


def stderr_ok(path: Path) -> str:
    """The text of a child's stderr file, which must hold no Python traceback."""
    text = path.read_text(errors="replace")
    assert "Traceback" not in text, f"{path.name}:\n{text[-3000:]}"
    return text


def child_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in SECRET_ENV}
    env.update(extra or {})
    return env


class Swarm:
    """Vehicles 1-3 of :data:`SLOTS` and their observers, then ``tiltswarm gs`` (use as a
    context manager: every child still running at the end is killed, every link closed).

    Files in ``tmp``: ``v<N>.err`` (vehicle stderr), ``gs.out`` / ``gs.err``, ``vehicles/``
    (``vehicle<N>.mcap``), ``gs/`` (``gs.mcap``), ``mission.toml``.
    """

    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.gs_ports = {a: free_udp_port() for a in SLOTS}
        self.obs_ports = {a: free_udp_port() for a in SLOTS}
        self.zenoh_port = free_tcp_port()
        self.vlog, self.gslog = tmp / "vehicles", tmp / "gs"
        self.vehicles: dict[int, subprocess.Popen] = {}
        self.observers: dict[int, Observer] = {}
        self.gs: subprocess.Popen | None = None
        #: more work for every :meth:`poll_all` (a test's own links, say)
        self.pollers: list[Callable[[], None]] = []
        self._files: list = []

    def __enter__(self) -> Swarm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def err_file(self, name: str):
        f = open(self.tmp / name, "wb")  # noqa: SIM115 (closed in close())
        self._files.append(f)
        return f

    def write_mission(
        self, name: str, duration_s: float, swarm_prefix: str = "swarm", **kw
    ) -> Path:
        path = self.tmp / "mission.toml"
        doc = triangle_mission(
            self.gs_ports, f"{swarm_prefix}{self.zenoh_port}", name, duration_s, **kw
        )
        path.write_text(tomli_w.dumps(doc))
        return path

    def start_vehicles(
        self,
        extra: Callable[[int], Sequence[str]] = lambda a: (),
        env: Callable[[int], Mapping[str, str] | None] = lambda a: None,
        observer_key: bytes | None = None,
    ) -> None:
        """Start every vehicle (``extra(a)``: more arguments, ``env(a)``: more environment)
        and its observer."""
        for a, (n, e) in STARTS.items():
            args = ["--mavlink", f"udpin:127.0.0.1:{self.obs_ports[a]}", f"--start={n},{e}"]
            args += ["--seed", str(a), *extra(a)]
            self.vehicles[a] = subprocess.Popen(
                sitl_argv(a, self.gs_ports[a], "realtime", self.vlog, args),
                stdout=subprocess.DEVNULL,
                stderr=self.err_file(f"v{a}.err"),
                env=child_env(env(a)),
                start_new_session=True,
            )
            self.observers[a] = Observer(a, self.obs_ports[a], observer_key)

    def start_gs(
        self, mission: Path, extra: Sequence[str] = (), env: Mapping[str, str] | None = None
    ) -> subprocess.Popen:
        argv = [*tiltswarm_argv(), "gs", str(mission), "--log", str(self.gslog)]
        argv += ["--zenoh-listen", f"tcp/127.0.0.1:{self.zenoh_port}", *extra]
        self.gs = subprocess.Popen(
            argv,
            stdout=self.err_file("gs.out"),
            stderr=self.err_file("gs.err"),
            env=child_env(env),
            start_new_session=True,
        )
        return self.gs

    def gs_text(self, name: str = "gs.err") -> str:
        for f in self._files:
            f.flush()
        return (self.tmp / name).read_text(errors="replace")

    def poll_all(self) -> None:
        for o in self.observers.values():
            o.poll()
        for p in self.pollers:
            p()
        for a, p in self.vehicles.items():
            assert p.poll() is None, f"vehicle {a} exited: {(self.tmp / f'v{a}.err').read_text()}"

    def wait(self, what: str, pred: Callable[[], bool], timeout_s: float) -> None:
        """Poll everything until ``pred()`` holds; fail naming ``what`` after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll_all()
            if pred():
                return
            assert time.monotonic() < deadline, f"{what} within {timeout_s} s: " + ", ".join(
                f"{a}: mode {o.mode}, {o.altitude_m:.2f} m" for a, o in self.observers.items()
            )
            time.sleep(0.01)

    def wait_heartbeats(self, timeout_s: float = 30.0) -> None:
        self.wait(
            "a HEARTBEAT from every vehicle",
            lambda: all(o.modes for o in self.observers.values()),
            timeout_s,
        )

    def wait_vehicle_time(self, advance_s: float, timeout_s: float = 10.0) -> None:
        """Wait until every vehicle's clock (its telemetry stamps) has run ``advance_s`` on
        from now: e.g. so that what was sent to it before has been taken in, and its
        once-a-second log records (``/vehicle/link``) count it, whatever the machine's load."""
        since = {a: o.vehicle_time_s for a, o in self.observers.items()}
        self.wait(
            f"{advance_s} s of vehicle time",
            lambda: all(
                o.vehicle_time_s >= since[a] + advance_s for a, o in self.observers.items()
            ),
            timeout_s,
        )

    def stop_vehicles(self, timeout_s: float = 15.0) -> dict[int, int]:
        """SIGTERM every vehicle; their exit codes."""
        for p in self.vehicles.values():
            p.send_signal(signal.SIGTERM)
        return {a: p.wait(timeout_s) for a, p in self.vehicles.items()}

    def close(self) -> None:
        for p in [*self.vehicles.values(), self.gs]:
            if p is not None and p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        for o in self.observers.values():
            o.link.close()
        for f in self._files:
            f.close()
