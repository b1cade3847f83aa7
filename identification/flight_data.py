"""Identification data from a vehicle's MCAP flight log.

Consumes: ``/vehicle/setpoint`` (the 6-DOF setpoint the inner loop tracked: the input u of
each channel, with the flight ``mode``) and ``/vehicle/output`` (the measured 6-DOF output:
y), as written by ``tiltswarm sitl`` (:data:`tiltswarm.flightlog.VEHICLE_TOPICS`).
Publishes: per channel a :class:`ChannelRecord` - the uniformly sampled window, inside the
longest OFFBOARD stretch of the flight, from ``LEAD_IN_S`` before the channel's setpoint
first moves to ``TAIL_S`` after its last move - for every channel that stretch *excites*
(:func:`excitation`); the others are reported with their figures (``FlightData.not_excited``).

Any flight of a vehicle will do, not only an excitation flight (one channel after the other
after a quiet lead-in): in a formation flight every channel moves at once from the first
sample, and the identification estimates the initial state (``identification.identify``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from identification.subspace import IdentificationError
from tiltswarm.flightlog import FlightLog, read_flight_log

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
FIELDS = ("x_m", "y_m", "z_m", "roll_rad", "pitch_rad", "yaw_rad")
LEAD_IN_S = 3.0
TAIL_S = 4.0
MIN_SAMPLES = 100
#: the input must move this much more than the output's noise to excite a channel
MIN_EXCITATION_RATIO = 3.0
SMOOTHING_S = 1.0  # the setpoint's movement is judged after a moving average over this


@dataclass(frozen=True)
class Excitation:
    """How much a channel's setpoint moves, against the noise of its output.

    ``input_movement``: the standard deviation of the setpoint after a ``SMOOTHING_S``
    moving average (jitter faster than the closed loop averages out); ``output_noise``: the
    output's white-noise level, from its second differences (robust: median absolute
    deviation); ``ratio`` of the two; ``excited`` when it reaches ``MIN_EXCITATION_RATIO``.
    """

    input_movement: float
    output_noise: float
    ratio: float
    excited: bool

    def as_dict(self) -> dict:
        return {
            "excited": self.excited,
            "input_movement": self.input_movement,
            "output_noise": self.output_noise,
            "ratio": self.ratio,
        }


def excitation(u: np.ndarray, y: np.ndarray, dt_s: float) -> Excitation:
    """:class:`Excitation` of one channel's setpoint ``u`` and output ``y`` (N,)."""
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    k = max(1, round(SMOOTHING_S / dt_s))
    smooth = np.convolve(u, np.ones(k) / k, mode="valid") if u.size >= k else u
    move = float(np.std(smooth))
    d2 = np.diff(y, 2)
    noise = float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0)) if d2.size else 0
    ratio = move / noise if noise > 0 else (float("inf") if move > 0 else 0.0)
    return Excitation(move, noise, ratio, bool(ratio >= MIN_EXCITATION_RATIO))


@dataclass(frozen=True)
class ChannelRecord:
    channel: str
    t_s: np.ndarray
    u: np.ndarray
    y: np.ndarray
    excitation: Excitation | None = None

    @property
    def dt_s(self) -> float:
        return float(np.median(np.diff(self.t_s)))


@dataclass(frozen=True)
class FlightData:
    """``records``: the excited channels; ``not_excited``: the others with their figures;
    ``offboard_s``: (start, end) of the OFFBOARD stretch used [s of log time]."""

    records: dict[str, ChannelRecord]
    complete: bool
    problem: str
    duration_s: float
    not_excited: dict[str, Excitation]
    offboard_s: tuple[float, float]


def _series(log: FlightLog, topic: str) -> tuple[np.ndarray, dict[str, np.ndarray], list]:
    msgs = log.topic(topic)
    if not msgs:
        why = (
            "is this a vehicle log?"
            if log.complete
            else f"the log is truncated or corrupt: {log.problem}"
        )
        raise IdentificationError(f"{log.path.name}: no {topic} messages ({why})")
    missing = [f for f in FIELDS if f not in msgs[0].data]
    if missing:
        raise IdentificationError(
            f"{log.path.name}: {topic} has another schema: no field {', '.join(missing)}"
        )
    t = np.array([m.time_ns for m in msgs], dtype=np.int64)
    cols = {
        f: np.array([m.data[f] if m.data[f] is not None else np.nan for m in msgs], float)
        for f in FIELDS
    }
    return t, cols, msgs


def _longest_run(mask: np.ndarray) -> tuple[int, int]:
    """[start, end) of the longest run of True in ``mask`` ((0, 0) if none)."""
    edges = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    starts, ends = np.nonzero(edges == 1)[0], np.nonzero(edges == -1)[0]
    if starts.size == 0:
        return 0, 0
    k = int(np.argmax(ends - starts))
    return int(starts[k]), int(ends[k])


def load_flight_data(path: Path | str) -> FlightData:
    """Per-channel windows of a flight log (see the module docstring)."""
    name = Path(path).name
    log = read_flight_log(path, topics={"/vehicle/setpoint", "/vehicle/output"})
    t_sp, sp, sp_msgs = _series(log, "/vehicle/setpoint")
    t_out, out, _ = _series(log, "/vehicle/output")
    common, i_sp, i_out = np.intersect1d(t_sp, t_out, return_indices=True)
    if common.size < MIN_SAMPLES:
        raise IdentificationError(
            f"{name}: only {common.size} samples with both a setpoint and an output"
        )
    t = common * 1e-9
    dt = float(np.median(np.diff(t)))
    offboard = np.array([sp_msgs[i].data.get("mode") == "OFFBOARD" for i in i_sp])
    # a stretch is contiguous in mode and in time (a gap in the log splits it)
    offboard &= np.concatenate([[True], np.diff(t) < 1.5 * dt])
    a, b = _longest_run(offboard)
    if b - a < MIN_SAMPLES:
        raise IdentificationError(
            f"{name}: no OFFBOARD stretch of at least {MIN_SAMPLES} samples "
            f"(longest {b - a}): identification needs the vehicle tracking setpoints"
        )
    records, quiet = {}, {}
    for ch, f in zip(CHANNELS, FIELDS, strict=True):
        u = sp[f][i_sp][a:b]
        y = out[f][i_out][a:b]
        tt = t[a:b]
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
            raise IdentificationError(f"{name}: channel {ch}: NaN samples in the OFFBOARD stretch")
        if ch == "psi":  # unwrap yaw so that a window crossing +-pi stays continuous
            u, y = np.unwrap(u), np.unwrap(y)
        moved = np.nonzero(np.abs(np.diff(u)) > 1e-9 * max(1.0, float(np.max(np.abs(u)))))[0]
        if moved.size == 0:
            quiet[ch] = excitation(u, y, dt)
            continue
        sel = (tt >= tt[moved[0]] - LEAD_IN_S) & (tt <= tt[moved[-1] + 1] + TAIL_S)
        exc = excitation(u[sel], y[sel], dt)
        if not exc.excited or np.count_nonzero(sel) < MIN_SAMPLES:
            quiet[ch] = exc
            continue
        records[ch] = ChannelRecord(ch, tt[sel], u[sel], y[sel], exc)
    return FlightData(
        records,
        log.complete,
        log.problem,
        float(t[-1] - t[0]),
        quiet,
        (float(t[a]), float(t[b - 1])),
    )
