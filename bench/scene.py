"""What the 3D scene costs the ground station: CPU per agent, against what it already logs.

A generated ring of N agents (``ground_station.generate.ring_mission``) is "flown" for
``--flight`` simulated seconds at its 50 Hz control rate without vehicles: every control period
each agent's formation record goes through the coordinator's log path (``/gs/agent<N>`` JSON,
the reference) - the reference cost, measured in the same run - and, in the second pass, the
scene recorder too (``ground_station.view.scene``: tf, scene, slots, reference, fixes at 10 Hz),
into an MCAP file and, in the third pass, also to a live Foxglove server with one viewer
subscribed to every channel (a protocol client in another process, reading as fast as it can;
the CPU counted is this process's: the writer, the recorder and the SDK's server threads).

And a vehicle log's scene (``sitl.process``: tf, scene, fix at 10 Hz) against one of its JSON
records. Prints and writes (``bench/results/scene.json``): per N, the CPU [% of a core] per
agent per second of flight of each pass, and the scene's share ``(scene - reference) /
reference``; the gs.mcap bytes per second of flight with and without the scene; the vehicle's
CPU [us] a scene and a record.

    python bench/scene.py [--counts 6,30,100] [--flight 20]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from ground_station.generate import ring_mission
from ground_station.mission import parse_mission
from ground_station.runtime.station import gs_topics
from ground_station.view.scene import SceneRecorder, scene_topics
from tiltswarm.flightlog import FlightLogWriter


def _records(m, k: int, dt: float) -> list[dict]:
    t = k * dt
    out = []
    for n, a in enumerate(m.sysids):
        ang = 2 * math.pi * n / len(m.sysids)
        y = [5 * math.cos(ang) + 0.01 * math.sin(t), 5 * math.sin(ang), -2.0, 0.0, 0.01, 0.1]
        slot = [5 * math.cos(ang), 5 * math.sin(ang), -2.0, 0.0, 0.0, 0.1]
        out.append(
            {
                "agent": a,
                "t_s": t,
                "t_mission_s": t,
                "y": y,
                "h": slot,
                "slot": slot,
                "e": [0.0] * 6,
                "u": y,
                "sigma": 0.5,
                "err_m": 0.01,
                "flying": True,
                "tilt_rad": [0.05, -0.05, 0.0],
            }
        )
    return out


def _viewer(url: str, stop, got) -> None:
    """A viewer process: subscribes to every channel advertised, counts the messages."""
    from websockets.sync.client import connect

    with connect(url, subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        subscribed = False
        chans: dict = {}
        while not stop.is_set():
            try:
                msg = ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            if isinstance(msg, str):
                d = json.loads(msg)
                if d.get("op") == "advertise":
                    new = [c for c in d["channels"] if c["id"] not in chans]
                    chans.update({c["id"]: c for c in new})
                    subs = [{"id": c["id"], "channelId": c["id"]} for c in new]
                    if subs:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                        subscribed = True
            elif subscribed:
                got.value += 1


def one_pass(m, flight_s: float, scene: bool, live: bool, folder: Path) -> dict:
    topics = {**gs_topics(m.sysids), **scene_topics(m.sysids)}
    server = stop = viewer = None
    got = multiprocessing.Value("l", 0)
    if live:
        from ground_station.view.live import LiveServer

        server = LiveServer(0)
        stop = multiprocessing.Event()
        viewer = multiprocessing.Process(target=_viewer, args=(server.url, stop, got))
        viewer.start()
    path = folder / f"gs-{int(scene)}{int(live)}.mcap"
    dt = m.control_period_s
    steps = round(flight_s / dt)
    w = FlightLogWriter(path, topics, mirror=server)
    rec = SceneRecorder(m, w) if scene else None
    if live:  # the viewer subscribes to the channels as they are advertised
        for r in _records(m, 0, dt):
            rec.record(r, 0.0)
        rec.tick(0.0, (0.0, 0.0, -2.0, 0.0, 0.0, 0.0))
        deadline = time.monotonic() + 10
        while server.subscribed is False and time.monotonic() < deadline:
            time.sleep(0.01)
    batches = [_records(m, k, dt) for k in range(50)]
    t0 = time.process_time()
    for k in range(steps):
        now = k * dt
        for r in batches[k % 50]:
            w.write(f"/gs/agent{r['agent']}", round(now * 1e9), r)
            if rec is not None:
                rec.record(r, now)
        w.write("/gs/reference", round(now * 1e9), {"t_mission_s": now, "r": [0, 0, -2, 0, 0, 0]})
        if rec is not None:
            rec.tick(now, (0.0, 0.0, -2.0, 0.0, 0.0, 0.0))
    cpu = time.process_time() - t0
    w.close()
    if server is not None:
        time.sleep(0.5)  # what is queued reaches the viewer
        stop.set()
        viewer.join(5)
        server.close()
    n = len(m.sysids)
    return {
        "cpu_pct_per_agent": 100.0 * cpu / flight_s / n,
        "mcap_bytes_per_s": path.stat().st_size / flight_s,
        "viewer_messages": got.value,
    }


def vehicle_scene(n: int, folder: Path) -> dict:
    """A vehicle log's scene (tf, scene, fix: ``sitl.process`` at 10 Hz) against one
    ``/vehicle/output`` JSON record, CPU [us] a call, in the same run."""
    from sitl.process import SITL_TOPICS
    from tiltswarm import viewer
    from tiltswarm.airframe import TricopterGeometry

    geo = TricopterGeometry(0.3, 1.2e-5, 1.9e-7)
    s = [1.0, 2.0, -2.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    out = {"x_m": 1.0, "y_m": 2.0, "z_m": -2.0, "roll_rad": 0.0, "pitch_rad": 0.0}
    out |= {"yaw_rad": 0.0, "vel_ned_m_s": [0.0] * 3, "euler_rate_rad_s": [0.0] * 3}
    home = (47.4, 8.5, 488.0)
    res = {}
    with FlightLogWriter(folder / "vehicle1.mcap", SITL_TOPICS) as w:
        for label in ("scene", "output_record"):
            t0 = time.process_time()
            for k in range(n):
                t = k * 100_000_000
                if label == "output_record":
                    w.write("/vehicle/output", t, out)
                    continue
                for topic, msg in viewer.vehicle_scene(
                    t, 1, s[0:3], s[6:10], geo, (0.1, 0.0, -0.1), home
                ):
                    w.write(topic, t, msg)
            res[f"{label}_us"] = 1e6 * (time.process_time() - t0) / n
    return res


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--counts", default="6,30,100")
    ap.add_argument("--flight", type=float, default=20.0, help="simulated seconds a pass")
    args = ap.parse_args()
    out = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (int(x) for x in args.counts.split(",")):
            m = parse_mission(ring_mission(n))
            ref = one_pass(m, args.flight, False, False, Path(tmp))
            sc = one_pass(m, args.flight, True, False, Path(tmp))
            lv = one_pass(m, args.flight, True, True, Path(tmp))
            row = {
                "reference": ref,
                "scene": sc,
                "scene_live": lv,
                "scene_share": (sc["cpu_pct_per_agent"] - ref["cpu_pct_per_agent"])
                / ref["cpu_pct_per_agent"],
                "live_share": (lv["cpu_pct_per_agent"] - ref["cpu_pct_per_agent"])
                / ref["cpu_pct_per_agent"],
            }
            out[str(n)] = row
            print(
                f"N={n:3d}: log only {ref['cpu_pct_per_agent']:.3f} %/agent, with scene "
                f"{sc['cpu_pct_per_agent']:.3f} (+{100 * row['scene_share']:.0f} %), with scene "
                f"and a live viewer {lv['cpu_pct_per_agent']:.3f} (+{100 * row['live_share']:.0f} "
                f"%, {lv['viewer_messages']} messages seen); gs.mcap "
                f"{ref['mcap_bytes_per_s'] / 1e3:.0f} -> {sc['mcap_bytes_per_s'] / 1e3:.0f} kB/s"
            )
        v = vehicle_scene(3000, Path(tmp))
        out["vehicle"] = v
        print(
            f"vehicle log: a scene {v['scene_us']:.1f} us (10 Hz: "
            f"{v['scene_us'] * 10 / 1e4:.3f} % of a core), one /vehicle/output record "
            f"{v['output_record_us']:.1f} us"
        )
    path = write_result("scene", out, {"counts": args.counts, "flight_s": args.flight})
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
