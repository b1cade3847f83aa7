"""Identification data from a vehicle's MCAP flight log.

Consumes: ``/vehicle/setpoint`` (the 6-DOF setpoint the inner loop tracked: the input u of
each channel) and ``/vehicle/output`` (the measured 6-DOF output: y), as written by
``tiltswarm sitl`` (:data:`tiltswarm.flightlog.VEHICLE_TOPICS`).
Publishes: per channel a :class:`ChannelRecord` - the uniformly sampled window in which that
channel was excited (from a quiet lead-in before its setpoint first moves to its last move),
flown in OFFBOARD.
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


@dataclass(frozen=True)
class ChannelRecord:
    channel: str
    t_s: np.ndarray
    u: np.ndarray
    y: np.ndarray

    @property
    def dt_s(self) -> float:
        return float(np.median(np.diff(self.t_s)))


@dataclass(frozen=True)
class FlightData:
    records: dict[str, ChannelRecord]
    complete: bool
    problem: str
    duration_s: float


def _series(log: FlightLog, topic: str) -> tuple[np.ndarray, dict[str, np.ndarray], list]:
    msgs = log.topic(topic)
    if not msgs:
        raise IdentificationError(f"{log.path.name}: no {topic} messages (is this a vehicle log?)")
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


def load_flight_data(path: Path | str) -> FlightData:
    """Per-channel excitation windows of a flight log (see the module docstring)."""
    log = read_flight_log(path, topics={"/vehicle/setpoint", "/vehicle/output"})
    t_sp, sp, sp_msgs = _series(log, "/vehicle/setpoint")
    t_out, out, _ = _series(log, "/vehicle/output")
    common, i_sp, i_out = np.intersect1d(t_sp, t_out, return_indices=True)
    if common.size < 100:
        raise IdentificationError(
            f"{Path(path).name}: only {common.size} samples with both a setpoint and an output"
        )
    offboard = np.array([sp_msgs[i].data.get("mode") == "OFFBOARD" for i in i_sp])
    t = common * 1e-9
    records = {}
    for ch, f in zip(CHANNELS, FIELDS, strict=True):
        u = sp[f][i_sp]
        y = out[f][i_out]
        if ch == "psi":  # unwrap yaw so that a window crossing +-pi stays continuous
            u, y = np.unwrap(u), np.unwrap(y)
        on = np.nonzero(offboard)[0]
        if on.size == 0:
            continue
        seg_u = u[on]
        moved = np.nonzero(np.abs(np.diff(seg_u)) > 1e-9)[0]
        if moved.size == 0:
            continue
        t0 = t[on[moved[0]]] - LEAD_IN_S
        t1 = t[on[moved[-1]]] + TAIL_S
        sel = (t >= t0) & (t <= t1) & offboard
        if np.count_nonzero(sel) < 100:
            continue
        if not (np.all(np.isfinite(u[sel])) and np.all(np.isfinite(y[sel]))):
            raise IdentificationError(f"channel {ch}: NaN samples in the excitation window")
        records[ch] = ChannelRecord(ch, t[sel], u[sel], y[sel])
    return FlightData(records, log.complete, log.problem, float(t[-1] - t[0]))
