"""Will this machine carry the swarm? Checked by ``tiltswarm up`` before anything starts.

* **CPU** (realtime and ``speedup:F`` only; lockstep goes as fast as the machine lets it): the
  load of N vehicle processes and the ground station, from per-agent costs measured by the
  benchmark, times the speed-up factor, against the cores this process may run on. Above
  :data:`CPU_WARN_FRACTION` of them: one warning line proposing ``--clock lockstep`` (the
  flight still goes ahead).
* **File descriptors**: what ``up`` keeps open for N agents (:func:`fds_needed`) against
  ``RLIMIT_NOFILE``. The soft limit is raised to the hard one when that is enough; when it is
  not, :class:`CapacityError` before any process starts.
* **Memory**: N vehicle processes and the station against ``MemAvailable``: a
  :class:`CapacityError` when it cannot fit, a warning above :data:`MEMORY_WARN_FRACTION`.

:func:`check` runs all three; each part is a pure function of the figures it is given, so the
tests need no processes.
"""

from __future__ import annotations

import math
import os
import resource
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

# Per-agent costs. They come from bench/scale.py (parts "vehicle" and "gs") and will be
# updated from its results (bench/results/scale.json) as the code gets faster.
#: One ``tiltswarm sitl`` process in realtime, hovering in offboard with the mission's
#: streams and its log on: fraction of one core (4.7-5.4 % each with 30 flying at once).
VEHICLE_CORE_FRACTION = 0.05
#: The ground station in realtime at 50 Hz, per agent: fraction of one core (0.7-1 %).
STATION_CORE_FRACTION_PER_AGENT = 0.01
#: Warn when the estimated load exceeds this fraction of the cores available.
CPU_WARN_FRACTION = 0.70

#: File descriptors ``up`` keeps open per agent: the station's UDP socket to the vehicle and
#: the vehicle's output file ``LOG/vehicle<N>.out`` (its stdout and stderr; no pipes: Popen
#: gets the file, and its exec-error pipe is closed once the process has started).
FDS_PER_AGENT = 2
#: File descriptors of the station whatever N (measured at 24 agents: 20 - stdio, the zenoh
#: session's listening socket, shared memory, epoll and event descriptors, gs.mcap) plus a
#: margin (Popen's exec-error pipe while a vehicle starts, imports, the figures).
FDS_FIXED = 48

#: Resident memory of one vehicle process [MB] (bench/sitl_swarm.py: 50 MB; bench/scale.py).
VEHICLE_MEMORY_MB = 55.0
#: Resident memory of the ground station, ``tiltswarm up`` itself [MB] (167 MB measured at
#: 24 agents).
STATION_MEMORY_MB = 150.0
#: Warn when the swarm would take more than this fraction of the memory available.
MEMORY_WARN_FRACTION = 0.80


class CapacityError(ValueError):
    """The swarm cannot run on this machine as it is; the message says why and what to do."""


@dataclass(frozen=True)
class CpuEstimate:
    agents: int
    speed: float  # simulated s per wall s asked for
    cores: int  # cores this process may run on
    cores_needed: float

    @property
    def fraction(self) -> float:
        return self.cores_needed / self.cores


def available_cores() -> int:
    """Cores this process may run on (its affinity mask, not the machine's count)."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # not on Linux
        return os.cpu_count() or 1


def cpu_estimate(n: int, speed: float, cores: int) -> CpuEstimate:
    """The swarm's CPU load: ``n`` vehicles and the station at ``speed`` x real time."""
    need = n * (VEHICLE_CORE_FRACTION + STATION_CORE_FRACTION_PER_AGENT) * speed
    return CpuEstimate(n, speed, max(1, cores), need)


def cpu_warning(n: int, clock: str, cores: int | None = None) -> str | None:
    """One line when ``n`` agents at ``clock`` would load the machine beyond
    :data:`CPU_WARN_FRACTION` (None: they fit, or ``lockstep``)."""
    from sitl.process import parse_clock

    kind, speed = parse_clock(clock)
    if kind == "lockstep":
        return None
    e = cpu_estimate(n, speed, available_cores() if cores is None else cores)
    if e.fraction <= CPU_WARN_FRACTION:
        return None
    at = "in real time" if kind == "realtime" else f"at {speed:g}x"
    return (
        f"overload: {n} agents {at} need about {e.cores_needed:.2f} cores "
        f"({n} vehicles x {100 * VEHICLE_CORE_FRACTION * speed:.3g} % of a core + the "
        f"ground station, {n} x {100 * STATION_CORE_FRACTION_PER_AGENT * speed:.3g} %), "
        f"{100 * e.fraction:.0f} % of the {e.cores} cores here (more than "
        f"{100 * CPU_WARN_FRACTION:.0f} %): the swarm may fall behind its clock; "
        "--clock lockstep flies it exactly, as fast as the machine allows"
    )


def fds_needed(n: int) -> int:
    """File descriptors ``tiltswarm up`` needs for ``n`` agents."""
    return FDS_FIXED + FDS_PER_AGENT * n


def _limit_text(v: int) -> str:
    return "unlimited" if v == resource.RLIM_INFINITY else str(v)


def ensure_fds(
    n: int,
    getrlimit: Callable[[int], tuple[int, int]] = resource.getrlimit,
    setrlimit: Callable[[int, tuple[int, int]], None] = resource.setrlimit,
) -> str | None:
    """Make room for ``n`` agents' file descriptors: nothing when the soft ``RLIMIT_NOFILE``
    is enough; else raise it to the hard limit and say so (the line returned); else
    :class:`CapacityError`."""
    need = fds_needed(n)
    soft, hard = getrlimit(resource.RLIMIT_NOFILE)
    if soft == resource.RLIM_INFINITY or soft >= need:
        return None
    if hard == resource.RLIM_INFINITY or hard >= need:
        # the hard limit, but not "unlimited" (Linux refuses more than fs.nr_open)
        new = hard if hard != resource.RLIM_INFINITY else max(need, 65536)
        try:
            setrlimit(resource.RLIMIT_NOFILE, (new, hard))
        except (ValueError, OSError):
            new = need
            try:
                setrlimit(resource.RLIMIT_NOFILE, (new, hard))
            except (ValueError, OSError) as exc:
                raise CapacityError(
                    f"{n} agents need about {need} open files, the limit is {soft} and "
                    f"raising it failed ({exc}): run 'ulimit -n {need}' first"
                ) from None
        return (
            f"open files: raised the soft limit from {soft} to {_limit_text(new)} "
            f"({n} agents need about {need})"
        )
    raise CapacityError(
        f"{n} agents need about {need} open files, the limit is {soft} "
        f"(hard limit {hard}; RLIMIT_NOFILE): raise it with 'ulimit -n {need}' "
        "(beyond the hard limit: 'ulimit -Hn' as root, or nofile in "
        "/etc/security/limits.conf) or fly fewer agents"
    )


def memory_available_mb(meminfo: Path | str = "/proc/meminfo") -> float | None:
    """``MemAvailable`` [MB] (None: not known here)."""
    try:
        text = Path(meminfo).read_text()
    except OSError:
        return None
    for line in text.splitlines():
        if line.startswith("MemAvailable:"):
            parts = line.split()
            try:
                return float(parts[1]) / 1024.0  # kB
            except (IndexError, ValueError):
                return None
    return None


def memory_needed_mb(n: int) -> float:
    return n * VEHICLE_MEMORY_MB + STATION_MEMORY_MB


def memory_check(n: int, available_mb: float | None) -> str | None:
    """A warning line above :data:`MEMORY_WARN_FRACTION` of ``available_mb``;
    :class:`CapacityError` when it cannot fit (None: it fits, or nothing is known)."""
    if available_mb is None or not math.isfinite(available_mb):
        return None
    need = memory_needed_mb(n)
    what = (
        f"{n} agents need about {need:.0f} MB of memory ({n} x {VEHICLE_MEMORY_MB:g} MB a "
        f"vehicle process + {STATION_MEMORY_MB:g} MB the ground station)"
    )
    if need > available_mb:
        raise CapacityError(
            f"{what}, only {available_mb:.0f} MB are available (MemAvailable): "
            "fly fewer agents or free memory"
        )
    if need > MEMORY_WARN_FRACTION * available_mb:
        return (
            f"memory: {what}, {100 * need / available_mb:.0f} % of the {available_mb:.0f} MB "
            "available: the machine may start swapping"
        )
    return None


def check(
    n: int,
    clock: str,
    echo: Callable[[str], None] = print,
    *,
    cores: int | None = None,
    available_mb: float | None = None,
) -> None:
    """Every check for ``n`` agents at ``clock`` (module doc): warnings and notes go to
    ``echo``, one line each; :class:`CapacityError` when the swarm cannot start."""
    note = ensure_fds(n)  # before anything else: it may refuse
    mem = memory_check(n, memory_available_mb() if available_mb is None else available_mb)
    if note:
        echo(note)
    for warning in (mem, cpu_warning(n, clock, cores)):
        if warning:
            echo(f"warning: {warning}")
