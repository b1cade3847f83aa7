"""Pre-flight capacity checks (ground_station/runtime/capacity.py): CPU, open files, memory - pure
functions, no processes - and ``tiltswarm up`` refusing to start under too low a file limit."""

from __future__ import annotations

import resource
import subprocess

import pytest

from ground_station.runtime import capacity as cap
from ground_station.runtime.capacity import CapacityError


# ------------------------------------------------------------------------------------ CPU
def test_cpu_estimate_scales_with_agents_and_speed():
    e = cap.cpu_estimate(10, 1.0, 2)
    per_agent = cap.VEHICLE_CORE_FRACTION + cap.STATION_CORE_FRACTION_PER_AGENT
    assert e.cores_needed == pytest.approx(10 * per_agent)
    assert e.fraction == pytest.approx(10 * per_agent / 2)
    assert cap.cpu_estimate(10, 3.0, 2).cores_needed == pytest.approx(3 * e.cores_needed)


def test_cpu_warning_above_the_threshold_proposes_lockstep():
    per_agent = cap.VEHICLE_CORE_FRACTION + cap.STATION_CORE_FRACTION_PER_AGENT
    fits = int(cap.CPU_WARN_FRACTION * 2 / per_agent)  # the most agents 2 cores carry
    assert cap.cpu_warning(fits, "realtime", cores=2) is None
    w = cap.cpu_warning(fits + 1, "realtime", cores=2)
    assert w is not None and "\n" not in w
    assert "--clock lockstep" in w and "2 cores" in w and f"{fits + 1} agents" in w
    # 30 agents in real time on 2 cores: 1.8 cores, 90 %
    w30 = cap.cpu_warning(30, "realtime", cores=2)
    assert "1.80 cores" in w30 and "90 %" in w30
    # more cores carry them; a speed-up multiplies the load
    assert cap.cpu_warning(30, "realtime", cores=4) is None
    assert cap.cpu_warning(6, "speedup:10", cores=2) is not None
    assert "at 10x" in cap.cpu_warning(6, "speedup:10", cores=2)
    assert cap.cpu_warning(6, "speedup:2", cores=2) is None


def test_lockstep_never_warns_about_cpu():
    assert cap.cpu_warning(250, "lockstep", cores=1) is None


def test_available_cores_is_the_affinity_mask():
    import os

    assert cap.available_cores() == len(os.sched_getaffinity(0))


# ----------------------------------------------------------------------------- open files
class FakeLimit:
    def __init__(self, soft, hard, refuse=False):
        self.soft, self.hard, self.refuse = soft, hard, refuse
        self.calls = []

    def get(self, which):
        assert which == resource.RLIMIT_NOFILE
        return self.soft, self.hard

    def set(self, which, limits):
        assert which == resource.RLIMIT_NOFILE
        self.calls.append(limits)
        if self.refuse:
            raise ValueError("not allowed")
        self.soft, self.hard = limits


def test_fds_needed_counts_socket_and_output_file_per_agent():
    assert cap.fds_needed(0) == cap.FDS_FIXED
    assert cap.fds_needed(100) - cap.fds_needed(99) == cap.FDS_PER_AGENT == 2


def test_fds_enough_changes_nothing():
    lim = FakeLimit(1024, 4096)
    assert cap.ensure_fds(100, lim.get, lim.set) is None
    assert lim.calls == []
    lim = FakeLimit(resource.RLIM_INFINITY, resource.RLIM_INFINITY)
    assert cap.ensure_fds(200, lim.get, lim.set) is None


def test_fds_soft_limit_raised_to_the_hard_limit():
    need = cap.fds_needed(100)
    lim = FakeLimit(need - 1, 4096)
    note = cap.ensure_fds(100, lim.get, lim.set)
    assert lim.calls == [(4096, 4096)]
    assert note is not None and "4096" in note and str(need) in note and "\n" not in note
    # an unlimited hard limit: a finite soft limit (Linux refuses "unlimited")
    lim = FakeLimit(64, resource.RLIM_INFINITY)
    cap.ensure_fds(100, lim.get, lim.set)
    assert lim.soft != resource.RLIM_INFINITY and lim.soft >= need


def test_fds_hard_limit_too_low_refuses_with_ulimit_advice():
    need = cap.fds_needed(100)
    lim = FakeLimit(128, need - 1)
    with pytest.raises(CapacityError) as exc:
        cap.ensure_fds(100, lim.get, lim.set)
    msg = str(exc.value)
    assert "\n" not in msg and f"ulimit -n {need}" in msg and "128" in msg
    assert lim.calls == []
    assert isinstance(exc.value, ValueError)  # the CLI's one-line error, exit 2


def test_fds_raise_refused_by_the_kernel():
    lim = FakeLimit(64, 4096, refuse=True)
    with pytest.raises(CapacityError, match="ulimit -n"):
        cap.ensure_fds(100, lim.get, lim.set)


# --------------------------------------------------------------------------------- memory
def test_memory_needed():
    assert cap.memory_needed_mb(100) == pytest.approx(
        100 * cap.VEHICLE_MEMORY_MB + cap.STATION_MEMORY_MB
    )


def test_memory_fits_warns_refuses():
    need = cap.memory_needed_mb(100)  # 5650 MB
    assert cap.memory_check(100, need / 0.5) is None
    assert cap.memory_check(100, None) is None
    w = cap.memory_check(100, need / 0.9)
    assert w is not None and "90 %" in w and "\n" not in w
    with pytest.raises(CapacityError) as exc:
        cap.memory_check(100, need - 1)
    assert "MemAvailable" in str(exc.value) and "\n" not in str(exc.value)


def test_memory_available_from_meminfo(tmp_path):
    f = tmp_path / "meminfo"
    f.write_text("MemTotal:       16000000 kB\nMemFree: 100 kB\nMemAvailable:    8192000 kB\n")
    assert cap.memory_available_mb(f) == pytest.approx(8000.0)
    f.write_text("MemTotal: 1 kB\n")
    assert cap.memory_available_mb(f) is None
    assert cap.memory_available_mb(tmp_path / "none") is None
    assert cap.memory_available_mb() > 0  # this machine's


def test_check_echoes_one_line_each(monkeypatch):
    monkeypatch.setattr(cap, "ensure_fds", lambda n: None)
    lines = []
    cap.check(30, "realtime", lines.append, cores=2, available_mb=1e6)
    assert len(lines) == 1 and lines[0].startswith("warning: overload:")
    lines.clear()
    cap.check(30, "lockstep", lines.append, cores=2, available_mb=1e6)
    assert lines == []
    with pytest.raises(CapacityError):
        cap.check(30, "lockstep", lines.append, cores=2, available_mb=100.0)


# ------------------------------------------------------------------------------------ CLI
def test_up_refuses_before_starting_when_the_file_limit_is_too_low(tmp_path):
    """Built-in mission (6 agents: about 60 open files) under a limit of 40: one line on
    stderr naming the limit and ``ulimit -n``, exit 2, no vehicle started, no log."""
    from tests.sitl_helpers import tiltswarm_cmd

    log = tmp_path / "logs"

    def low_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (40, 40))

    r = subprocess.run(
        [*tiltswarm_cmd(), "up", "--clock", "lockstep", "--log", str(log), "--no-figures"],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=low_limit,
        cwd=tmp_path,
    )
    assert r.returncode == 2, r.stdout + r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("tiltswarm: error: 6 agents need about")
    assert "the limit is 40" in lines[0] and "ulimit -n" in lines[0]
    assert not any(log.rglob("*")) if log.exists() else True  # no vehicle output, no log
    assert "stage" not in r.stdout  # nothing took off
