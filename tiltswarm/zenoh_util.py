"""Zenoh sessions the way tiltswarm opens them: explicit endpoints, no multicast, a short lease.

Endpoints are zenoh locators such as ``tcp/127.0.0.1:7447``. Peers find each other only
through the endpoints they are given (``connect``) or offer (``listen``); multicast scouting is
off so that a test or a swarm never picks up a stranger on the LAN.

Modes: ``peer`` (the default, one machine: processes linked directly over loopback);
``router`` (``tiltswarm router``, one per host when the swarm spans hosts: it listens for the
processes of its host and links to the other hosts' routers, ``docs/multihost.md``);
``client`` (a process attached to its host's router: ``connect=[router endpoint]``).

Every session tiltswarm opens announces the lease :data:`LEASE_MS` (zenoh's default is 10 s),
so a process that is alive but frozen, or cut off with its TCP link still open, is dropped by
the others - and its liveliness tokens deleted - within that lease.

Access control (:class:`ZenohAuth`, ``--zenoh-auth FILE``): zenoh's user/password
authentication, ``transport/auth/usrpwd/{user,password,dictionary_file}``. A session with it
presents ``user``/``password`` to every peer it opens a link to and accepts a link only from a
peer whose ``user:password`` is a line of its ``dictionary_file``; a session without it cannot
link to one with it in either direction (checked with eclipse-zenoh 1.10), so a stranger on the
network neither hears the swarm nor talks to it.
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

#: Environment variable naming the credentials file when ``--zenoh-auth`` is not given.
AUTH_ENV = "TILTSWARM_ZENOH_AUTH"

MODES = ("peer", "client", "router")

#: Link lease [ms] every tiltswarm session announces (``transport/link/tx/lease``; zenoh's
#: default is 10000). Zenoh closes a link when nothing arrived on it for the lease its *sender*
#: announced (measured: a frozen process announcing 800 ms is dropped in 0.7 s by a peer on the
#: default lease; the reverse takes the 10 s), and closing the link deletes the liveliness tokens
#: that came over it. A frozen (SIGSTOP) or silently partitioned ground-station node - its TCP
#: socket open, nothing sent - is therefore seen lost within this lease instead of 10 s: between
#: ``LEASE_MS - LEASE_MS / KEEP_ALIVES_PER_LEASE`` and ``LEASE_MS`` after it froze, well inside
#: the 1 s issue 14 asks for (``bench/reliability.py --frozen``). Why not shorter: a live link is
#: dropped by mistake only when its sender's keep-alives stop for ``LEASE_MS - LEASE_MS /
#: KEEP_ALIVES_PER_LEASE`` = 600 ms. Keep-alives come from zenoh's own Rust threads (no GIL),
#: so that takes a process starved of CPU for 0.6 s or a TCP retransmission stall longer than
#: 0.4 s, which a loaded 2-core machine and a LAN do not reach (measured with CPU burners
#: beside it: no live token lost); a lossy long-haul link may need a longer lease.
LEASE_MS = 800
#: Keep-alive messages per lease when no data flows (``transport/link/tx/keep_alive``, zenoh's
#: default 4: one every 200 ms here; zenoh's note cites ITU-T G.8013/Y.1731, a link failed after
#: 3.5 missed intervals).
KEEP_ALIVES_PER_LEASE = 4
#: Router mode: how long [ms] a router lets a BLOCK message wait for room in the queue of a
#: link before it closes that link (``transport/link/tx/queue/congestion_control/block/
#: wait_before_close``, zenoh's default 5 s). The swarm's publishers block (lockstep's clock
#: traffic must not be dropped), and a router forwarding them into the link of a host that was
#: cut off waits there with the rest of its traffic behind: measured with three hosts
#: (tests/test_hosts.py), the cut of one host froze the coordinator's own host for 5 s, and the
#: coordinator lost every agent. The link is dead once its queue stays full for this long; the
#: stall stays below the mission's heartbeat window (0.3 s by default).
ROUTER_BLOCK_CLOSE_MS = 100


@dataclass(frozen=True)
class ZenohAuth:
    """Credentials of this process (``user``, ``password``) and the file of the
    ``user:password`` lines it accepts from peers (``dictionary_file``); ``source`` is the
    file they were read from, to hand to child processes. The password is kept out of
    ``repr``."""

    user: str
    password: str = field(repr=False)
    dictionary_file: Path
    source: Path | None = None

    def json5(self) -> dict[str, str]:
        """The ``key -> json5`` entries of the zenoh configuration."""
        return {
            "transport/auth/usrpwd/user": json.dumps(self.user),
            "transport/auth/usrpwd/password": json.dumps(self.password),
            "transport/auth/usrpwd/dictionary_file": json.dumps(str(self.dictionary_file)),
        }


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ValueError(f"{what} {str(path)!r}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{what} {str(path)!r}: is a directory, not a file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} {str(path)!r}: cannot read it: {type(exc).__name__}") from None


def _credential_lines(path: Path, what: str) -> list[tuple[str, str]]:
    """The ``(user, password)`` of every non-blank line, checked the way zenoh reads its
    dictionary file (split at the first ``:``, both parts non-empty; no comments). Errors name
    the line, never its content."""
    pairs = []
    for n, raw in enumerate(_read_text(path, what).splitlines(), 1):
        line = raw.strip()
        if not line:
            continue
        user, sep, password = line.partition(":")
        if not sep or not user or not password:
            raise ValueError(
                f"{what} {str(path)!r} line {n}: expected USER:PASSWORD "
                "(non-empty user and password, no comments)"
            )
        pairs.append((user, password))
    if not pairs:
        raise ValueError(f"{what} {str(path)!r}: no USER:PASSWORD line")
    return pairs


def load_zenoh_auth(path: Path | str) -> ZenohAuth:
    """Credentials from a file, in one of two forms.

    ``NAME.toml``: ``user = "..."``, ``password = "..."``, ``dictionary_file = "..."`` (the
    accepted ``user:password`` lines; a relative path is relative to the TOML file).

    Any other name: ``user:password`` lines (zenoh's dictionary format); the first line is this
    process's credentials and the whole file is the dictionary, so one file shared by every
    process of the swarm is enough.

    Raises ``ValueError`` naming the file and what is wrong with it.
    """
    path = Path(path)
    what = "--zenoh-auth"
    if path.suffix.lower() != ".toml":
        user, password = _credential_lines(path, what)[0]
        return ZenohAuth(user, password, path.resolve(), path.resolve())
    import tomllib

    try:
        doc = tomllib.loads(_read_text(path, what))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} {str(path)!r}: not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - {"user", "password", "dictionary_file"})
    if unknown:
        raise ValueError(f"{what} {str(path)!r}: unknown key {unknown[0]!r}")
    for key in ("user", "password", "dictionary_file"):
        if not isinstance(doc.get(key), str) or not doc[key]:
            raise ValueError(f"{what} {str(path)!r}: {key} must be a non-empty string")
    if ":" in doc["user"]:
        raise ValueError(f"{what} {str(path)!r}: user must not contain ':'")
    dictionary = Path(doc["dictionary_file"])
    if not dictionary.is_absolute():
        dictionary = path.parent / dictionary
    _credential_lines(dictionary, f"{what} {str(path)!r}: dictionary_file")
    return ZenohAuth(doc["user"], doc["password"], dictionary.resolve(), path.resolve())


def zenoh_auth_from(path: Path | str | None) -> ZenohAuth | None:
    """``load_zenoh_auth(path)``; without a path, the file named by ``$TILTSWARM_ZENOH_AUTH``
    (unset or empty: no authentication)."""
    if path is None:
        path = os.environ.get(AUTH_ENV) or None
    return None if path is None else load_zenoh_auth(path)


#: zenoh link protocols whose address is HOST:PORT
_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")


def check_endpoint(endpoint: str) -> None:
    """Raise ``ValueError`` unless ``endpoint`` reads as a zenoh endpoint, ``PROTO/ADDRESS``
    (``HOST:PORT`` for the IP protocols). Checked before the session opens: a router or a peer
    retries its ``connect`` endpoints in the background instead of failing on them."""
    proto, sep, rest = endpoint.partition("/")
    if not sep or not proto or not rest:
        raise ValueError(
            f"zenoh endpoint {endpoint!r}: expected PROTO/ADDRESS, e.g. tcp/127.0.0.1:7447"
        )
    if proto in _IP_PROTOCOLS:
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        host, sep, port = address.rpartition(":")
        if not sep or not host or not port.isdigit() or int(port) > 65535:
            raise ValueError(
                f"zenoh endpoint {endpoint!r}: expected {proto}/HOST:PORT, e.g. "
                f"{proto}/127.0.0.1:7447"
            )


def session_config(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    extra_json5: dict[str, str] | None = None,
    auth: ZenohAuth | None = None,
):
    """A ``zenoh.Config`` for the given endpoints and mode (``peer``, ``client`` or ``router``)
    with the lease :data:`LEASE_MS` and multicast scouting off (``extra_json5``: more ``key ->
    json5``; ``auth``: user/password authentication, none by default). A router gets the same
    lease and authentication as every other session, so a process frozen behind it is dropped
    as fast and a stranger is refused by it as by a peer."""
    import zenoh

    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r}: expected {', '.join(MODES)}")
    for ep in (*listen, *connect):
        check_endpoint(ep)
    if mode == "client" and not connect:
        raise ValueError("zenoh client mode: give the router's endpoint to connect to")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    c.insert_json5("scouting/gossip/enabled", "true")
    c.insert_json5("transport/link/tx/lease", json.dumps(LEASE_MS))
    c.insert_json5("transport/link/tx/keep_alive", json.dumps(KEEP_ALIVES_PER_LEASE))
    if mode == "router":  # microseconds
        c.insert_json5(
            "transport/link/tx/queue/congestion_control/block/wait_before_close",
            json.dumps(ROUTER_BLOCK_CLOSE_MS * 1000),
        )
    if auth is not None:
        # zenoh reports a bad dictionary only when the session opens, and less clearly
        _credential_lines(Path(auth.dictionary_file), "zenoh dictionary_file")
        for k, v in auth.json5().items():
            c.insert_json5(k, v)
    for k, v in (extra_json5 or {}).items():
        c.insert_json5(k, v)
    return c


def zenoh_error_text(exc: BaseException) -> str:
    """A zenoh error on one line without the Rust source locations it carries (``... at
    /root/.cargo/.../tcp.rs:61.``)."""
    text = re.sub(r"\s+at\s+\S+\.rs:\d+\.?", "", str(exc))
    text = re.sub(r"\s+", " ", text).strip().rstrip(".")
    # zenoh wraps the cause in [...]: drop brackets left unbalanced by the cut
    if text.count("[") != text.count("]"):
        text = text.replace("[", "").replace("]", "")
    return text


def open_session(
    listen: Sequence[str] = (),
    connect: Sequence[str] = (),
    mode: str = "peer",
    auth: ZenohAuth | None = None,
):
    """``zenoh.open`` of :func:`session_config`. Raises ``ValueError`` with zenoh's reason on
    one line when the session cannot open (an endpoint zenoh cannot parse or resolve, a listen
    port in use, no router at a client's endpoint)."""
    import zenoh

    config = session_config(listen, connect, mode, auth=auth)
    try:
        return zenoh.open(config)
    except zenoh.ZError as exc:
        where = ", ".join(
            part
            for part in (
                f"listen {' '.join(listen)}" if listen else "",
                f"connect {' '.join(connect)}" if connect else "",
            )
            if part
        )
        raise ValueError(
            f"zenoh {mode} session ({where or 'no endpoints'}): {zenoh_error_text(exc)}"
        ) from None
