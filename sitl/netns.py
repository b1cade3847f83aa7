"""Network namespaces joined by a veth pair, with ``tc netem`` on it: real kernel drops and
delay for the link-impairment tests. Pure helpers around ``ip`` and ``tc`` (root only).

A :class:`Netns` is one namespace ``tsw<pid>-<k>`` holding one end of a veth pair, the other
end in the root namespace: ``10.77.N.1/30`` on the root end, ``10.77.N.2/30`` in the namespace,
both up, and the namespace's loopback too. A command run through :meth:`Netns.argv` (``ip netns
exec NAME ...``) runs inside it and reaches the root namespace at ``10.77.N.1``; the root
namespace reaches it at ``10.77.N.2``. :meth:`Netns.netem` puts ``netem loss X% delay Yms Zms``
on the egress of one end (``"ns"``: what the namespace sends; ``"host"``: what the root namespace
sends into it); :meth:`Netns.clear` takes it off. :meth:`Netns.delete` (also on leaving a
``with`` block and at interpreter exit) kills the processes still inside, deletes the
namespace and the pair with it.

:func:`probe` says whether all this works on this machine: None, or a one-line reason.

    with Netns().create() as ns:
        ns.netem(loss_pct=20, delay_ms=50, jitter_ms=10)
        subprocess.run(ns.argv(["tiltswarm", "sitl", "--sysid", "1", "--mavlink",
                                f"udpin:{ns.ns_ip}:14541"]))
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import itertools
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Sequence

#: First two octets of every pair's /30: 10.77.N.0/30, N = 1..254.
PREFIX = "10.77"
_count = itertools.count(1)


class NetnsError(RuntimeError):
    """An ``ip`` / ``tc`` command failed: ``reason`` is its first line of error."""

    def __init__(self, argv: Sequence[str], reason: str) -> None:
        super().__init__(f"{' '.join(argv)}: {reason}")
        self.reason = reason


def _reason(text: str) -> str:
    line = next((s.strip() for s in text.splitlines() if s.strip()), "no output")
    return line.removeprefix("Error: ").rstrip(".")


def run(argv: Sequence[str], check: bool = True) -> subprocess.CompletedProcess:
    """Run one ``ip`` / ``tc`` command; :class:`NetnsError` if it fails and ``check``."""
    try:
        r = subprocess.run(list(argv), capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise NetnsError(argv, str(exc)) from None
    if check and r.returncode != 0:
        raise NetnsError(argv, _reason(r.stderr or r.stdout))
    return r


def used_subnets() -> set[int]:
    """The N of every 10.77.N.x address configured in the root namespace."""
    out = run(["ip", "-4", "-o", "addr", "show"], check=False).stdout
    return {int(n) for n in re.findall(rf"inet {re.escape(PREFIX)}\.(\d+)\.\d+/", out)}


class Netns:
    """One namespace and a veth pair to the root namespace (module doc).

    ``index``: the N of ``10.77.N.0/30`` (None: the first one no address uses yet)."""

    def __init__(self, index: int | None = None) -> None:
        pid, k = os.getpid(), next(_count)
        self.index = index
        self.name = f"tsw{pid}-{k}"
        self.host_if = f"tw{pid}h{k}"  # <= 15 characters (pid <= 7 digits)
        self.ns_if = f"tw{pid}n{k}"
        self.created = False

    @property
    def host_ip(self) -> str:
        return f"{PREFIX}.{self.index}.1"

    @property
    def ns_ip(self) -> str:
        return f"{PREFIX}.{self.index}.2"

    def create(self) -> Netns:
        """Make the namespace, the pair, the addresses; bring the links up."""
        if self.index is None:
            used = used_subnets()
            self.index = next((n for n in range(1, 255) if n not in used), None)
            if self.index is None:
                raise NetnsError(["ip", "addr"], f"no free {PREFIX}.N.0/30 left")
        run(["ip", "netns", "add", self.name])
        self.created = True
        atexit.register(self.delete)
        try:
            run(
                [
                    "ip",
                    "link",
                    "add",
                    self.host_if,
                    "type",
                    "veth",
                    "peer",
                    "name",
                    self.ns_if,
                    "netns",
                    self.name,
                ]
            )
            run(["ip", "addr", "add", f"{self.host_ip}/30", "dev", self.host_if])
            run(["ip", "link", "set", self.host_if, "up"])
            run(["ip", "-n", self.name, "addr", "add", f"{self.ns_ip}/30", "dev", self.ns_if])
            run(["ip", "-n", self.name, "link", "set", self.ns_if, "up"])
            run(["ip", "-n", self.name, "link", "set", "lo", "up"])
        except NetnsError:
            self.delete()
            raise
        return self

    def argv(self, command: Sequence[str]) -> list[str]:
        """``command`` run inside the namespace."""
        return ["ip", "netns", "exec", self.name, *command]

    def _dev(self, end: str) -> tuple[list[str], str]:
        if end == "ns":
            return self.argv(["tc"]), self.ns_if
        if end == "host":
            return ["tc"], self.host_if
        raise ValueError(f"end: 'ns' or 'host', got {end!r}")

    def netem(
        self, loss_pct: float = 0.0, delay_ms: float = 0.0, jitter_ms: float = 0.0, end: str = "ns"
    ) -> None:
        """``netem loss X% delay Yms Zms`` on the egress of one end (replacing what is there)."""
        tc, dev = self._dev(end)
        run(
            [
                *tc,
                "qdisc",
                "replace",
                "dev",
                dev,
                "root",
                "netem",
                "loss",
                f"{loss_pct:g}%",
                "delay",
                f"{delay_ms:g}ms",
                f"{jitter_ms:g}ms",
            ]
        )

    def clear(self, end: str = "ns") -> None:
        """Back to the default qdisc on that end (no error if there was no netem)."""
        tc, dev = self._dev(end)
        run([*tc, "qdisc", "del", "dev", dev, "root"], check=False)

    def qdisc_stats(self, end: str = "ns") -> str:
        """``tc -s qdisc show`` of that end (sent / dropped counts), for diagnostics."""
        tc, dev = self._dev(end)
        return run([*tc, "-s", "qdisc", "show", "dev", dev], check=False).stdout.strip()

    def pids(self) -> list[int]:
        out = run(["ip", "netns", "pids", self.name], check=False).stdout
        return [int(p) for p in out.split()]

    def delete(self) -> None:
        """Kill what still runs inside, delete the namespace and the pair. Idempotent."""
        if not self.created:
            return
        self.created = False
        with contextlib.suppress(ValueError):
            atexit.unregister(self.delete)
        pids = self.pids()
        for p in pids:  # started in this namespace by this process (its name is ours)
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        deadline = time.monotonic() + 5.0
        while pids and time.monotonic() < deadline:
            pids = [p for p in pids if os.path.exists(f"/proc/{p}")]
            time.sleep(0.02)
        run(["ip", "netns", "del", self.name], check=False)
        run(["ip", "link", "del", self.host_if], check=False)  # gone with the namespace, usually

    def __enter__(self) -> Netns:
        if not self.created:
            self.create()
        return self

    def __exit__(self, *exc) -> None:
        self.delete()


NETEM_HINT = {"Specified qdisc kind is unknown": "kernel module sch_netem not loaded"}


@functools.cache
def probe(netem: bool = True) -> str | None:
    """None if namespaces, veth pairs (and, with ``netem``, ``tc netem``) work here; else
    a one-line reason: not root, no ``ip`` / ``tc``, the namespace or pair failed, no netem."""
    if os.geteuid() != 0:
        return "not root: network namespaces and veth pairs need CAP_NET_ADMIN"
    for tool in ("ip", "tc") if netem else ("ip",):
        if shutil.which(tool) is None:
            return f"iproute2 '{tool}' not found on PATH"
    ns = Netns()
    try:
        try:
            ns.create()
        except NetnsError as exc:
            return f"network namespace with a veth pair failed: {exc}"
        if netem:
            try:
                ns.netem(loss_pct=0.0)
            except NetnsError as exc:
                why = exc.reason
                hint = next((h for k, h in NETEM_HINT.items() if k in why), None)
                return f"tc netem unavailable: {why}" + (f" ({hint})" if hint else "")
        return None
    finally:
        ns.delete()
