"""One ``tiltswarm sitl`` process hosting one or several vehicles (``--sysid 1-8``).

Consumes: the vehicles' :class:`~sitl.process.VehicleConfig` (one each: its MAVLink URLs and
system id, parameters, seed, faults, uncertainty, wind and log); with ``control_stdin``, lines
``kill SYSID`` on standard input (how ``tiltswarm up`` injects a mission's ``kill`` fault into
a vehicle that shares its process). Publishes: what each vehicle publishes alone - its
MAVLink streams on its own links and its own MCAP log.

Every vehicle is exactly what a vehicle alone in its process is to the outside: the host only
chooses when each one runs.

* Lockstep: one ``select`` over every vehicle's links; a vehicle flies its step as soon as its
  own ground station's grant is in (:class:`sitl.lockstep_vehicle.LockstepPacer`); what it
  does depends on nothing but its own messages, so its log is the same whether it is alone
  or packed (tests/test_packed.py holds it).
* Realtime and speedup: each vehicle's free-running loop (:meth:`SitlVehicle.free_run`) yields
  the wall time it next wants to wake; the host sleeps until the earliest. The vehicles of a
  process share the machine-wide wake-up grid, so they wake together and step one after the
  other in one wake-up.

A ``kill`` ends one vehicle as SIGKILL ends a process (:meth:`SitlVehicle.kill`): its sockets
close, its log stops at what had reached the file, nothing more is sent. A vehicle that
raises inside its step is failed (:meth:`SitlVehicle.fail`: EMERGENCY on its links, the
error in its log, the log closed whole) and its neighbours fly on.
"""

from __future__ import annotations

import os
import select
import sys
import time
import traceback
from collections.abc import Sequence

from sitl.process import SitlVehicle, VehicleConfig, check_config, parse_clock
from tiltswarm.params import ParamError

#: Longest a lockstep host waits in one ``select`` before it looks at its deadlines again.
SELECT_S = 0.05


#: One vehicle in real time, its streams and log on, hovering in offboard: fraction of one core
#: (bench/scale.py part ``vehicle``; a packed vehicle costs less, sharing its process's
#: wake-ups). The capacity warning counts with it.
VEHICLE_CORE_FRACTION = 0.03
#: Warn when the vehicles of a process would want more than this fraction of one core: a
#: process runs on one core at a time.
CORE_WARN_FRACTION = 0.8


def capacity_warning(n_vehicles: int, clock: str) -> str | None:
    """Why ``n_vehicles`` in one process may not keep up with ``clock`` (None: they should):
    the estimate against the one core a process runs on. Under lockstep nothing is late."""
    kind, factor = parse_clock(clock)
    if kind == "lockstep":
        return None
    want = n_vehicles * VEHICLE_CORE_FRACTION * factor
    if want <= CORE_WARN_FRACTION:
        return None
    return (
        f"warning: {n_vehicles} vehicles at {clock} want about {want:.1f} cores "
        f"({VEHICLE_CORE_FRACTION:.0%} of a core each x {factor:g}) and one process runs on one: "
        "they will fall behind the clock (fewer vehicles a process, or --clock lockstep)"
    )


class HostError(ValueError):
    """A host's vehicles cannot start (a repeated id, a bad parameter of one of them)."""


def check_configs(configs: Sequence[VehicleConfig]) -> None:
    """Every config valid, before any vehicle opens a socket or a log: a process never starts
    some of its vehicles and refuses the rest. Raises :class:`HostError` naming the vehicle."""
    seen: set[int] = set()
    clocks = {c.clock for c in configs}
    if len(clocks) > 1:
        raise HostError(f"one clock for the vehicles of a process, got {', '.join(clocks)}")
    for c in configs:
        if c.sysid in seen:
            raise HostError(f"--sysid: {c.sysid} given twice")
        seen.add(c.sysid)
        try:
            check_config(c)
        except ParamError as exc:
            raise HostError(f"vehicle {c.sysid}: {exc}") from None


class VehicleHost:
    """The vehicles of one process and the loop that flies them (module doc)."""

    def __init__(self, vehicles: Sequence[SitlVehicle], control_stdin: bool = False) -> None:
        self.vehicles = list(vehicles)
        self.running = True
        self.failed: dict[int, str] = {}
        self.killed: set[int] = set()
        self._stdin = sys.stdin.fileno() if control_stdin else None
        self._stdin_buf = b""

    @classmethod
    def from_configs(
        cls, configs: Sequence[VehicleConfig], control_stdin: bool = False
    ) -> VehicleHost:
        """Check every config (:func:`check_configs`), then open the vehicles."""
        check_configs(configs)
        vehicles: list[SitlVehicle] = []
        try:
            for cfg in configs:
                vehicles.append(SitlVehicle(cfg))
        except BaseException:
            for v in vehicles:
                v.close()
            raise
        return cls(vehicles, control_stdin)

    # ------------------------------------------------------------------ control
    def stop(self) -> None:
        """SIGTERM / SIGINT: every vehicle ends (its log closed whole)."""
        self.running = False
        for v in self.vehicles:
            v.running = False

    def _read_control(self) -> None:
        """Lines ``kill SYSID`` on standard input (``control_stdin``); EOF: no more control."""
        try:
            data = os.read(self._stdin, 4096)
        except OSError:
            data = b""
        if not data:
            self._stdin = None
            return
        self._stdin_buf += data
        *lines, self._stdin_buf = self._stdin_buf.split(b"\n")
        for line in lines:
            words = line.decode("ascii", "replace").split()
            if len(words) == 2 and words[0] == "kill" and words[1].isdigit():
                self.kill(int(words[1]))
            elif words:
                print(f"tiltswarm sitl: ignored control line {line!r}", file=sys.stderr)

    def kill(self, sysid: int) -> None:
        for v in self.vehicles:
            if v.cfg.sysid == sysid and v.running:
                v.kill()
                self.killed.add(sysid)

    def _fail(self, v: SitlVehicle, exc: BaseException) -> None:
        where = traceback.extract_tb(exc.__traceback__)[-1]
        why = f"{type(exc).__name__}: {exc} ({os.path.basename(where.filename)}:{where.lineno})"
        self.failed[v.cfg.sysid] = why
        print(f"tiltswarm sitl {v.cfg.sysid}: failed in its step: {why}", file=sys.stderr)
        traceback.print_exception(exc, file=sys.stderr)
        v.fail(why)

    @property
    def live(self) -> list[SitlVehicle]:
        return [v for v in self.vehicles if v.running]

    # ------------------------------------------------------------------ loops
    def run(self) -> int:
        """Fly every vehicle to its end; the exit code: 0, or 1 if a vehicle failed."""
        kind, factor = parse_clock(self.vehicles[0].cfg.clock)
        try:
            if kind == "lockstep":
                self._run_lockstep()
            else:
                self._run_free(factor)
        finally:
            for v in self.vehicles:
                v.close()
        return 1 if self.failed else 0

    def _run_lockstep(self) -> None:
        from sitl.lockstep_vehicle import LockstepPacer

        pacers = {id(v): LockstepPacer(v) for v in self.vehicles}
        while self.running:
            live = [v for v in self.vehicles if v.running]
            if not live:
                return
            by_fd = {}
            for v in live:
                for link in v.links:
                    by_fd[link.sock.fileno()] = (v, link)
            fds = list(by_fd)
            if self._stdin is not None:
                fds.append(self._stdin)
            ready, _, _ = select.select(fds, [], [], SELECT_S)
            if self._stdin is not None and self._stdin in ready:
                self._read_control()
            for fd in ready:
                if fd in by_fd:
                    v, link = by_fd[fd]
                    if v.running:
                        pacers[id(v)].read(link)
            now = time.monotonic()
            for v in live:
                if not v.running:
                    continue  # killed meanwhile
                p = pacers[id(v)]
                if p.granted:
                    try:
                        p.advance()
                    except Exception as exc:
                        self._fail(v, exc)
                        continue
                    if p.done:
                        v.running = False
                elif p.overdue(now):
                    print(p.why_stopped, file=sys.stderr)
                    v.running = False

    def _run_free(self, factor: float) -> None:
        runs = {id(v): v.free_run(factor) for v in self.vehicles}
        wake = {id(v): 0.0 for v in self.vehicles}
        while self.running:
            live = [v for v in self.vehicles if v.running]
            if not live:
                return
            for v in live:
                if wake[id(v)] > time.monotonic():
                    continue
                try:
                    wake[id(v)] = next(runs[id(v)])
                except StopIteration:
                    v.running = False
                except Exception as exc:
                    self._fail(v, exc)
            earliest = min((wake[id(v)] for v in self.vehicles if v.running), default=0.0)
            timeout = earliest - time.monotonic()
            if self._stdin is not None:
                ready, _, _ = select.select([self._stdin], [], [], max(0.0, timeout))
                if ready:
                    self._read_control()
            elif timeout > 0:
                time.sleep(timeout)


def parse_sysids(text: str) -> list[int]:
    """``--sysid``: ``N``, a range ``A-B`` or a list of either, ``1,3,5-8``; each id 1..255 and
    given once. Raises :class:`HostError` naming what was wrong.

    >>> parse_sysids("1-3,7")
    [1, 2, 3, 7]
    """
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.strip().partition("-")
        try:
            lo = int(a)
            hi = int(b) if sep else lo
        except ValueError:
            raise HostError(
                f"--sysid {text!r}: expected N, A-B or a list of them (1,3,5-8)"
            ) from None
        if not (1 <= lo <= 255 and 1 <= hi <= 255):
            raise HostError(f"--sysid {text!r}: system ids are 1..255")
        if hi < lo:
            raise HostError(f"--sysid {text!r}: range {part.strip()} runs backwards")
        out.extend(range(lo, hi + 1))
    repeated = sorted({s for s in out if out.count(s) > 1})
    if repeated:
        raise HostError(f"--sysid {text!r}: {', '.join(map(str, repeated))} given twice")
    return out


def main(configs: Sequence[VehicleConfig], control_stdin: bool = False) -> int:
    import signal

    why = capacity_warning(len(configs), configs[0].clock) if configs else None
    if why:
        print(f"tiltswarm sitl: {why}", file=sys.stderr)
    host = VehicleHost.from_configs(configs, control_stdin)

    def stop(signum, frame):
        host.stop()

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    return host.run()
