"""Interop: MAVProxy, a standard ground-control station, flies a tiltswarm SITL vehicle."""

import queue
import re
import shutil
import subprocess
import threading
import time

import pytest

from ground_station.runtime.vehicle_link import VehicleLink
from tests.sitl_helpers import Sitl

pytestmark = pytest.mark.slow

MAVPROXY = shutil.which("mavproxy.py")


class Console:
    """MAVProxy's console: lines out, commands in; wait for a line with a deadline."""

    def __init__(self, args, cwd):
        self.proc = subprocess.Popen(
            args,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=cwd,
            bufsize=1,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self._q.put(line.rstrip())

    def expect(self, pattern: str, timeout_s: float = 20.0) -> str:
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout_s
        for line in self.lines:
            if rx.search(line):
                return line
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"MAVProxy never printed {pattern!r}; last: {self.lines[-8:]}")
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                continue
            self.lines.append(line)
            if rx.search(line):
                return line

    def send(self, command: str) -> None:
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def close(self):
        if self.proc.poll() is None:
            try:
                self.send("exit")
                self.proc.wait(10)
            except (BrokenPipeError, subprocess.TimeoutExpired):
                self.proc.kill()


@pytest.mark.skipif(
    MAVPROXY is None, reason="MAVProxy is part of the test extra: pip install -e '.[test]'"
)
def test_mavproxy_arms_takes_off_and_lands(tmp_path):
    s = Sitl(tmp_path, clock="realtime")
    s.gcs.close()
    observer = VehicleLink(f"udpout:127.0.0.1:{s.port}", 1, sysid=250)
    con = Console(
        [
            MAVPROXY,
            f"--master=udpout:127.0.0.1:{s.port}",
            "--mav20",
            "--default-modules=cmdlong,arm,mode,link,param",
            f"--state-basedir={tmp_path}",
        ],
        cwd=tmp_path,
    )
    try:
        con.expect(r"Detected vehicle 1:1")
        con.expect(r"Received \d+ parameters", 30)
        observer.wait_for("estimate", lambda st: "LOCAL_POSITION_NED" in st.latest)
        con.send("arm throttle")
        con.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
        observer.wait_for("armed", lambda st: observer.armed, 10)
        con.send("takeoff 2")
        con.expect(r"NAV_TAKEOFF: ACCEPTED")
        observer.wait_for("at 2 m", lambda st: st.latest["LOCAL_POSITION_NED"].z < -1.95, 30)
        con.expect(r"takeoff complete", 15)
        con.send("long NAV_LAND")
        con.expect(r"NAV_LAND: ACCEPTED")
        observer.wait_for("landed", lambda st: not observer.armed, 40)
        con.expect(r"disarmed: landed")
        assert observer.state.latest["LOCAL_POSITION_NED"].z > -0.05
    finally:
        con.close()
        observer.close()
        s.stop()
