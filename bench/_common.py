"""Shared helpers of the benchmarks: machine description and the JSON result file."""

from __future__ import annotations

import json
import os
import platform
import sys
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    return {
        "python": sys.version.split()[0],
        "implementation": platform.python_implementation(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }


def write_result(name: str, metrics: dict, params: dict | None = None) -> Path:
    """Write ``bench/results/NAME.json`` as ``{"bench", "machine", "metrics", "params"}``."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    doc = {"bench": name, "machine": machine(), "metrics": metrics, "params": params or {}}
    path.write_text(json.dumps(doc, indent=1) + "\n")
    return path


def read_result(name: str) -> dict | None:
    """``bench/results/NAME.json`` as written by :func:`write_result`, or None."""
    path = RESULTS / f"{name}.json"
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


# ---------------------------------------------------------------- /proc: CPU and memory
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def proc_tree(pid: int) -> list[int]:
    """``pid`` and all its live descendants (from /proc/*/stat parent ids)."""
    children: dict[int, list[int]] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, ValueError, IndexError):
            continue
        children.setdefault(ppid, []).append(int(d))
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(children.get(p, ()))
    return out


def tree_memory_mb(pid: int) -> dict:
    """Sum of RSS and (where readable) PSS over ``pid`` and its descendants, MB; ``procs``:
    how many processes were counted. PSS shares each shared page among its users, so it
    does not count the interpreter's shared libraries once per process as RSS does."""
    rss = pss = 0.0
    n, pss_ok = 0, True
    for p in proc_tree(pid):
        try:
            with open(f"/proc/{p}/status") as f:
                for line in f:
                    if line.startswith("VmRSS:"):
                        rss += int(line.split()[1]) / 1024
                        n += 1
                        break
        except OSError:
            continue
        try:
            with open(f"/proc/{p}/smaps_rollup") as f:
                for line in f:
                    if line.startswith("Pss:"):
                        pss += int(line.split()[1]) / 1024
                        break
        except OSError:
            pss_ok = False
    return {"rss_mb": rss, "pss_mb": pss if pss_ok else None, "procs": n}


# ---------------------------------------------------------------- machine reference
def python_loop_ms(iterations: int = 1_000_000, repeat: int = 5) -> float:
    """A fixed plain-Python arithmetic loop, best of ``repeat``, ms."""
    import time

    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        s = 0
        for i in range(iterations):
            s += i * i % 7
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def udp_rtt_us(n: int = 2000) -> float:
    """One UDP round trip on loopback (an echo thread in this process), p50 over ``n``, us."""
    import socket
    import statistics
    import threading
    import time

    echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    echo.bind(("127.0.0.1", 0))
    cli = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    cli.bind(("127.0.0.1", 0))
    cli.settimeout(2.0)
    total = n + 100

    def serve():
        for _ in range(total):
            try:
                data, addr = echo.recvfrom(2048)
            except OSError:
                return
            echo.sendto(data, addr)

    th = threading.Thread(target=serve, daemon=True)
    th.start()
    dst = echo.getsockname()
    payload = b"x" * 64
    rtts = []
    try:
        for k in range(total):
            t0 = time.perf_counter()
            cli.sendto(payload, dst)
            cli.recv(2048)
            if k >= 100:  # warm-up
                rtts.append(time.perf_counter() - t0)
    finally:
        echo.close()
        cli.close()
        th.join(1.0)
    return statistics.median(rtts) * 1e6


def zenoh_rtt_us(n: int = 1000) -> float:
    """One zenoh put-get: two peer sessions in this process over loopback TCP (explicit
    listen / connect endpoints), a ping put -> the other session's subscriber puts a pong ->
    our subscriber; p50 over ``n``, us."""
    import queue
    import socket
    import statistics
    import time

    from tiltswarm.zenoh_util import open_session

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    ep = f"tcp/127.0.0.1:{port}"
    a = open_session(listen=[ep])
    b = open_session(connect=[ep])
    import zenoh

    def publisher(session, key):  # as the lockstep clock's: reliable, blocking, express
        return session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            express=True,
        )

    got: queue.SimpleQueue = queue.SimpleQueue()
    try:
        pong = publisher(b, "bench/ref/pong")
        b_sub = b.declare_subscriber("bench/ref/ping", lambda smp: pong.put(smp.payload.to_bytes()))
        a_sub = a.declare_subscriber("bench/ref/pong", lambda smp: got.put(smp.payload.to_bytes()))
        ping = publisher(a, "bench/ref/ping")
        deadline = time.monotonic() + 15.0
        while True:  # until the two sessions see each other's subscriptions
            ping.put(b"hello")
            try:
                got.get(timeout=0.1)
                break
            except queue.Empty:
                if time.monotonic() > deadline:
                    raise TimeoutError("zenoh sessions did not connect in 15 s") from None
        time.sleep(0.2)
        while not got.empty():
            got.get()
        rtts = []
        for k in range(n + 50):
            msg = k.to_bytes(4, "little")
            t0 = time.perf_counter()
            ping.put(msg)
            while got.get(timeout=2.0) != msg:
                pass
            if k >= 50:
                rtts.append(time.perf_counter() - t0)
        b_sub.undeclare()
        a_sub.undeclare()
    finally:
        b.close()
        a.close()
    return statistics.median(rtts) * 1e6


def machine_reference() -> dict:
    """The three reference figures (module doc of ``bench/scale.py``), measured now."""
    ref = {"python_loop_ms": round(python_loop_ms(), 2), "udp_rtt_us": round(udp_rtt_us(), 1)}
    try:
        ref["zenoh_rtt_us"] = round(zenoh_rtt_us(), 1)
    except Exception as exc:  # a reference that fails must not stop the bench
        ref["zenoh_rtt_us"] = None
        ref["zenoh_error"] = f"{type(exc).__name__}: {exc}"
    return ref


class OthersCpu:
    """CPU the rest of the machine used while a measurement ran: the whole machine's busy time
    (/proc/stat) minus this process's and its waited-for children's (getrusage), in cores
    (mean over the interval). On a shared machine this says how much the figures were
    disturbed. Read :meth:`cores` after the children of the interval have been waited for."""

    def __init__(self) -> None:
        self.t0, self.busy0, self.mine0 = self._now()

    @staticmethod
    def _now() -> tuple[float, float, float]:
        import resource
        import time

        with open("/proc/stat") as f:
            v = [int(x) for x in f.readline().split()[1:]]
        idle = v[3] + (v[4] if len(v) > 4 else 0)  # idle + iowait
        busy = (sum(v[:8]) - idle) / CLK_TCK  # guest time is already in user
        s = resource.getrusage(resource.RUSAGE_SELF)
        c = resource.getrusage(resource.RUSAGE_CHILDREN)
        mine = s.ru_utime + s.ru_stime + c.ru_utime + c.ru_stime
        return time.monotonic(), busy, mine

    def cores(self) -> float:
        t1, busy1, mine1 = self._now()
        return round(max(0.0, (busy1 - self.busy0) - (mine1 - self.mine0)) / (t1 - self.t0), 3)
