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
from tiltswarm.jit import available as jit_available
from tiltswarm.jit import entry, kernel, pick
from tiltswarm.params import ParamTable
from tiltswarm.rotation import euler_from_quat, euler_rates, wrap_pi

_BLOCK = 256  # samples drawn at once (the same stream as any other block size; a small block
# is cheaper per sample: 0.1 ms a block against 5 ms for 4096 rows, and no 1 MB list to walk)


#: Index map of the estimate array the kernels write (:class:`StateEstimate`'s fields, in order)
EST_SIZE = len(StateEstimate._fields)
#: Index map of the sensor constants array: the biases (position, attitude, gyro), then noisy
SC_BIAS, SC_NOISY = 0, 9
SC_SIZE = 10


@kernel
def estimate_kernel(t: float, x, sc, noise, row: int, est) -> None:
    """The estimate of the true state ``x`` (:data:`~sitl.physics.STATE_INDEX`) at time ``t``
    into ``est`` (:class:`StateEstimate`'s fields): truth plus the biases of ``sc``
    (``SC_*``) plus, when noisy, row ``row`` of the noise block ``noise`` (12 columns:
    position, velocity, attitude, gyro)."""
    roll, pitch, yaw = euler_from_quat(x[6], x[7], x[8], x[9])
    n, e, d = x[0] + sc[0], x[1] + sc[1], x[2] + sc[2]
    vn, ve, vd = x[3], x[4], x[5]
    roll, pitch, yaw = roll + sc[3], pitch + sc[4], yaw + sc[5]
    p, q, r = x[10] + sc[6], x[11] + sc[7], x[12] + sc[8]
    if sc[SC_NOISY] != 0.0:
        z = noise[row]
        n, e, d = n + z[0], e + z[1], d + z[2]
        vn, ve, vd = vn + z[3], ve + z[4], vd + z[5]
        roll, pitch, yaw = roll + z[6], pitch + z[7], yaw + z[8]
        p, q, r = p + z[9], q + z[10], r + z[11]
    yaw = wrap_pi(yaw)
    droll, dpitch, dyaw = euler_rates(roll, pitch, p, q, r)
    est[0] = t
    est[1], est[2], est[3] = n, e, d
    est[4], est[5], est[6] = vn, ve, vd
    est[7], est[8], est[9] = roll, pitch, yaw
    est[10], est[11], est[12] = droll, dpitch, dyaw
    est[13], est[14], est[15] = p, q, r


@entry(
    example=lambda: (
        0.0,
        np.zeros(13),
        np.zeros(SC_SIZE),
        np.zeros((_BLOCK, 12)),
        0,
        np.zeros(EST_SIZE),
    )
)
def estimate_entry(t: float, x, sc, noise, row: int, est) -> None:
    """:func:`estimate_kernel`, called from Python."""
    estimate_kernel(t, x, sc, noise, row, est)


class SensorModel:
    """Noise (white) and bias (constant, drawn at construction) per estimated quantity.

    ``jit``: compute the estimate compiled (:mod:`tiltswarm.jit`; the same numbers)."""

    def __init__(self, params: ParamTable | None = None, seed: int = 0, jit: bool = True) -> None:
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
        self.jit = jit and jit_available()
        new = _new_array if self.jit else list
        self._sc = new([*bias.tolist(), 1.0 if self._noisy else 0.0])
        self._est = new([0.0] * EST_SIZE)
        #: the noise block (rows of 12; an array when compiled, lists of lists when plain)
        self._block = _new_array([[0.0] * 12]) if self.jit else [[0.0] * 12]
        self._next = 1
        self._kernel = pick(estimate_entry, self.jit)
        #: when set, :meth:`estimate` returns this (sensor-freeze fault)
        self.frozen: StateEstimate | None = None

    def noise_row(self) -> int:
        """The row of :attr:`_block` the next estimate adds (a new block drawn when one is
        used up); 0 without noise (nothing is drawn)."""
        if not self._noisy:
            return 0
        if self._next >= len(self._block):
            block = self._rng.standard_normal((_BLOCK, 12)) * self._sigma
            self._block = block if self.jit else block.tolist()
            self._next = 0
        row = self._next
        self._next += 1
        return row

    def estimate(self, time_s: float, s) -> StateEstimate:
        """Estimate from a 13-element true state (list or array)."""
        if self.frozen is not None:
            return self.frozen
        if self.jit and type(s) is not np.ndarray:
            s = _new_array(list(s))
        row = self.noise_row()
        est = self._est
        self._kernel(float(time_s), s, self._sc, self._block, row, est)
        return StateEstimate(*(est if type(est) is list else est.tolist()))


def _new_array(values: list) -> np.ndarray:
    return np.array(values, dtype=np.float64)
