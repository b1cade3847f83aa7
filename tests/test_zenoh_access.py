"""Zenoh access limited to the swarm: user/password authentication (``--zenoh-auth``).

Real zenoh peer sessions on loopback (explicit tcp endpoints, no multicast scouting): peers
with the swarm's credentials exchange agent outputs; a stranger without credentials or with a
wrong password is refused the link, so it neither hears the swarm nor injects into it.
"""

from __future__ import annotations

import contextlib
import subprocess
import threading
import time

import pytest

from sitl.launch import free_tcp_port
from tests.sitl_helpers import tiltswarm_cmd, wait_until
from tiltswarm.swarm_keys import AgentOutput, output_key
from tiltswarm.zenoh_util import (
    AUTH_ENV,
    ZenohAuth,
    load_zenoh_auth,
    open_session,
    session_config,
    zenoh_auth_from,
)

SWARM = "tiltswarm"
PASSWORD = "s3cret-of-the-swarm"
#: how long the negative checks publish and listen
WINDOW_S = 2.0


def _output(agent: int, step: int) -> AgentOutput:
    y, h = (1.0, 2.0, -3.0, 0.0, 0.0, 0.5), (0.5, 0.0, 0.0, 0.0, 0.0, 0.0)
    return AgentOutput(agent, 0.1 * step, y, h, step)


class _Inbox:
    """Decoded agent outputs received by one session on ``S/agent/*/output``."""

    def __init__(self, session) -> None:
        self.lock = threading.Lock()
        self.got: list[AgentOutput] = []
        self.sub = session.declare_subscriber(f"{SWARM}/agent/*/output", self._on)

    def _on(self, sample) -> None:
        out = AgentOutput.decode(sample.payload.to_bytes())
        with self.lock:
            self.got.append(out)

    def from_agent(self, agent: int) -> list[AgentOutput]:
        with self.lock:
            return [o for o in self.got if o.agent == agent]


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


def _peers(session) -> set[str]:
    return {str(z) for z in session.info.peers_zid()}


def _swarm_auth(tmp_path, form: str) -> ZenohAuth:
    users = tmp_path / "swarm-users"
    users.write_text(f"swarm:{PASSWORD}\ngcs:another-one\n")
    if form == "lines":
        return load_zenoh_auth(users)
    toml = tmp_path / "gcs.toml"
    toml.write_text(f'user = "gcs"\npassword = "another-one"\ndictionary_file = "{users.name}"\n')
    return load_zenoh_auth(toml)


# --------------------------------------------------------------------------- (a) the swarm
@pytest.mark.parametrize("form", ["lines", "toml"])
def test_peers_with_the_credentials_exchange_agent_outputs(tmp_path, sessions, form):
    auth = _swarm_auth(tmp_path, form)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = sessions(listen=[ep], auth=auth)
    b = sessions(connect=[ep], auth=auth)
    wait_until("the two authorized peers link", lambda: _peers(a) and _peers(b))
    assert _peers(a) == {str(b.info.zid())} and _peers(b) == {str(a.info.zid())}
    inbox = _Inbox(b)
    pub = a.declare_publisher(output_key(SWARM, 1))
    sent = _output(1, 7)
    deadline = time.monotonic() + 10
    while not inbox.from_agent(1):
        assert time.monotonic() < deadline, "no agent output crossed the authenticated link"
        pub.put(sent.encode())
        time.sleep(0.05)
    assert inbox.from_agent(1)[0] == sent


# --------------------------------------------------------------------------- (b) strangers
def _stranger_auth(tmp_path, kind: str) -> ZenohAuth | None:
    if kind == "no credentials":
        return None
    f = tmp_path / "stranger-users"
    f.write_text("swarm:guessed\n" if kind == "wrong password" else f"mallory:{PASSWORD}\n")
    return load_zenoh_auth(f)


@pytest.mark.parametrize("kind", ["no credentials", "wrong password", "unknown user"])
def test_a_stranger_neither_hears_nor_injects(tmp_path, sessions, kind):
    auth = _swarm_auth(tmp_path, "lines")
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    a = sessions(listen=[ep], auth=auth)  # the listening swarm peer (e.g. tiltswarm up)
    b = sessions(connect=[ep], auth=auth)  # an authorized swarm peer (e.g. tiltswarm gs)
    stranger = sessions(connect=[ep], auth=_stranger_auth(tmp_path, kind))
    wait_until("the authorized peers link", lambda: _peers(a) and _peers(b))
    inbox_a, inbox_b, inbox_s = _Inbox(a), _Inbox(b), _Inbox(stranger)
    pub_a = a.declare_publisher(output_key(SWARM, 1))  # the swarm's agent 1
    pub_b = b.declare_publisher(output_key(SWARM, 2))  # the swarm's agent 2
    pub_s = stranger.declare_publisher(output_key(SWARM, 9))  # an injected agent 9
    # the same window for the positive controls and the negative checks: publish all the time
    step, end = 0, time.monotonic() + WINDOW_S
    while time.monotonic() < end:
        pub_a.put(_output(1, step).encode())
        pub_b.put(_output(2, step).encode())
        pub_s.put(_output(9, step).encode())
        step += 1
        time.sleep(0.02)
    # positive controls: delivery between the authorized peers worked in this window, both ways
    wait_until("b hears the swarm's agent 1", lambda: inbox_b.from_agent(1), timeout_s=5)
    wait_until("a hears the swarm's agent 2", lambda: inbox_a.from_agent(2), timeout_s=5)
    # the stranger's own publisher and subscriber work (zenoh delivers locally) ...
    wait_until("the stranger hears itself", lambda: inbox_s.from_agent(9), timeout_s=5)
    # ... but it heard nothing of the swarm, and nothing it published reached the swarm
    heard = {o.agent for o in inbox_s.got}
    assert heard == {9}, f"the stranger ({kind}) received outputs of agents {heard - {9}}"
    assert inbox_a.from_agent(9) == [] and inbox_b.from_agent(9) == [], "an output was injected"
    # the rejection is visible in the sessions' peer lists
    stranger_zid = str(stranger.info.zid())
    assert _peers(stranger) == set() and not list(stranger.info.routers_zid())
    assert stranger_zid not in _peers(a) | _peers(b)
    assert _peers(a) == {str(b.info.zid())}


def test_a_swarm_peer_does_not_link_to_a_stranger_that_listens(tmp_path, sessions):
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    stranger = sessions(listen=[ep])
    swarm = sessions(connect=[ep], auth=_swarm_auth(tmp_path, "lines"))
    inbox, inbox_s = _Inbox(swarm), _Inbox(stranger)
    pub = stranger.declare_publisher(output_key(SWARM, 9))
    end = time.monotonic() + WINDOW_S
    while time.monotonic() < end:
        pub.put(_output(9, 0).encode())
        time.sleep(0.02)
    wait_until("the stranger hears itself", lambda: inbox_s.from_agent(9), timeout_s=5)
    assert inbox.got == [] and _peers(swarm) == set() and _peers(stranger) == set()


# --------------------------------------------------------------------------- (c) bad files
@pytest.mark.parametrize(
    ("name", "text", "needle"),
    [
        ("users", "", "no USER:PASSWORD line"),
        ("users", "swarm:ok\nhunter2\n", "line 2: expected USER:PASSWORD"),
        ("users", "# the swarm\nswarm:ok\n", "line 1: expected USER:PASSWORD"),
        ("users", ":hunter2\n", "line 1: expected USER:PASSWORD"),
        ("users", "swarm:\n", "line 1: expected USER:PASSWORD"),
        ("a.toml", 'user = "swarm"\npassword = "hunter2"\n', "dictionary_file must be"),
        ("a.toml", 'user = "swarm"\ndictionary_file = "u"\n', "password must be"),
        ("a.toml", 'user = "s"\npassword = "hunter2"\ndictionary_file = "u"\nx = 1\n', "'x'"),
        ("a.toml", 'user = "swarm"\npassword = hunter2\n', "not valid TOML"),
        ("a.toml", 'user = "a:b"\npassword = "hunter2"\ndictionary_file = "u"\n', "':'"),
        ("a.toml", 'user = "s"\npassword = "hunter2"\ndictionary_file = "gone"\n', "no such file"),
    ],
)
def test_a_bad_auth_file_is_a_clear_error(tmp_path, name, text, needle):
    (tmp_path / "u").write_text("swarm:ok\n")
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(ValueError) as err:
        load_zenoh_auth(p)
    msg = str(err.value)
    assert needle in msg and str(p) in msg, msg
    assert "hunter2" not in msg  # never the password


def test_missing_auth_file_environment_and_no_password_in_repr(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match="no such file"):
        load_zenoh_auth(tmp_path / "nonexistent")
    with pytest.raises(ValueError, match="is a directory"):
        load_zenoh_auth(tmp_path)
    users = tmp_path / "users"
    users.write_text(f"swarm:{PASSWORD}\n")
    monkeypatch.delenv(AUTH_ENV, raising=False)
    assert zenoh_auth_from(None) is None  # the default: no authentication
    monkeypatch.setenv(AUTH_ENV, str(users))
    auth = zenoh_auth_from(None)
    assert (auth.user, auth.password, auth.dictionary_file) == ("swarm", PASSWORD, users.resolve())
    assert PASSWORD not in repr(auth)
    users.unlink()  # gone between loading and opening: session_config says so
    with pytest.raises(ValueError, match=r"dictionary_file .* no such file"):
        session_config(auth=auth)


# --------------------------------------------------------------------------- command line
@pytest.mark.parametrize(
    "argv",
    [
        ["gs", "--zenoh-auth", "/nonexistent"],
        ["up", "--zenoh-auth", "/nonexistent"],
    ],
    ids=["gs", "up"],
)
def test_cli_refuses_a_missing_auth_file(tmp_path, argv):
    if argv[0] == "up":
        argv = [*argv, "--log", str(tmp_path / "logs")]
    r = subprocess.run([*tiltswarm_cmd(), *argv], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert r.stderr.strip().splitlines() == [
        "tiltswarm: error: --zenoh-auth '/nonexistent': no such file"
    ]
    assert not (tmp_path / "logs").exists()  # refused before anything started
