"""How to start a ``tiltswarm sitl`` process: one place for the command line that the
``tiltswarm excite`` command, the benchmarks and the tests all use."""

from __future__ import annotations

import shutil
import socket
import sys
from collections.abc import Sequence
from pathlib import Path

#: Environment variable a vehicle (and a ground station) reads its MAVLink 2 signing secret from
#: when ``--signing-key`` is not given (64 hex digits): keeps it off command lines, where ``ps``
#: shows it.
SIGNING_KEY_ENV = "TILTSWARM_SIGNING_KEY"


def tiltswarm_argv() -> list[str]:
    """The ``tiltswarm`` console script, or ``python -m tiltswarm`` when it is not on PATH."""
    exe = shutil.which("tiltswarm")
    return [exe] if exe else [sys.executable, "-m", "tiltswarm"]


def free_tcp_port() -> int:
    """A TCP port on 127.0.0.1 that is free now (for a zenoh endpoint)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: Where free ports are looked for: below the kernel's ephemeral range (read from
#: /proc/sys/net/ipv4/ip_local_port_range), from this port up.
FIXED_PORTS_FROM = 10000


def _ephemeral_low() -> int:
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_udp_port(exclude=()) -> int:
    """A UDP port on 127.0.0.1 that is free now, below the kernel's ephemeral range: a
    vehicle binds its port a moment after it is chosen, and meanwhile the ground station opens
    a socket per vehicle on ephemeral ports; a port from that range could be taken by one of
    them first ("Address already in use", seen at 30 vehicles). ``exclude``: ports already
    handed out and not bound yet (a swarm's vehicles each get their own)."""
    import random

    low = _ephemeral_low()
    for _ in range(200):
        port = random.randrange(FIXED_PORTS_FROM, low) if low > FIXED_PORTS_FROM + 100 else 0
        if port in exclude:
            continue
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return s.getsockname()[1]
    raise OSError("no free UDP port on 127.0.0.1")


#: What ``--gcs`` takes (``tiltswarm sitl`` and ``tiltswarm up``), for help and errors.
GCS_URL_FORMS = "udpout:HOST:PORT, udp:HOST:PORT or HOST:PORT"


def gcs_url(text: str) -> str:
    """A ground station's address for ``--gcs``, as the ``udpout:IP:PORT`` link a vehicle
    sends to: ``udpout:HOST:PORT``, ``udp:HOST:PORT`` or ``HOST:PORT`` all mean "send to
    HOST:PORT" (as MAVProxy's ``--out udp:`` and PX4's ground-station link do; in a ``--mavlink``
    URL pymavlink's ``udp:`` would listen instead). The host is resolved here, once, so that a
    name costs no look-up a datagram. Raises ``ValueError`` naming ``text``.

    >>> gcs_url("localhost:14550")
    'udpout:127.0.0.1:14550'
    """
    parts = text.split(":")
    if len(parts) == 3 and parts[0] == "udpin":
        raise ValueError(
            f"{text!r}: a ground station's address to send to ({GCS_URL_FORMS}); a port the "
            "vehicle listens on is a --mavlink udpin: URL"
        )
    scheme = parts[0] in ("udpout", "udp", "udpin", "tcp", "tcpin")  # not a host name
    if len(parts) == 3 and parts[0] in ("udpout", "udp"):
        parts, scheme = parts[1:], False
    if len(parts) != 2 or scheme or not parts[0]:
        raise ValueError(f"{text!r}: expected {GCS_URL_FORMS}")
    host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise ValueError(f"{text!r}: port {port_s!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise ValueError(f"{text!r}: port {port} out of range (1..65535)")
    try:
        ip = socket.gethostbyname(host)
    except (OSError, UnicodeError):
        raise ValueError(f"{text!r}: unknown host {host!r}") from None
    return f"udpout:{ip}:{port}"


def sitl_argv(
    sysid: int,
    port: int,
    clock: str = "realtime",
    log_dir: Path | str | None = None,
    extra: Sequence[str] = (),
    host: str = "127.0.0.1",
) -> list[str]:
    """Command line of one vehicle listening on ``udpin:<host>:<port>``
    (``log_dir`` None: no flight log; ``host``: e.g. its address in a network namespace)."""
    argv = [
        *tiltswarm_argv(),
        "sitl",
        "--sysid",
        str(sysid),
        "--clock",
        clock,
        "--mavlink",
        f"udpin:{host}:{port}",
    ]
    argv += ["--log", str(log_dir)] if log_dir is not None else ["--no-log"]
    return [*argv, *extra]
