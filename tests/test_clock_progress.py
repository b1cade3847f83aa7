"""The achieved clock factor, the pilot's live progress, log folders that are never overwritten,
and the fault window kept out of the phases: pure parts first, then real ``tiltswarm up`` runs
(speed-up clock, a pipe, a pseudo-terminal)."""

import json
import os
import pty
import re
import select
import subprocess
import time
import warnings
from pathlib import Path

import pytest

from ground_station.runtime.station import gs_topics
from ground_station.runtime.up import fresh_log_dir
from ground_station.summary import formation_summary
from ground_station.view.figures import mission_figures
from tests.conftest import phase, settled, up_cmd
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.clock_rate import RateMeter, clock_summary, clock_warning
from tiltswarm.flightlog import FlightLogWriter

MISSIONS = Path(__file__).parent / "missions"
#: the mission's stages as its coordinator says them (a shard's own, configure to ready, arm
#: to takeoff, are in its report)
STAGES = ["connect", "takeoff", "formation", "land", "done"]


# ---------------------------------------------------------------- pure parts


def test_rate_meter_measures_overall_and_recent_factor():
    m = RateMeter(window_s=2.0)
    assert m.factor is None and m.recent is None
    for k in range(101):  # 10 s of wall time at 3x
        m.add(3.0 * 0.1 * k, 0.1 * k)
    assert m.factor == pytest.approx(3.0) and m.recent == pytest.approx(3.0)
    for k in range(1, 51):  # then 5 s at 1x
        m.add(30.0 + 0.1 * k, 10.0 + 0.1 * k)
    assert m.recent == pytest.approx(1.0)
    assert m.factor == pytest.approx(35.0 / 15.0)
    m.add(1.0, 15.1)  # an older stamp (reordered on the way) is no clock progress
    m.add(float("nan"), 15.2)
    assert m.last == (35.0, 15.0)


def test_clock_summary_says_whether_the_speedup_held():
    held = clock_summary("speedup:3", 2.95, {1: 3.0, 2: 2.71})
    assert held["held"] is True and held["achieved_min"] == 2.71
    assert held["achieved_median"] == 2.95 and clock_warning(held) is None
    short = clock_summary("speedup:3", 2.99, {1: 3.0, 2: 2.5, 3: 2.98})
    assert short["held"] is False and short["requested_factor"] == 3.0
    assert "vehicle 2" in clock_warning(short) and "2.50x" in clock_warning(short)
    slow_gs = clock_summary("realtime", 0.5, {1: 1.0})
    assert "the ground station" in clock_warning(slow_gs)
    lock = clock_summary("lockstep", 2.0, {1: 2.0})
    assert lock["held"] is None and clock_warning(lock) is None
    assert clock_summary("speedup:3", None, {1: None})["achieved_min"] is None


def test_a_log_folder_holding_a_run_is_never_overwritten(tmp_path):
    said = []
    log = tmp_path / "logs"
    assert fresh_log_dir(log, said.append) == log and said == []  # a new folder: itself
    (log / "gs.mcap").write_bytes(b"earlier run")
    (log / "vehicle1.mcap").write_bytes(b"earlier vehicle")
    first = fresh_log_dir(log, said.append)
    assert first == tmp_path / "logs-1" and first.is_dir()
    assert "logs-1" in said[0] and "earlier run" in said[0]
    (first / "gs.mcap").write_bytes(b"second run")
    assert fresh_log_dir(log, said.append) == tmp_path / "logs-2"
    assert (log / "gs.mcap").read_bytes() == b"earlier run"


def test_the_fault_window_is_kept_out_of_the_phase_and_reported_with_the_loss():
    """Agent 2 has a fault at 5.0 s, detected at 5.3 s: its error in between (1 m) is the
    loss's, not the phase's; agent 1 flies within 1 cm throughout."""
    dt = 0.02
    samples = []
    for k in range(int(10 / dt)):
        t = k * dt
        samples.append((t, 0.01, True, 1))
        if t < 5.3 - 1e-9:
            samples.append((t, 1.0 if t >= 5.0 - 1e-9 else 0.01, True, 2))
    loss = {
        "agent": 2,
        "t_last_heard_s": 5.3,
        "t_detected_s": 5.3,
        "reason": "vehicle EMERGENCY (hardware fault)",
        "t_rejoined_s": None,
    }
    fs = formation_summary(samples, [(0.0, "one")], 10.0, 10.0, [loss], [(5.0, 2)])
    one, without = fs["phases"]
    assert one["name"] == "one" and one["settle_s"] == 0.0 and one["err_max_m"] == 0.01
    assert one["err_max_during_m"] == 0.01
    assert without["name"] == "without 2" and without["err_max_m"] == 0.01
    assert fs["fault_windows"] == [{"agent": 2, "t_start_s": 5.0, "t_end_s": 5.3}]
    assert fs["losses"][0]["fault_window_err_max_m"] == 1.0
    # without the window the fault would count in the phase before: the test can fail
    plain = formation_summary(samples, [(0.0, "one")], 10.0, 10.0, [], [])
    assert plain["phases"][0]["err_max_during_m"] == 1.0
    assert plain["phases"][0]["settle_s"] == pytest.approx(5.3)


def test_figures_of_a_run_that_ended_before_the_formation_warn_nothing(tmp_path):
    log = tmp_path / "gs.mcap"
    w = FlightLogWriter(log, gs_topics([1, 2]), metadata={"mission": "m"})
    w.write("/gs/events", 0, {"t_mission_s": -1.0, "kind": "error", "agent": None, "text": "x"})
    w.close()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        written = mission_figures(log, tmp_path / "fig", {"phases": [], "losses": []})
    assert {p.name for p in written} >= {"trajectories.png", "timeline.png", "mission.json"}


# ---------------------------------------------------------------- real runs (slow)


def _events(text: str) -> list[str]:
    return [ln for ln in text.splitlines() if re.match(r"\[(gs|t) +-?[\d.]+ s\] ", ln)]


@pytest.mark.slow
def test_a_pipe_gets_plain_time_stamped_lines(default_up_run):
    """The built-in mission's printout through a pipe (the session's lockstep run): no terminal
    codes, every stage, phase start and settling, the loss, status lines, then the summary."""
    summary, log = default_up_run
    out = (log.parent / "stdout.txt").read_text()
    assert "\x1b" not in out
    lines = _events(out)
    stages = [m.group(1) for ln in lines if (m := re.search(r"\] stage: (\w+)", ln))]
    assert stages == STAGES
    for p in summary["phases"]:
        assert any(f"phase {p['name']}: starts" in ln for ln in lines), p["name"]
        said = [ln for ln in lines if f"phase {p['name']}: every agent within 5 cm" in ln]
        assert len(said) == 1, p["name"]
        live = float(re.search(r"since ([\d.]+) s into", said[0]).group(1))
        # the live call (first held for 1 s) comes no later than the final figure
        assert live <= p["settle_s"] + 1e-6, (p, said)
    assert any("LOST agent 4" in ln for ln in lines)
    status = [ln for ln in lines if " | err worst " in ln]
    assert status and all(" | clock " in ln for ln in status)
    assert out.index(lines[-1]) < out.index("phase             start s")
    ck = summary["clock"]
    assert ck["requested"] == "lockstep" and ck["achieved_min"] > 0
    assert set(ck["vehicles"]) == {str(a) for a in summary["agents"]}
    assert f"clock lockstep: achieved {ck['achieved_min']:.2f}x" in out


@pytest.mark.slow
def test_speedup_3_flies_the_built_in_mission_and_reports_its_factor(tmp_path):
    log, js = tmp_path / "logs", tmp_path / "summary.json"
    r = subprocess.run(
        [
            *tiltswarm_cmd(),
            "up",
            "--clock",
            "speedup:3",
            "--log",
            str(log),
            *("--summary-json", str(js)),
            "--no-figures",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    summary = json.loads(js.read_text())
    assert summary["completed"]
    for name in ("diamond", "triangle", "without 4"):
        settled(phase(summary, name))
    ck = summary["clock"]
    assert ck["requested"] == "speedup:3" and ck["requested_factor"] == 3.0
    assert len(ck["vehicles"]) == 6 and all(f is not None for f in ck["vehicles"].values())
    assert 0 < ck["achieved_min"] <= ck["achieved_median"]
    assert ck["achieved_median"] < 3.3  # free-running at 3x, not lockstep-fast
    assert f"clock speedup:3: achieved {ck['achieved_min']:.2f}x" in r.stdout
    # a shortfall is visible: warned exactly when the factor was not held
    assert ("cannot hold the speed-up" in r.stdout) == (ck["held"] is False)


def _run_in_pty(argv: list[str], timeout_s: float = 300.0) -> tuple[int, str]:
    """Run ``argv`` with its stdout and stderr on a pseudo-terminal (as in a terminal window);
    its exit code and everything it wrote."""
    master, slave = pty.openpty()
    env = {**os.environ, "TERM": "xterm-256color", "COLUMNS": "120", "LINES": "40"}
    p = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=slave, stderr=slave, env=env)
    os.close(slave)
    chunks, deadline = [], time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.5)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # the child closed the terminal
                    break
                if not data:
                    break
                chunks.append(data)
            elif p.poll() is not None:
                break
        code = p.wait(30)
    finally:
        if p.poll() is None:
            p.kill()
        os.close(master)
    return code, b"".join(chunks).decode(errors="replace")


@pytest.mark.slow
def test_a_terminal_gets_a_live_panel_redrawn_in_place(tmp_path):
    """In a pseudo-terminal ``up`` redraws a status panel in place (cursor movement codes) with
    the events printed above it; the folder given already holds a run, which stays as it was."""
    log = tmp_path / "logs"
    log.mkdir()
    (log / "gs.mcap").write_bytes(b"an earlier run's log")
    code, out = _run_in_pty(
        [*up_cmd(str(MISSIONS / "short_impaired.toml")), "--log", str(log), "--no-figures"]
    )
    assert code == 0, out[-3000:]
    assert "\x1b[2K" in out and ("\x1b[1A" in out or "\x1b[A" in out)  # erase line, cursor up
    plain = re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", out).replace("\r", "")
    for stage in STAGES:
        assert f"stage: {stage}" in plain, stage
    assert "formation error worst " in plain and "err cm" in plain  # the panel: status, table
    assert "completed" in plain and "phase             start s" in plain
    assert (log / "gs.mcap").read_bytes() == b"an earlier run's log"
    assert (tmp_path / "logs-1" / "gs.mcap").stat().st_size > 1000
    assert f"logs: {tmp_path / 'logs-1'}/" in plain


@pytest.mark.slow
def test_quiet_prints_only_the_final_summary(tmp_path):
    r = subprocess.run(
        [
            *up_cmd(str(MISSIONS / "short_impaired.toml")),
            "--log",
            str(tmp_path / "logs"),
            "--no-figures",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert _events(r.stdout) == [] and "design:" not in r.stdout
    assert r.stdout.startswith("mission 'short, impaired'") and "completed" in r.stdout
