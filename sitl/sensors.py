"""Simulated state estimate: ground truth plus seeded noise and a bias drawn once.

Consumes: the true rigid-body state (``sitl.physics.STATE_INDEX`` order).
Publishes: :class:`onboard.estimate.StateEstimate`, what an onboard estimator would give.

Noise is white per sample, drawn in blocks from a :class:`numpy.random.Generator` seeded by
the caller, so one seed fixes every sample of a run.
"""

from __future__ import annotations

import numpy as np

from onboard.estimate import StateEstimate
from sitl.params import sensor_params
from tiltswarm.params import ParamTable
from tiltswarm.rotation import euler_from_quat, euler_rates, wrap_pi

_BLOCK = 256  # samples drawn at once (the same stream as any other block size; a small block
# is cheaper per sample: 0.1 ms a block against 5 ms for 4096 rows, and no 1 MB list to walk)


class SensorModel:
    """Noise (white) and bias (constant, drawn at construction) per estimated quantity."""

    def __init__(self, params: ParamTable | None = None, seed: int = 0) -> None:
        p = params if params is not None else sensor_params()
        self.params = p
        self._rng = np.random.default_rng(seed)
        self._sigma = np.repeat(
            [p["SENS_POS_NSE"], p["SENS_VEL_NSE"], p["SENS_ATT_NSE"], p["SENS_GYR_NSE"]], 3
        )
        self._noisy = bool(np.any(self._sigma > 0.0))
        bias = self._rng.standard_normal(9) * np.repeat(
            [p["SENS_POS_BIAS"], p["SENS_ATT_BIAS"], p["SENS_GYR_BIAS"]], 3
        )
        self.pos_bias_m = tuple(bias[0:3].tolist())
        self.att_bias_rad = tuple(bias[3:6].tolist())
        self.gyr_bias_rad_s = tuple(bias[6:9].tolist())
        self._block: list[list[float]] = []
        self._next = 0
        #: when set, :meth:`estimate` returns this (sensor-freeze fault)
        self.frozen: StateEstimate | None = None

    def _noise(self) -> list[float]:
        if self._next >= len(self._block):
            self._block = (self._rng.standard_normal((_BLOCK, 12)) * self._sigma).tolist()
            self._next = 0
        row = self._block[self._next]
        self._next += 1
        return row

    def estimate(self, time_s: float, s: list[float]) -> StateEstimate:
        """Estimate from a 13-element true state list."""
        if self.frozen is not None:
            return self.frozen
        roll, pitch, yaw = euler_from_quat(s[6], s[7], s[8], s[9])
        pb, ab, gb = self.pos_bias_m, self.att_bias_rad, self.gyr_bias_rad_s
        n, e, d = s[0] + pb[0], s[1] + pb[1], s[2] + pb[2]
        vn, ve, vd = s[3], s[4], s[5]
        roll, pitch, yaw = roll + ab[0], pitch + ab[1], yaw + ab[2]
        p, q, r = s[10] + gb[0], s[11] + gb[1], s[12] + gb[2]
        if self._noisy:
            z = self._noise()
            n, e, d = n + z[0], e + z[1], d + z[2]
            vn, ve, vd = vn + z[3], ve + z[4], vd + z[5]
            roll, pitch, yaw = roll + z[6], pitch + z[7], yaw + z[8]
            p, q, r = p + z[9], q + z[10], r + z[11]
        yaw = wrap_pi(yaw)
        droll, dpitch, dyaw = euler_rates(roll, pitch, p, q, r)
        return StateEstimate(
            time_s, n, e, d, vn, ve, vd, roll, pitch, yaw, droll, dpitch, dyaw, p, q, r
        )
