"""Zenoh sessions the way tiltswarm opens them: peer mode, explicit endpoints, no multicast.

Endpoints are zenoh locators such as ``tcp/127.0.0.1:7447``. Peers find each other only
through the endpoints they are given (``connect``) or offer (``listen``); multicast scouting is
off so that a test or a swarm never picks up a stranger on the LAN. To go through a zenoh
router instead, give the router's endpoint as ``connect`` and ``mode="client"``.
"""

from __future__ import annotations

import json
from collections.abc import Sequence


def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    extra_json5: dict[str, str] | None = None,
):
    """A ``zenoh.Config`` for the given endpoints (``extra_json5``: more ``key -> json5``)."""
    import zenoh

    if mode not in ("peer", "client"):
        raise ValueError(f"zenoh mode {mode!r}: expected peer or client")
    for ep in (*listen, *connect):
        if "/" not in ep:
            raise ValueError(
                f"zenoh endpoint {ep!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447"
            )
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    for k, v in (extra_json5 or {}).items():
        c.insert_json5(k, v)
    return c


def open_session(listen: Sequence[str] = (), connect: Sequence[str] = (), mode: str = "peer"):
    import zenoh

    return zenoh.open(session_config(listen, connect, mode))
