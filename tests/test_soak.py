"""The chaos soak (``bench/soak.py``) in its short form: six agents in real time for two
minutes, vehicle kills and pauses, MAVLink and zenoh blackouts, CPU burners and pauses of the
ground station drawn from a seed; every invariant of the soak must hold."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]


def test_two_minute_soak_of_six_agents_keeps_every_invariant(tmp_path):
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [
            sys.executable,
            str(ROOT / "bench" / "soak.py"),
            *("--minutes", "2", "--agents", "6", "--seed", "1"),
            *("--log", str(tmp_path / "logs"), "--out", str(out)),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-3000:]
    assert "0 violation(s)" in r.stdout
    res = json.loads(out.read_text())
    m, faults = res["metrics"], res["params"]["faults"]
    assert m["violations"] == [] and m["completed"] is True
    kinds = {f["kind"] for f in faults}
    # the seed draws every kind of fault, each injected while the mission flew
    assert kinds == {
        "kill",
        "vehicle_stop",
        "mavlink_blackout",
        "zenoh_blackout",
        "burners",
        "station_stop",
    }, kinds
    assert all(f["t_mission_s"] is not None for f in faults)
    # the real losses were all seen, no other, and the station's pauses were reported
    assert m["real_losses"] >= 3 and m["real_losses_detected"] == m["real_losses"]
    assert m["false_losses"] == 0 and m["losses"] == m["real_losses"]
    station_stops = [f for f in faults if f["kind"] == "station_stop"]
    assert m["stall_count"] >= len(station_stops)
    assert (
        m["detect_latency_s"]["max"]
        <= 0.3 + 0.02 + 0.04 + max((x["deaf_s"] for x in m["latencies"]), default=0.0) + 1e-3
    )
