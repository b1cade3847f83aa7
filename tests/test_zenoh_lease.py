"""A frozen process is seen lost within the lease (issue 14, point 5).

Real zenoh peer sessions in two processes on loopback (explicit tcp endpoints, multicast
scouting off): a child process holds a liveliness token, as a ground-station node does; it is
frozen with SIGSTOP (alive, its TCP socket open, nothing sent), and this process must see the
token deleted within 1.5 s wall - with zenoh's default 10 s lease it would take about 10 s.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sitl.launch import free_tcp_port
from tiltswarm.zenoh_util import KEEP_ALIVES_PER_LEASE, LEASE_MS, open_session

ROOT = Path(__file__).resolve().parents[1]
KEY = "tiltswarm/agent/7/alive"
#: the frozen node's token must be gone within this [s] of the SIGSTOP
DEADLINE_S = 1.5

HOLDER = r"""
import sys, time
from tiltswarm.zenoh_util import open_session
session = open_session(connect=[sys.argv[1]])
token = session.liveliness().declare_token(sys.argv[2])
print("ready", flush=True)
while True:
    time.sleep(3600)
"""


class _Tokens:
    """Liveliness samples on ``KEY`` as (alive, arrival time), waited on with deadlines."""

    def __init__(self, session) -> None:
        import zenoh

        self._put = zenoh.SampleKind.PUT
        self.cond = threading.Condition()
        self.samples: list[tuple[bool, float]] = []
        self.sub = session.liveliness().declare_subscriber(KEY, self._on, history=True)

    def _on(self, sample) -> None:
        with self.cond:
            self.samples.append((sample.kind == self._put, time.monotonic()))
            self.cond.notify_all()

    def wait(self, alive: bool, timeout_s: float) -> float | None:
        """Arrival time of the first sample with this ``alive``, or None after ``timeout_s``."""

        def first() -> float | None:
            return next((t for a, t in self.samples if a == alive), None)

        with self.cond:
            self.cond.wait_for(lambda: first() is not None, timeout_s)
            return first()


def test_lease_is_short_and_inside_the_deadline():
    assert LEASE_MS <= 1000 and KEEP_ALIVES_PER_LEASE >= 3
    assert LEASE_MS / 1e3 < DEADLINE_S


def test_a_frozen_process_loses_its_liveliness_token_within_the_deadline():
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(listen=[ep])
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])
    )
    holder = subprocess.Popen(
        [sys.executable, "-c", HOLDER, ep, KEY],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        tokens = _Tokens(session)
        assert tokens.wait(True, 20.0) is not None, "the holder's token never appeared"
        # alive and running, the token stays through more than one lease of keep-alives only
        assert tokens.wait(False, 1.5 * LEASE_MS / 1e3) is None, "a live token was dropped"
        assert holder.poll() is None
        t_stop = time.monotonic()
        os.kill(holder.pid, signal.SIGSTOP)
        t_gone = tokens.wait(False, DEADLINE_S)
        assert t_gone is not None, (
            f"the frozen process's token was still there {DEADLINE_S} s after SIGSTOP"
        )
        latency_s = t_gone - t_stop
        print(f"frozen process: token deleted {latency_s:.3f} s after SIGSTOP")
        assert holder.poll() is None  # it was frozen, not dead: the lease did it
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.kill(holder.pid, signal.SIGCONT)
            holder.kill()
        holder.wait(10)
        with contextlib.suppress(Exception):
            session.close()


@pytest.mark.parametrize("mode", ["peer", "client", "router"])
def test_every_mode_announces_the_lease(mode):
    from tiltswarm.zenoh_util import session_config

    c = session_config(connect=["tcp/127.0.0.1:7447"], mode=mode)

    def get(key: str):
        return json.loads(c.get_json(key))

    assert get("transport/link/tx/lease") == LEASE_MS
    assert get("transport/link/tx/keep_alive") == KEEP_ALIVES_PER_LEASE
    assert get("mode") == mode
    assert get("scouting/multicast/enabled") is False
