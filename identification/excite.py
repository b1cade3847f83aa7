"""The excitation plan of an identification flight: what each channel's setpoint does, when.

Pure: consumes the plan's settings and a time since the excitation began, publishes the six
setpoint offsets (:meth:`ExcitationPlan.offsets`). Flying it is the ground station's job
(:mod:`ground_station.runtime.excite`, ``tiltswarm excite``); fitting its log is
:mod:`identification.from_log`'s.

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
from dataclasses import dataclass

import numpy as np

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
            bits = mls(self.prbs_order)
            step = int(tau // (self.period_s / 8)) % bits.size
            out[k] = a * bits[step]
        return out


@functools.lru_cache(maxsize=8)
def mls(order: int) -> np.ndarray:
    """A maximum-length sequence of +-1 of length 2^order - 1 (scipy's max_len_seq)."""
    from scipy.signal import max_len_seq

    return 2.0 * max_len_seq(order)[0].astype(float) - 1.0


def amplitude_from_text(text: str) -> tuple[float, ...]:
    """``0.1`` (all six) or six comma-separated amplitudes."""
    vals = [float(v) for v in text.split(",")]
    if len(vals) == 1:
        vals = vals * 6
    if len(vals) != 6 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"--amplitude {text!r}: one or six positive numbers")
    return tuple(vals)
