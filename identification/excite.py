"""``tiltswarm excite``: fly an identification flight and leave its MCAP log.

Consumes: a vehicle's MAVLink telemetry (its simulation time paces the schedule).
Publishes: arm, takeoff, OFFBOARD 6-DOF setpoints, land.

The flight: take off to ``hover_m``, hold, then excite the six closed-loop channels one after
the other about the hover point - a square wave (the paper's choice) or a PRBS (a
maximum-length sequence of register length ``prbs_order``, one bit every ``period / 8``) of
``amplitude`` for ``periods`` periods, with a quiet gap between channels - then land. The
amplitudes are small on purpose: a position step of 2 x 0.1 m stays well inside the sliding
law's near-linear range (errors under k / lambda^2 = 0.5 m).
"""

from __future__ import annotations

import functools
import math
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground_station.vehicle_link import VehicleLink

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
DEFAULT_AMPLITUDE = {"x": 0.1, "y": 0.1, "z": 0.1, "phi": 0.05, "theta": 0.05, "psi": 0.1}


@dataclass(frozen=True)
class ExcitationPlan:
    hover_m: float = 2.0
    period_s: float = 8.0
    periods: int = 3
    gap_s: float = 6.0
    signal: str = "square"  # or "prbs"
    amplitude: tuple[float, ...] = tuple(DEFAULT_AMPLITUDE[c] for c in CHANNELS)
    prbs_order: int = 5  # shift-register length of the maximum-length sequence

    @property
    def per_channel_s(self) -> float:
        return self.period_s * self.periods + self.gap_s

    @property
    def duration_s(self) -> float:
        return 6 * self.per_channel_s + self.gap_s

    def offsets(self, t_s: float) -> np.ndarray:
        """The six setpoint offsets at time ``t_s`` after the excitation began."""
        out = np.zeros(6)
        if t_s < self.gap_s:
            return out
        k, tau = divmod(t_s - self.gap_s, self.per_channel_s)
        k = int(k)
        if k >= 6 or tau >= self.period_s * self.periods:
            return out
        a = self.amplitude[k]
        if self.signal == "square":
            out[k] = a if (tau % self.period_s) < self.period_s / 2 else -a
        else:  # PRBS: a maximum-length sequence, one bit every period / 8
            bits = _mls(self.prbs_order)
            step = int(tau // (self.period_s / 8)) % bits.size
            out[k] = a * bits[step]
        return out


@functools.lru_cache(maxsize=8)
def _mls(order: int) -> np.ndarray:
    """A maximum-length sequence of +-1 of length 2^order - 1 (scipy's max_len_seq)."""
    from scipy.signal import max_len_seq

    return 2.0 * max_len_seq(order)[0].astype(float) - 1.0


def fly(link: VehicleLink, plan: ExcitationPlan, progress=print) -> None:
    """Fly the plan with a vehicle on ``link`` (blocking; raises TimeoutError on trouble)."""
    if plan.signal == "prbs":
        _mls(plan.prbs_order)  # before take-off: scipy's import would stall the link in flight
    link.wait_message("HEARTBEAT", timeout_s=30)
    link.wait_for("estimate", lambda st: "LOCAL_POSITION_NED" in st.latest, 30)
    if not link.arm().accepted:
        raise RuntimeError(f"arming refused: {link.state.texts[-2:]}")
    if not link.takeoff(plan.hover_m).accepted:
        raise RuntimeError(f"takeoff refused: {link.state.texts[-2:]}")
    link.wait_for(
        "hover",
        lambda st: (
            st.latest["HEARTBEAT"].custom_mode == 2
            and abs(st.latest["LOCAL_POSITION_NED"].z + plan.hover_m) < 0.01
        ),
        120,
    )
    p = link.state.latest["LOCAL_POSITION_NED"]
    att = link.state.latest.get("ATTITUDE")
    base = np.array([p.x, p.y, -plan.hover_m, 0.0, 0.0, att.yaw if att else 0.0])
    t0_ms = p.time_boot_ms

    def send(offs: np.ndarray) -> None:
        sp = base + offs
        link.setpoint(sp[0], sp[1], sp[2], sp[3], sp[4], sp[5])

    for _ in range(5):
        send(np.zeros(6))
        link.wait_message("LOCAL_POSITION_NED")
    if not link.set_mode(3).accepted:  # OFFBOARD
        raise RuntimeError(f"OFFBOARD refused: {link.state.texts[-2:]}")
    last_report = -1
    while True:
        m = link.wait_message("LOCAL_POSITION_NED", timeout_s=10)
        t = (m.time_boot_ms - t0_ms) / 1000.0
        if t >= plan.duration_s:
            break
        send(plan.offsets(t))
        k = int(max(0.0, t - plan.gap_s) // plan.per_channel_s)
        if k != last_report and k < 6:
            progress(f"exciting {CHANNELS[k]} ({k + 1}/6), t = {t:.0f} s of {plan.duration_s:.0f}")
            last_report = k
    if not link.land().accepted:
        raise RuntimeError("land refused")
    link.wait_for("landed", lambda st: not link.armed, 120)
    progress("landed")


def start_sitl(sysid: int, port: int, log_dir: Path, clock: str, seed: int) -> subprocess.Popen:
    """Start a ``tiltswarm sitl`` for the flight (``tiltswarm excite --start-sitl``)."""
    from sitl.launch import sitl_argv

    return subprocess.Popen(
        sitl_argv(sysid, port, clock, log_dir, ("--seed", str(seed))), stdout=subprocess.DEVNULL
    )


def amplitude_from_text(text: str) -> tuple[float, ...]:
    """``0.1`` (all six) or six comma-separated amplitudes."""
    vals = [float(v) for v in text.split(",")]
    if len(vals) == 1:
        vals = vals * 6
    if len(vals) != 6 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"--amplitude {text!r}: one or six positive numbers")
    return tuple(vals)
