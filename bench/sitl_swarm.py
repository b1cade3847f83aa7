"""SITL swarm cost: real-time factor flat out, CPU in realtime, memory and start-up per vehicle.

For N = 1, 6, 12 vehicles (real ``tiltswarm sitl`` processes, streams on, each armed and
hovering at 2 m with a ground-station link from this script):

* ``realtime_factor_per_vehicle``: simulation seconds per wall second of each vehicle with
  ``--clock speedup:1000`` (as fast as it can go), median over the vehicles;
* ``cpu_pct_of_machine`` / ``cpu_pct_per_vehicle``: CPU time of the vehicle processes per wall
  second in ``--clock realtime``, as a share of the whole machine (all cores) and of one core,
  with the mission's traffic: this script sets LOCAL_POSITION_NED and ATTITUDE to 50 Hz and
  HEARTBEAT to 10 Hz as the ground station does, answers every LOCAL_POSITION_NED with a
  setpoint pair (SET_POSITION_TARGET_LOCAL_NED + SET_ATTITUDE_TARGET in one datagram, stamped
  with the telemetry's time, in OFFBOARD) and sends GCS heartbeats at 10 Hz; logs on;
* ``setpoint_age_ms``: from the vehicles' logs (``/vehicle/setpoint_rx``), the age of each
  setpoint on board (its receive time minus the telemetry stamp it answers), p50 / p99 / max;
* ``rss_mb_per_vehicle``: resident memory of a vehicle process (median, max);
* ``start_to_heartbeat_s``: from process launch to its first HEARTBEAT here (median, max).

``--launch 30``: N vehicles started at once (realtime, logs on), from the first launch to the
first HEARTBEAT of the last one (``launch_N.all_heartbeats_s``), and the vehicles' CPU to then.

    python bench/sitl_swarm.py [--counts 1,6,12] [--window 8] [--launch 30]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import cpu_s as _cpu_s
from bench._common import rss_mb as _rss_mb
from bench._common import write_result
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import free_udp_port, sitl_argv
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

#: the mission's stream rates, as the ground station sets them [us]
MISSION_INTERVALS_US = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: 1e5,
    mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 2e4,
    mav.MAVLINK_MSG_ID_ATTITUDE: 2e4,
}
MODE_OFFBOARD = 3


class Swarm:
    """``n`` vehicles, ``per_process`` a ``tiltswarm sitl`` process (``--sysid A-B``);
    ``t_launch[i]``: when vehicle i's process was started."""

    def __init__(
        self,
        n: int,
        clock: str,
        log_dir: Path,
        extra: tuple[str, ...] = (),
        per_process: int = 1,
    ) -> None:
        self.procs, self.links, self.t_launch = [], [], []
        for at in range(0, n, per_process):
            ids = list(range(at + 1, min(n, at + per_process) + 1))
            ports = [free_udp_port() for _ in ids]
            t = time.monotonic()
            if len(ids) == 1:
                argv = sitl_argv(
                    ids[0], ports[0], clock, log_dir, ("--start", f"{3 * at},0", *extra)
                )
            else:
                argv = sitl_argv(f"{ids[0]}-{ids[-1]}", 0, clock, log_dir, extra)
                argv = [a for a in argv if not a.startswith("udpin:") and a != "--mavlink"]
                for s, port in zip(ids, ports, strict=True):
                    argv += [
                        f"--mavlink={s}:udpin:127.0.0.1:{port}",
                        f"--start={s}:{3 * (s - 1)},0",
                    ]
            self.procs.append(
                subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            )
            for s, port in zip(ids, ports, strict=True):
                self.t_launch.append(t)
                self.links.append(
                    VehicleLink(f"udpout:127.0.0.1:{port}", s, heartbeat_period_s=0.1)
                )

    def first_heartbeats(self, timeout_s: float = 30.0) -> list[float]:
        got: dict[int, float] = {}
        deadline = time.monotonic() + timeout_s
        while len(got) < len(self.links) and time.monotonic() < deadline:
            for i, lk in enumerate(self.links):
                if i not in got and lk.poll() and "HEARTBEAT" in lk.state.latest:
                    got[i] = time.monotonic() - self.t_launch[i]
            time.sleep(0.001)
        return [got[i] for i in sorted(got)]

    def _wait_all(self, what: str, pred, timeout_s: float) -> None:
        """Poll every link (so every vehicle keeps hearing us) until ``pred`` holds for all."""
        deadline = time.monotonic() + timeout_s
        while not all(pred(lk.state) for lk in self.links):
            for lk in self.links:
                lk.poll()
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} within {timeout_s} s")
            time.sleep(0.002)

    def hover(self) -> None:
        self._wait_all("estimates", lambda st: "LOCAL_POSITION_NED" in st.latest, 30)
        for lk in self.links:
            assert lk.arm().accepted
            assert lk.takeoff(2.0).accepted
        self._wait_all("hover", lambda st: st.latest["LOCAL_POSITION_NED"].z < -1.9, 60)

    def offboard(self) -> None:
        """The mission's streams, then OFFBOARD holding the hover (as the ground station)."""
        for lk in self.links:
            for mid, iv in MISSION_INTERVALS_US.items():
                assert lk.set_message_interval(mid, iv).accepted
        for i, lk in enumerate(self.links):
            lk.setpoint(3.0 * i, 0.0, -2.0)
            assert lk.set_mode(MODE_OFFBOARD).accepted

    def mission_traffic(self, seconds: float) -> None:
        """Answer every new LOCAL_POSITION_NED of a vehicle with a setpoint pair stamped with
        its time (GCS heartbeats go out from ``poll`` at 10 Hz)."""
        import select

        socks = {lk.link.sock: (i, lk) for i, lk in enumerate(self.links)}
        last = [-1] * len(self.links)
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            readable, _, _ = select.select(list(socks), [], [], min(0.02, left))
            for sock in readable:
                i, lk = socks[sock]
                lk.poll()
                m = lk.state.latest.get("LOCAL_POSITION_NED")
                if m is not None and m.time_boot_ms != last[i]:
                    last[i] = m.time_boot_ms
                    lk.setpoint(3.0 * i, 0.0, -2.0, time_boot_ms=m.time_boot_ms)
            for lk in self.links:
                if time.monotonic() - lk._last_hb >= lk.heartbeat_period_s:
                    lk.poll()

    def poll_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            for lk in self.links:
                lk.poll()
            time.sleep(0.002)

    def sim_times(self) -> list[float]:
        return [lk.state.latest["ATTITUDE"].time_boot_ms / 1000.0 for lk in self.links]

    def drain_for(self, seconds: float) -> None:
        """Read everything the vehicles send but decode only their latest ATTITUDE: a flat-out
        vehicle streams thousands of messages a second, and decoding them all here would take
        a core the vehicle needs (the two cores of the machine share their caches)."""
        end = time.monotonic() + seconds
        socks = {lk.link.sock: lk for lk in self.links}
        while time.monotonic() < end:
            for sock, lk in socks.items():
                last = None
                while True:
                    try:
                        data = sock.recv(65535)
                    except BlockingIOError:
                        break
                    if len(data) > 10 and data[0] == 0xFD and data[7:10] == b"\x1e\x00\x00":
                        last = data
                if last is not None:
                    for m in lk.link._parse(last):
                        lk.absorb(m)
            time.sleep(0.005)

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        for lk in self.links:
            lk.close()


def flat_out(n: int, window_s: float, tmp: Path) -> dict:
    # this script's heartbeats are wall-clock paced: 1000x makes them look lost
    sw = Swarm(n, "speedup:1000", tmp / f"flat{n}", ("--param", "FS_GCS_ENABLE=0"))
    try:
        sw.first_heartbeats()
        sw.hover()
        sw.drain_for(0.5)
        t0, s0 = time.monotonic(), sw.sim_times()
        sw.drain_for(window_s)
        t1, s1 = time.monotonic(), sw.sim_times()
    finally:
        sw.close()
    rtf = [(b - a) / (t1 - t0) for a, b in zip(s0, s1, strict=True)]
    return {"median": round(statistics.median(rtf), 1), "min": round(min(rtf), 1)}


def _setpoint_ages(log_dir: Path) -> dict:
    ages = []
    for path in sorted(log_dir.glob("*.mcap")):
        log = read_flight_log(path, {"/vehicle/setpoint_rx"})
        ages += [m.data["age_ms"] for m in log.messages if m.data["stamp_ms"] > 0]
    if not ages:
        return {}
    ages.sort()

    def q(p: float) -> float:
        return round(ages[min(len(ages) - 1, int(p * len(ages)))], 2)

    return {"p50": q(0.5), "p99": q(0.99), "max": round(ages[-1], 2), "n": len(ages)}


def realtime(n: int, window_s: float, tmp: Path) -> dict:
    sw = Swarm(n, "realtime", tmp / f"rt{n}")
    try:
        starts = sw.first_heartbeats()
        sw.hover()
        sw.offboard()
        sw.mission_traffic(1.0)
        c0 = [_cpu_s(p.pid) for p in sw.procs]
        t0, s0 = time.monotonic(), sw.sim_times()
        sw.mission_traffic(window_s)
        c1 = [_cpu_s(p.pid) for p in sw.procs]
        t1, s1 = time.monotonic(), sw.sim_times()
        rss = [_rss_mb(p.pid) for p in sw.procs]
    finally:
        sw.close()
    ages = _setpoint_ages(tmp / f"rt{n}")
    wall = t1 - t0
    cpu = [(b - a) / wall for a, b in zip(c0, c1, strict=True)]
    rtf = [(b - a) / wall for a, b in zip(s0, s1, strict=True)]
    ncpu = os.cpu_count() or 1
    return {
        "cpu_pct_of_machine": round(100 * sum(cpu) / ncpu, 1),
        "cpu_pct_per_vehicle": round(100 * statistics.median(cpu), 2),
        "realtime_factor_min": round(min(rtf), 3),
        "rss_mb_per_vehicle": round(statistics.median(rss), 1),
        "rss_mb_max": round(max(rss), 1),
        "start_to_heartbeat_s": round(statistics.median(starts), 3),
        "start_to_heartbeat_max_s": round(max(starts), 3),
        "setpoint_age_ms": ages,
    }


def launch(n: int, tmp: Path) -> dict:
    """N vehicles started at once: first launch to the first HEARTBEAT of the last one."""
    t0 = time.monotonic()
    sw = Swarm(n, "realtime", tmp / f"launch{n}")
    try:
        starts = sw.first_heartbeats(60.0)
        t_all = time.monotonic() - t0
        cpu = [_cpu_s(p.pid) for p in sw.procs]
    finally:
        sw.close()
    return {
        "all_heartbeats_s": round(t_all, 3) if len(starts) == n else None,
        "heartbeats": len(starts),
        "start_to_heartbeat_s": round(statistics.median(starts), 3),
        "start_to_heartbeat_max_s": round(max(starts), 3),
        "cpu_s_per_vehicle_to_then": round(statistics.median(cpu), 3),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="1,6,12", help="swarm sizes")
    ap.add_argument("--window", type=float, default=8.0, help="measurement window [s wall]")
    ap.add_argument("--launch", default="30", help="swarm sizes started at once ('' for none)")
    args = ap.parse_args(argv)
    counts = [int(c) for c in args.counts.split(",") if c]
    launches = [int(c) for c in args.launch.split(",") if c]
    metrics: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in launches:
            m = metrics[f"launch_{n}"] = launch(n, Path(tmp))
            print(
                f"N={n:2d} started at once: every first HEARTBEAT after {m['all_heartbeats_s']} s "
                f"(per vehicle median {m['start_to_heartbeat_s']:.3f} s, max "
                f"{m['start_to_heartbeat_max_s']:.3f} s; {m['cpu_s_per_vehicle_to_then']:.2f} s "
                "of CPU each)"
            )
        for n in counts:
            fo = flat_out(n, args.window, Path(tmp))
            rt = realtime(n, args.window, Path(tmp))
            metrics[f"n{n}"] = {
                "realtime_factor_per_vehicle": fo["median"],
                "realtime_factor_per_vehicle_min": fo["min"],
                **rt,
            }
            m = metrics[f"n{n}"]
            print(
                f"N={n:2d}: flat out {m['realtime_factor_per_vehicle']:6.1f}x per vehicle | "
                f"realtime: CPU {m['cpu_pct_of_machine']:5.1f} % of the machine "
                f"({m['cpu_pct_per_vehicle']:.2f} % of a core per vehicle), "
                f"RSS {m['rss_mb_per_vehicle']:.1f} MB, first HEARTBEAT after "
                f"{m['start_to_heartbeat_s']:.3f} s (max {m['start_to_heartbeat_max_s']:.3f}); "
                f"setpoint age on board {m['setpoint_age_ms']} ms"
            )
    params = {"counts": counts, "window_s": args.window, "launch": launches}
    path = write_result("sitl_swarm", metrics, params)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
