"""Start real ``tiltswarm sitl`` processes on loopback and talk to them as a GCS would."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import time
from pathlib import Path

from ground_station.runtime.vehicle_link import VehicleLink
from sitl.launch import free_tcp_port, free_udp_port, sitl_argv, tiltswarm_argv

__all__ = ["Sitl", "free_tcp_port", "free_udp_port", "tiltswarm_cmd", "wait_until"]


tiltswarm_cmd = tiltswarm_argv


class Sitl:
    """One ``tiltswarm sitl`` child process with a GCS link to it."""

    def __init__(
        self,
        tmp: Path,
        sysid: int = 1,
        clock: str = "speedup:5",
        extra=(),
        signing_key: bytes | None = None,
        log: bool = True,
    ) -> None:
        self.port = free_udp_port()
        self.sysid = sysid
        self.log_dir = tmp / f"logs{sysid}-{self.port}"
        args = sitl_argv(sysid, self.port, clock, self.log_dir if log else None, extra)
        if signing_key is not None:
            args += ["--signing-key", signing_key.hex()]
        self.stderr_path = tmp / f"sitl{sysid}-{self.port}.stderr"
        self._stderr = open(self.stderr_path, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            args, stdout=subprocess.DEVNULL, stderr=self._stderr, start_new_session=True
        )
        self.gcs = VehicleLink(f"udpout:127.0.0.1:{self.port}", sysid)

    @property
    def log_path(self) -> Path:
        return self.log_dir / f"vehicle{self.sysid}.mcap"

    def wait_heartbeat(self, timeout_s: float = 10.0):
        return self.gcs.wait_message("HEARTBEAT", timeout_s=timeout_s)

    def stderr(self) -> str:
        if not self._stderr.closed:
            self._stderr.flush()
        return self.stderr_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.kill()
        self.gcs.close()
        self._stderr.close()
        return self.proc.returncode

    def kill(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def fly_to_hover(self, altitude_m: float = 2.0, timeout_s: float = 30.0) -> None:
        """Arm, take off and wait until hovering at ``altitude_m``."""
        g = self.gcs
        self.wait_heartbeat()
        g.wait_for("estimate before arming", lambda st: "LOCAL_POSITION_NED" in st.latest)
        ack = g.arm()
        assert ack.accepted, f"arm refused: {g.state.texts[-3:]}"
        ack = g.takeoff(altitude_m)
        assert ack.accepted, f"takeoff refused: {g.state.texts[-3:]}"
        g.wait_for(
            f"hover at {altitude_m} m",
            lambda st: (
                st.latest.get("HEARTBEAT") is not None
                and st.latest["HEARTBEAT"].custom_mode == 2  # HOLD after takeoff
                and abs(-st.latest["LOCAL_POSITION_NED"].z - altitude_m) < 0.01  # settled
            ),
            timeout_s,
        )


def wait_until(what: str, pred, timeout_s: float = 10.0, period_s: float = 0.02):
    deadline = time.monotonic() + timeout_s
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise TimeoutError(what)
        time.sleep(period_s)
