"""Uncertainty on board: a stable, proper delta(s) per channel, flown where Theorem 3 puts it.

Consumes: ``--uncertainty CHANNEL:KIND:NUM:DEN`` specs (:func:`parse_spec`), and at every
control tick the setpoint the commander hands the inner loop (u) and the state estimate (y).
Publishes: the perturbation of each channel - added to the setpoint the SMC tracks (``input``)
or to the output the vehicle reports over MAVLink (``output``, ``additive``).

Kinds, per channel i of ``(x, y, z, phi, theta, psi)`` (local NED position, ZYX Euler):

* ``input`` (input-multiplicative): the SMC tracks ``u_i + (delta * u_i)``;
* ``output`` (output-multiplicative): the vehicle reports ``y_i + (delta * y_i)``;
* ``additive``: the vehicle reports ``y_i + (delta * u_i)``.

``NUM`` and ``DEN`` are coefficients in descending powers of s: ``x:input:1:1,1,1`` is the
paper's delta = 1 / (s^2 + s + 1). A delta must be proper (deg NUM <= deg DEN), finite and
stable: every root of DEN in the open left half plane, which the Routh-Hurwitz test decides
exactly without computing a root (a zero in the first column counts as not stable).

Discretisation: Tustin (bilinear, s = (2/T)(z - 1)/(z + 1)) at the control tick T =
1 / SMC_RATE_HZ, realised in transposed direct form II. Tustin keeps stability and the DC gain
exactly; at 400 Hz the step response of 1 / (s^2 + s + 1) is within 7e-4 of the continuous one
(``tests/test_vehicle_uncertainty.py``): the bilinear map treats the sampled input as linear
between ticks, half a tick of delay on a step, and its frequency warping is (w T / 2)^2 / 3 =
5e-7 at w = 1 rad/s.

Pure Python: the vehicle imports only what it flies with.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

__all__ = [
    "CHANNELS",
    "KINDS",
    "DeltaSpec",
    "DiscreteFilter",
    "OnboardUncertainty",
    "hurwitz",
    "parse_spec",
    "parse_specs",
    "tustin",
]

#: Channels in the order of the paper's output y = (xi, eta).
CHANNELS: tuple[str, ...] = ("x", "y", "z", "phi", "theta", "psi")
KINDS: tuple[str, ...] = ("input", "output", "additive")


def _strip(coeffs: Sequence[float]) -> tuple[float, ...]:
    c = list(coeffs)
    while c and c[0] == 0.0:
        c.pop(0)
    return tuple(c)


def hurwitz(den: Sequence[float]) -> bool:
    """True when every root of ``den`` (descending powers) lies in the open left half plane.

    Routh-Hurwitz: the first column of the Routh array has one sign and no zero.

    >>> hurwitz([1, 1, 1]), hurwitz([1, -1, 1]), hurwitz([1, 0, 1]), hurwitz([2])
    (True, False, False, True)
    """
    d = list(_strip(den))
    if not d:
        return False
    if d[0] < 0:
        d = [-x for x in d]
    if len(d) == 1:
        return True
    if any(x <= 0.0 for x in d):  # necessary: every coefficient positive
        return False
    rows = [d[0::2], d[1::2]]
    n = len(d) - 1
    for _ in range(n - 1):
        a, b = rows[-2], rows[-1]
        if b[0] <= 0.0:
            return False
        nxt = []
        for j in range(len(a) - 1):
            bj1 = b[j + 1] if j + 1 < len(b) else 0.0
            nxt.append((b[0] * a[j + 1] - a[0] * bj1) / b[0])
        if not nxt:
            nxt = [0.0]
        rows.append(nxt)
    return rows[-1][0] > 0.0


@dataclass(frozen=True)
class DeltaSpec:
    """One channel's delta(s) = NUM(s) / DEN(s) and where it acts."""

    channel: str
    kind: str
    num: tuple[float, ...]
    den: tuple[float, ...]

    @property
    def index(self) -> int:
        return CHANNELS.index(self.channel)

    @property
    def dc_gain(self) -> float:
        return self.num[-1] / self.den[-1] if len(self.num) else 0.0

    @property
    def text(self) -> str:
        """The spec as given on the command line (``CHANNEL:KIND:NUM:DEN``)."""
        return ":".join(
            (self.channel, self.kind, ",".join(map(repr, self.num)), ",".join(map(repr, self.den)))
        )


def _coeffs(text: str, what: str, spec: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(
            f"--uncertainty {spec!r}: {what} {text!r} is not a comma-separated list of numbers"
        ) from None
    if not all(math.isfinite(v) for v in vals):
        raise ValueError(f"--uncertainty {spec!r}: {what} has a non-finite coefficient")
    return vals


def parse_spec(text: str) -> DeltaSpec:
    """``CHANNEL:KIND:NUM:DEN`` -> :class:`DeltaSpec`, or a one-line :class:`ValueError`
    naming the field and what is allowed.

    >>> parse_spec("x:input:1:1,1,1").den
    (1.0, 1.0, 1.0)
    """
    parts = text.split(":")
    if len(parts) != 4:
        raise ValueError(
            f"--uncertainty {text!r}: expected CHANNEL:KIND:NUM:DEN "
            f"(e.g. x:input:1:1,1,1 for 1/(s^2+s+1))"
        )
    channel, kind, num_t, den_t = (p.strip() for p in parts)
    if channel not in CHANNELS:
        raise ValueError(
            f"--uncertainty {text!r}: channel {channel!r} is not one of {', '.join(CHANNELS)}"
        )
    if kind not in KINDS:
        raise ValueError(f"--uncertainty {text!r}: kind {kind!r} is not one of {', '.join(KINDS)}")
    num = _strip(_coeffs(num_t, "NUM", text))
    den = _strip(_coeffs(den_t, "DEN", text))
    if not den:
        raise ValueError(f"--uncertainty {text!r}: DEN is zero")
    if len(num) > len(den):
        raise ValueError(
            f"--uncertainty {text!r}: improper (NUM degree {len(num) - 1} > DEN degree "
            f"{len(den) - 1}); delta must be proper"
        )
    if not hurwitz(den):
        raise ValueError(
            f"--uncertainty {text!r}: unstable (DEN has a root outside the open left half "
            "plane); delta must be stable"
        )
    return DeltaSpec(channel, kind, num or (0.0,), den)


def parse_specs(texts: Sequence[str]) -> tuple[DeltaSpec, ...]:
    """Several specs, each channel at most once."""
    specs = tuple(parse_spec(t) for t in texts)
    seen: dict[str, str] = {}
    for s, t in zip(specs, texts, strict=True):
        if s.channel in seen:
            raise ValueError(
                f"--uncertainty {t!r}: channel {s.channel} already given ({seen[s.channel]!r}); "
                "one delta per channel"
            )
        seen[s.channel] = t
    return specs


def _polymul(a: Sequence[float], b: Sequence[float]) -> list[float]:
    out = [0.0] * (len(a) + len(b) - 1)
    for i, x in enumerate(a):
        for j, y in enumerate(b):
            out[i + j] += x * y
    return out


def _polypow(p: Sequence[float], k: int) -> list[float]:
    out = [1.0]
    for _ in range(k):
        out = _polymul(out, p)
    return out


def tustin(
    num: Sequence[float], den: Sequence[float], dt: float
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Bilinear map of ``num / den`` (descending powers of s) to ``b / a`` in powers of
    z^-1, ``a[0] = 1``: s = (2 / dt) (z - 1) / (z + 1), both sides times (z + 1)^n."""
    n = len(den) - 1
    c = 2.0 / dt

    def mapped(poly: Sequence[float]) -> list[float]:
        p = [0.0] * (n + 1)
        deg = len(poly) - 1
        for i, coef in enumerate(poly):
            k = deg - i  # power of s
            term = _polymul(_polypow((1.0, -1.0), k), _polypow((1.0, 1.0), n - k))
            for j, t in enumerate(term):
                p[j] += coef * c**k * t
        return p

    b, a = mapped(num), mapped(den)
    a0 = a[0]
    return tuple(x / a0 for x in b), tuple(x / a0 for x in a)


class DiscreteFilter:
    """``b / a`` in transposed direct form II; :meth:`step` takes u[k] and returns y[k]."""

    __slots__ = ("_a", "_b", "_z", "n")

    def __init__(self, b: Sequence[float], a: Sequence[float]) -> None:
        self.n = max(len(a), len(b)) - 1
        self._b = list(b) + [0.0] * (self.n + 1 - len(b))
        self._a = list(a) + [0.0] * (self.n + 1 - len(a))
        self._z = [0.0] * self.n

    @classmethod
    def from_continuous(cls, num: Sequence[float], den: Sequence[float], dt: float):
        return cls(*tustin(num, den, dt))

    def reset(self) -> None:
        self._z = [0.0] * self.n

    def step(self, u: float) -> float:
        b, a, z = self._b, self._a, self._z
        if not z:
            return b[0] * u
        y = b[0] * u + z[0]
        n = self.n
        for i in range(n - 1):
            z[i] = b[i + 1] * u - a[i + 1] * y + z[i + 1]
        z[n - 1] = b[n] * u - a[n] * y
        return y


class OnboardUncertainty:
    """Every channel's delta, stepped at the control tick while the vehicle is in OFFBOARD.

    :meth:`tick` takes the setpoint the commander gives the inner loop (``u``, six values) and
    the estimate's output (``y``, six values) and returns the perturbations: what is added to
    the tracked setpoint, and what is added to the reported output. Outside OFFBOARD
    :meth:`idle` resets every filter: take-off and landing fly the nominal vehicle.
    """

    def __init__(self, specs: Sequence[DeltaSpec], dt: float) -> None:
        self.specs = tuple(specs)
        self.dt = dt
        self._filters = [
            (s.index, s.kind, DiscreteFilter.from_continuous(s.num, s.den, dt)) for s in self.specs
        ]
        self.input = [0.0] * 6
        self.output = [0.0] * 6
        self.active = False
        self.has_input = any(s.kind == "input" for s in self.specs)
        self.has_output = any(s.kind != "input" for s in self.specs)

    def tick(self, u: Sequence[float], y: Sequence[float]) -> None:
        self.active = True
        inp, out = self.input, self.output
        for i, kind, f in self._filters:
            if kind == "input":
                inp[i] = f.step(u[i])
            elif kind == "output":
                out[i] = f.step(y[i])
            else:
                out[i] = f.step(u[i])

    def idle(self) -> None:
        if not self.active:
            return
        self.active = False
        for _, _, f in self._filters:
            f.reset()
        self.input = [0.0] * 6
        self.output = [0.0] * 6

    @property
    def text(self) -> str:
        return ";".join(s.text for s in self.specs)
