"""Hosts on one LAN, made of network namespaces: N namespaces, each a veth to one Linux bridge in
the root namespace, for the multi-host tests (issue 14: hosts that leave and come back). Pure
helpers around ``ip`` and ``nft`` (root only), as :mod:`sitl.netns` is around ``ip`` and ``tc``.

A :class:`Lan` of ``n`` hosts is one bridge ``tsb<pid>-<k>`` with the address
``10.78.K.254/24`` (K: the first /24 no address of the root namespace uses yet, so parallel
runs do not clash) and one :class:`Host` per namespace ``tsh<pid>-<k>-<i>``: ``10.78.K.i/24``
on its end of the veth, loopback up. A command run through :meth:`Host.argv` runs inside it and
reaches the other hosts at their :attr:`Host.addr`. :meth:`Host.cut` takes the bridge's end of
its veth down (a cable pulled: the host keeps its address and its loopback, nothing crosses to
or from the LAN), :meth:`Host.restore` brings it up again. :meth:`Host.nft_loss` adds an
nftables rule in the host's namespace that drops a random ``pct`` of the packets arriving from
one other host (``numgen random mod 100 < pct``, with a counter: :meth:`Host.nft_dropped`).
:meth:`Lan.delete` (also on leaving a ``with`` block and at interpreter exit) kills whatever
still runs inside the hosts, deletes the namespaces (their veths go with them) and the bridge.

:func:`probe` says whether all this works here: None, or a one-line reason.

    with Lan(3).create() as lan:
        h1, h2, h3 = lan.hosts
        h2.nft_loss(20, from_host=h1)
        router = subprocess.Popen(h1.argv(["tiltswarm", "router", "--listen",
                                           f"tcp/{h1.addr}:7447"]))
        h3.cut(); ...; h3.restore()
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

from sitl.netns import NetnsError, run

#: First two octets of every LAN's /24: 10.78.K.0/24, K = 1..254 (sitl.netns uses 10.77).
PREFIX = "10.78"
#: The bridge's own address in its /24 (the hosts are .1 .. .N).
BRIDGE_HOST = 254
#: nftables table every host's rules live in (``inet``: IPv4 and IPv6).
NFT_TABLE = "tiltswarm"
_count = itertools.count(1)


def used_subnets() -> set[int]:
    """The K of every 10.78.K.x address configured in the root namespace."""
    out = run(["ip", "-4", "-o", "addr", "show"], check=False).stdout
    return {int(n) for n in re.findall(rf"inet {re.escape(PREFIX)}\.(\d+)\.\d+/", out)}


def _running(pid: int) -> bool:
    """Whether ``pid`` still runs (a zombie, killed but not yet reaped by its parent, does not)."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rpartition(")")[2].split()[0] != "Z"
    except (OSError, IndexError):
        return False


class Host:
    """One namespace on the LAN's bridge (module doc). Made by :class:`Lan`."""

    def __init__(self, lan: Lan, number: int) -> None:
        self.lan, self.number = lan, number
        self.name = f"{lan.name.replace('tsb', 'tsh')}-{number}"
        tag = f"{os.getpid()}{lan.serial}"
        self.bridge_if = f"tb{tag}b{number}"  # <= 15 characters
        self.host_if = f"tb{tag}h{number}"
        self._nft_rules = 0

    @property
    def addr(self) -> str:
        return f"{self.lan.subnet}.{self.number}"

    def __repr__(self) -> str:
        return f"Host({self.number}, {self.addr}, {self.name})"

    def _create(self) -> None:
        run(["ip", "netns", "add", self.name])
        self.lan._made.append(self)
        run(
            [
                "ip",
                "link",
                "add",
                self.bridge_if,
                "type",
                "veth",
                "peer",
                "name",
                self.host_if,
                "netns",
                self.name,
            ]
        )
        run(["ip", "link", "set", self.bridge_if, "master", self.lan.bridge])
        run(["ip", "link", "set", self.bridge_if, "up"])
        run(["ip", "-n", self.name, "addr", "add", f"{self.addr}/24", "dev", self.host_if])
        run(["ip", "-n", self.name, "link", "set", self.host_if, "up"])
        run(["ip", "-n", self.name, "link", "set", "lo", "up"])

    def argv(self, command: Sequence[str]) -> list[str]:
        """``command`` run inside the host."""
        return ["ip", "netns", "exec", self.name, *command]

    # ---------------------------------------------------------------- the cable
    def cut(self) -> None:
        """The host's cable pulled: the bridge's end of its veth down (the host's own end loses
        its carrier; its address and loopback stay, so what runs inside keeps talking to
        itself)."""
        run(["ip", "link", "set", self.bridge_if, "down"])

    def restore(self) -> None:
        """The cable back: the bridge's end up again."""
        run(["ip", "link", "set", self.bridge_if, "up"])

    # ---------------------------------------------------------------- nftables
    def _nft(self, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        return run(self.argv(["nft", *args]), check=check)

    def nft_loss(self, pct: float, from_host: Host) -> None:
        """Drop a random ``pct`` % of the IPv4 packets this host receives from ``from_host``:
        ``ip saddr A numgen random mod 100 < pct counter drop`` on an input hook of this host's
        namespace (``pct`` is rounded to a whole percent)."""
        k = round(pct)
        if not 0 <= k <= 100:
            raise ValueError(f"nft_loss: pct {pct!r} not in 0..100")
        if self._nft_rules == 0:
            self._nft("add", "table", "inet", NFT_TABLE)
            self._nft(
                "add",
                "chain",
                "inet",
                NFT_TABLE,
                "input",
                "{ type filter hook input priority 0 ; policy accept ; }",
            )
        self._nft(
            "add",
            "rule",
            "inet",
            NFT_TABLE,
            "input",
            "ip",
            "saddr",
            from_host.addr,
            "numgen",
            "random",
            "mod",
            "100",
            "<",
            str(k),
            "counter",
            "drop",
        )
        self._nft_rules += 1

    def nft_dropped(self) -> tuple[int, int]:
        """(packets, bytes) the loss rules of this host dropped so far (0, 0 without rules)."""
        if self._nft_rules == 0:
            return 0, 0
        out = self._nft("list", "chain", "inet", NFT_TABLE, "input").stdout
        counts = re.findall(r"counter packets (\d+) bytes (\d+) drop", out)
        return sum(int(p) for p, _ in counts), sum(int(b) for _, b in counts)

    def nft_clear(self) -> None:
        """Remove this host's loss rules (no error if there were none)."""
        if self._nft_rules:
            self._nft("delete", "table", "inet", NFT_TABLE, check=False)
            self._nft_rules = 0

    # ---------------------------------------------------------------- what runs inside
    def pids(self) -> list[int]:
        out = run(["ip", "netns", "pids", self.name], check=False).stdout
        return [int(p) for p in out.split()]

    def kill_all(self, timeout_s: float = 5.0) -> None:
        """SIGKILL every process inside (they run in a namespace this process made) and wait
        until they are gone."""
        pids = self.pids()
        for p in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p, signal.SIGKILL)
        deadline = time.monotonic() + timeout_s
        while pids and time.monotonic() < deadline:
            pids = [p for p in pids if _running(p)]
            time.sleep(0.02)


class Lan:
    """A bridge and ``n`` hosts on it (module doc); ``subnet_index``: the K of
    ``10.78.K.0/24`` (None: the first one no address uses yet)."""

    def __init__(self, n: int, subnet_index: int | None = None) -> None:
        if not 1 <= n < BRIDGE_HOST:
            raise ValueError(f"Lan: {n} hosts, 1..{BRIDGE_HOST - 1}")
        self.serial = next(_count)
        self.name = f"tsb{os.getpid()}-{self.serial}"
        self.bridge = f"tb{os.getpid()}{self.serial}br"
        self.index = subnet_index
        self.hosts = [Host(self, i) for i in range(1, n + 1)]
        self._made: list[Host] = []
        self.created = False

    @property
    def subnet(self) -> str:
        return f"{PREFIX}.{self.index}"

    def create(self) -> Lan:
        """Make the bridge, the hosts and their veths, the addresses; bring the links up."""
        if self.index is None:
            used = used_subnets()
            self.index = next((k for k in range(1, 255) if k not in used), None)
            if self.index is None:
                raise NetnsError(["ip", "addr"], f"no free {PREFIX}.K.0/24 left")
        run(["ip", "link", "add", self.bridge, "type", "bridge"])
        self.created = True
        atexit.register(self.delete)
        try:
            run(["ip", "addr", "add", f"{self.subnet}.{BRIDGE_HOST}/24", "dev", self.bridge])
            run(["ip", "link", "set", self.bridge, "up"])
            for h in self.hosts:
                h._create()
        except NetnsError:
            self.delete()
            raise
        return self

    def delete(self) -> None:
        """Kill what still runs inside the hosts, delete them and the bridge. Idempotent."""
        if not self.created:
            return
        self.created = False
        with contextlib.suppress(ValueError):
            atexit.unregister(self.delete)
        for h in self._made:
            h.kill_all()
        for h in self._made:
            run(["ip", "netns", "del", h.name], check=False)
            run(["ip", "link", "del", h.bridge_if], check=False)  # gone with the namespace
        self._made.clear()
        run(["ip", "link", "del", self.bridge], check=False)

    def __enter__(self) -> Lan:
        if not self.created:
            self.create()
        return self

    def __exit__(self, *exc) -> None:
        self.delete()


@functools.cache
def probe(nft: bool = False) -> str | None:
    """None if a bridge with namespaces on it (and, with ``nft``, nftables in a namespace)
    works here; else a one-line reason: not root, no ``ip`` / ``nft``, the bridge, a namespace
    or its veth failed, nftables refused the rule."""
    if os.geteuid() != 0:
        return "not root: network namespaces, veth pairs and bridges need CAP_NET_ADMIN"
    if shutil.which("ip") is None:
        return "iproute2 'ip' not found on PATH"
    if nft and shutil.which("nft") is None:
        return "nftables 'nft' not found on PATH (Debian package nftables)"
    lan = Lan(2)
    try:
        try:
            lan.create()
        except NetnsError as exc:
            return f"a bridge with two network namespaces failed: {exc}"
        if nft:
            try:
                lan.hosts[1].nft_loss(0, from_host=lan.hosts[0])
                lan.hosts[1].nft_dropped()
            except NetnsError as exc:
                return f"nftables in a network namespace failed: {exc}"
        return None
    finally:
        lan.delete()
