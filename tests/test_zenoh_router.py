"""``tiltswarm router``: the multi-host recipe on one machine (issue 14, point 3).

Two routers started with ``tiltswarm router`` on free ``tcp/127.0.0.1`` ports, B connecting to
A, as two hosts' routers would be; client sessions attached to one router each (multicast
scouting off). A sample published through A reaches a subscriber behind B; a liveliness token
declared by a process behind A is seen behind B and goes when that process is killed. With
``--zenoh-auth`` a client without the credentials is refused, as a stranger is refused by a
peer (tests/test_zenoh_access.py). Bad input: one line, exit 2.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl.launch import free_tcp_port
from tests.sitl_helpers import tiltswarm_cmd, wait_until
from tiltswarm.zenoh_util import load_zenoh_auth, open_session

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
KEY = "tiltswarm/agent/3/output"
TOKEN = "tiltswarm/agent/3/alive"
PASSWORD = "s3cret-of-the-swarm"
#: how long the negative check publishes and listens
WINDOW_S = 2.0

HOLDER = r"""
import sys, time
from tiltswarm.zenoh_util import load_zenoh_auth, open_session
auth = load_zenoh_auth(sys.argv[3]) if len(sys.argv) > 3 else None
session = open_session(connect=[sys.argv[1]], mode="client", auth=auth)
token = session.liveliness().declare_token(sys.argv[2])
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


class Router:
    """A ``tiltswarm router`` process; ``line`` is what it printed when up."""

    def __init__(self, tmp: Path, name: str, *args: str) -> None:
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.err = tmp / f"router-{name}.err"
        self.proc = subprocess.Popen(
            [*tiltswarm_cmd(), "router", "--listen", self.endpoint, *args],
            stdout=subprocess.PIPE,
            stderr=self.err.open("w"),
            text=True,
            env=ENV,
        )
        self.line = self.proc.stdout.readline().strip()  # the router says it is up
        assert self.line.startswith("tiltswarm router "), (self.line, self.err.read_text())
        assert self.endpoint in self.line, self.line

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        return self.proc.wait(10)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


@pytest.fixture
def routers(tmp_path):
    started: list[Router] = []

    def start(name: str, *args: str) -> Router:
        r = Router(tmp_path, name, *args)
        started.append(r)
        return r

    yield start
    for r in started:
        r.kill()


@pytest.fixture
def sessions():
    opened = []

    def open_(*args, **kw):
        s = open_session(*args, **kw)
        opened.append(s)
        return s

    yield open_
    for s in reversed(opened):
        with contextlib.suppress(Exception):
            s.close()


class _Inbox:
    def __init__(self, session, key: str) -> None:
        self.lock = threading.Lock()
        self.got: list[bytes] = []
        self.sub = session.declare_subscriber(key, self._on)

    def _on(self, sample) -> None:
        with self.lock:
            self.got.append(sample.payload.to_bytes())


class _Tokens:
    def __init__(self, session, key: str) -> None:
        import zenoh

        self.put = zenoh.SampleKind.PUT
        self.lock = threading.Lock()
        self.samples: list[bool] = []
        self.sub = session.liveliness().declare_subscriber(key, self._on, history=True)

    def _on(self, sample) -> None:
        with self.lock:
            self.samples.append(sample.kind == self.put)

    def seen(self, alive: bool) -> bool:
        with self.lock:
            return alive in self.samples


def _publish_until(pub, inbox: _Inbox, payload: bytes, what: str, timeout_s: float = 10.0):
    deadline = time.monotonic() + timeout_s
    while True:
        with inbox.lock:
            if payload in inbox.got:
                return
        assert time.monotonic() < deadline, what
        pub.put(payload)
        time.sleep(0.05)


def _holder(endpoint: str, *auth: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", HOLDER, endpoint, TOKEN, *auth],
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def _users(tmp_path: Path) -> Path:
    users = tmp_path / "swarm-users"
    users.write_text(f"swarm:{PASSWORD}\n")
    return users


# --------------------------------------------------------------------------- two hosts
def test_two_routers_carry_samples_and_liveliness_between_their_clients(
    tmp_path, routers, sessions
):
    a = routers("a")
    b = routers("b", "--connect", a.endpoint)
    assert f"connecting to {a.endpoint}" in b.line and "lease 0.8 s" in b.line
    behind_a = sessions(connect=[a.endpoint], mode="client")
    behind_b = sessions(connect=[b.endpoint], mode="client")
    # each client is attached to its own router only
    assert len(list(behind_a.info.routers_zid())) == 1
    assert list(behind_a.info.routers_zid()) != list(behind_b.info.routers_zid())
    inbox = _Inbox(behind_b, KEY)
    _publish_until(
        behind_a.declare_publisher(KEY), inbox, b"through A and B", "no sample crossed A -> B"
    )
    # a liveliness token declared behind A (by another process) is seen behind B ...
    tokens = _Tokens(behind_b, TOKEN)
    holder = _holder(a.endpoint)
    try:
        assert holder.stdout.readline().strip() == "ready", holder.stderr.read()
        wait_until("the token behind A is seen behind B", lambda: tokens.seen(True), 10)
        assert not tokens.seen(False)
        holder.kill()  # ... and goes when its process dies
        holder.wait(10)
        wait_until("the killed holder's token goes behind B", lambda: tokens.seen(False), 5)
    finally:
        if holder.poll() is None:
            holder.kill()
        holder.wait(10)
    # the routers stop cleanly on SIGTERM / SIGINT
    b.proc.send_signal(signal.SIGINT)
    assert b.proc.wait(10) == 0
    assert a.stop() == 0
    assert a.err.read_text() == "" and b.err.read_text() == ""


# --------------------------------------------------------------------------- authentication
@pytest.mark.slow  # two routers and a refused client a case: about 4 s each
@pytest.mark.parametrize("kind", ["no credentials", "wrong password"])
def test_a_router_with_auth_refuses_a_client_without_the_credentials(
    tmp_path, routers, sessions, kind
):
    users = _users(tmp_path)
    a = routers("a", "--zenoh-auth", str(users))
    b = routers("b", "--connect", a.endpoint, "--zenoh-auth", str(users))
    assert "zenoh auth user 'swarm'" in a.line
    auth = load_zenoh_auth(users)
    member = sessions(connect=[a.endpoint], mode="client", auth=auth)
    member_b = sessions(connect=[b.endpoint], mode="client", auth=auth)
    # the routers linked to each other with the credentials: delivery works, A -> B
    inbox_b = _Inbox(member_b, KEY)
    _publish_until(member.declare_publisher(KEY), inbox_b, b"member", "authorized A -> B failed")
    if kind == "no credentials":
        stranger_auth = None
    else:
        wrong = tmp_path / "stranger"
        wrong.write_text("swarm:guessed\n")
        stranger_auth = load_zenoh_auth(wrong)
    # a client needs its router at open: refused, it cannot open at all
    with pytest.raises(ValueError, match="zenoh client session"):
        open_session(connect=[a.endpoint], mode="client", auth=stranger_auth)
    # a peer-mode stranger connecting to the router opens, but is refused the link
    stranger = sessions(connect=[a.endpoint], auth=stranger_auth)
    inbox_s = _Inbox(stranger, KEY)
    pub_s = stranger.declare_publisher(KEY)
    pub_m = member.declare_publisher(KEY)
    end = time.monotonic() + WINDOW_S
    while time.monotonic() < end:
        pub_s.put(b"injected")
        pub_m.put(b"swarm")
        time.sleep(0.02)
    wait_until("the member behind B hears the swarm", lambda: b"swarm" in inbox_b.got, 5)
    wait_until("the stranger hears itself", lambda: b"injected" in inbox_s.got, 5)
    assert b"swarm" not in inbox_s.got, "the stranger heard the swarm"
    assert b"injected" not in inbox_b.got, "the stranger injected through the router"
    assert not list(stranger.info.routers_zid()) and not list(stranger.info.peers_zid())


# --------------------------------------------------------------------------- bad input
def test_bad_router_input_is_one_line_and_exit_2(tmp_path):
    busy = free_tcp_port()
    holder = open_session(listen=[f"tcp/127.0.0.1:{busy}"])
    try:
        cases = [
            (["--listen", "nonsense"], "expected PROTO/ADDRESS"),
            (["--listen", "tcp/127.0.0.1:notaport"], "expected tcp/HOST:PORT"),
            (["--listen", "foo/bar"], "foo"),
            (["--listen", f"tcp/127.0.0.1:{busy}"], "Address already in use"),
            (["--connect", "tcp/127.0.0.1", "--listen", "tcp/127.0.0.1:0"], "tcp/HOST:PORT"),
            (["--zenoh-auth", str(tmp_path / "nonexistent")], "no such file"),
        ]
        for args, needle in cases:
            r = subprocess.run(
                [*tiltswarm_cmd(), "router", *args],
                capture_output=True,
                text=True,
                timeout=30,
                env=ENV,
            )
            lines = r.stderr.strip().splitlines()
            assert r.returncode == 2, (args, r.returncode, r.stderr)
            assert len(lines) == 1 and lines[0].startswith("tiltswarm: error: "), (args, lines)
            assert needle in lines[0], (args, lines)
            assert r.stdout == "", (args, r.stdout)
    finally:
        holder.close()
