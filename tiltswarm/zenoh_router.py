"""``tiltswarm router``: the zenoh router of one host when the swarm spans several hosts.

Consumes: zenoh links from the processes of its host (client sessions, ``--zenoh-mode client
--zenoh-connect tcp/127.0.0.1:7447``) and from the other hosts' routers (its ``connect``
endpoints, or theirs to its ``listen`` endpoints). Publishes: nothing of its own; it routes
every sample, query and liveliness token between them. Prints one line when it is up and runs
until SIGINT or SIGTERM (exit 0).

The session is :func:`tiltswarm.zenoh_util.open_session` in ``router`` mode, so it has what
every tiltswarm session has: multicast scouting off (only the given endpoints), the short lease
(:data:`~tiltswarm.zenoh_util.LEASE_MS`: a frozen process behind it, or a router cut off with
its link open, is dropped and its liveliness tokens deleted within it) and, with ``auth``,
zenoh user/password authentication on every link, the other routers' included.
``docs/multihost.md`` is the recipe.
"""

from __future__ import annotations

import signal
import sys
import threading
from collections.abc import Sequence
from typing import TextIO

from tiltswarm.zenoh_util import LEASE_MS, ZenohAuth, open_session

#: zenoh's router port, on every interface: what a router listens on when not told.
DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def describe(
    zid: str, listen: Sequence[str], connect: Sequence[str], auth: ZenohAuth | None
) -> str:
    """The line a router prints when it is up."""
    parts = [f"tiltswarm router {zid}: listening on {' '.join(listen)}"]
    parts.append(f"connecting to {' '.join(connect)}" if connect else "connecting to no router")
    parts.append(f"lease {LEASE_MS / 1e3:g} s")
    parts.append(f"zenoh auth user {auth.user!r}" if auth is not None else "no zenoh auth")
    return ", ".join(parts)


def run_router(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    auth: ZenohAuth | None = None,
    out: TextIO = sys.stdout,
    stop: threading.Event | None = None,
) -> int:
    """Open the router session, print :func:`describe`'s line to ``out`` and serve until
    ``stop`` is set (by SIGINT / SIGTERM when called from the main thread). Returns 0.

    Raises ``ValueError`` (one line) when the session cannot open: an endpoint that does not
    parse or resolve, a listen port in use, an unreadable credentials dictionary."""
    listen = list(listen) or [DEFAULT_LISTEN]
    stop = stop if stop is not None else threading.Event()
    session = open_session(listen, connect, "router", auth)
    previous = {}
    try:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                previous[sig] = signal.signal(sig, lambda *_: stop.set())
        print(describe(str(session.info.zid()), listen, connect, auth), file=out, flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        session.close()
    return 0
