"""Model uncertainty of the mission (paper Section 6, eq. 36, Theorem 3, Remark 3), pure.

Consumes: the mission's ``[[uncertainty]]`` entries - which agents, which channels, the kind and
a SISO ``delta(s) = num / den`` (coefficients in descending powers of s) - and the vehicle's
identified closed loop ``M(s)`` per channel.
Publishes: the checked entries (:class:`Uncertainty`), the class-U verdict of each delta
(:func:`class_u`), the perturbed model of every agent and channel (:func:`perturbed_models`),
and the ``tiltswarm sitl --uncertainty`` arguments of one agent (:func:`sitl_args`).

Kinds, as the vehicle applies them (per channel, so the three are SISO products or sums):

    input      M (1 + delta)     delta on the setpoint path, before the vehicle's loop
    output     (1 + delta) M     delta on the measured output the vehicle reports
    additive   M + delta         a parallel path from the setpoint to the reported output

For one channel ``M (1 + delta) = (1 + delta) M``: the input and output kinds give the same
transfer function (they differ on board in what the vehicle's own loop sees, and in the
nonlinear range). The DC gain of the perturbed channel is ``1 + delta(0)`` (input, output) or
``1 + delta(0)`` again for additive (``M(0) = 1``): the incremental law relies on it being 1
(``docs/formation.md``).

Checks on every delta, each a one-line error naming the entry and the field: finite
coefficients, proper (``deg num <= deg den``), stable (every root of ``den`` in the open left
half-plane), channels among ``x y z phi theta psi``, agents among the mission's. Membership of
the class U of eq. (36) (``delta(0) > 0`` and ``-pi <= angle delta(jw) <= pi/2`` for every
``w >= 0``) is computed and reported, not required.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
KINDS = ("input", "output", "additive")
ALL = "all"


class UncertaintyError(ValueError):
    """A ``[[uncertainty]]`` entry that cannot be used; the message names the field."""


@dataclass(frozen=True)
class ClassU:
    """The verdict of eq. (36) for one delta: ``in_u``, with ``dc`` = delta(0) and the phase
    range over ``w >= 0`` (rad, unwrapped from 0 at w = 0) and where it is extreme."""

    in_u: bool
    dc: float
    phase_min_rad: float
    phase_max_rad: float
    w_min_rad_s: float
    w_max_rad_s: float
    reason: str

    def to_dict(self) -> dict:
        return {
            "in_u": self.in_u,
            "delta_0": self.dc,
            "phase_min_deg": math.degrees(self.phase_min_rad),
            "phase_max_deg": math.degrees(self.phase_max_rad),
            "reason": self.reason,
        }


@dataclass(frozen=True)
class Uncertainty:
    """One ``[[uncertainty]]`` entry. ``agents``/``channels``: the names given, or ``"all"``."""

    agents: tuple[int, ...] | str
    channels: tuple[str, ...] | str
    kind: str
    num: tuple[float, ...]
    den: tuple[float, ...]

    def agent_ids(self, sysids) -> list[int]:
        return list(sysids) if self.agents == ALL else list(self.agents)

    def channel_names(self) -> list[str]:
        return list(CHANNELS) if self.channels == ALL else list(self.channels)

    @property
    def class_u(self) -> ClassU:
        return class_u(self.num, self.den)


def _coeffs(v, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or not v:
        raise UncertaintyError(f"{where}: expected a non-empty list of numbers, got {v!r}")
    out = []
    for k, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
            raise UncertaintyError(f"{where}[{k}]: expected a finite number, got {x!r}")
        out.append(float(x))
    return tuple(out)


def check_delta(num, den, where: str = "delta") -> tuple[np.ndarray, np.ndarray]:
    """``(num, den)`` trimmed, or :class:`UncertaintyError`: improper or not stable."""
    n = np.trim_zeros(np.asarray(num, float), "f")
    d = np.trim_zeros(np.asarray(den, float), "f")
    if d.size == 0:
        raise UncertaintyError(f"{where}.den: all zero")
    if n.size == 0:
        n = np.zeros(1)
    if n.size > d.size:
        raise UncertaintyError(
            f"{where}: improper (numerator degree {n.size - 1} > denominator degree "
            f"{d.size - 1}); need deg num <= deg den"
        )
    if d.size > 1:
        poles = np.roots(d)
        bad = poles[poles.real >= 0]
        if bad.size:
            raise UncertaintyError(
                f"{where}.den: not stable (roots {np.round(bad, 4).tolist()}); every root must "
                "have a negative real part"
            )
    return n, d


def class_u(num, den, n_grid: int = 4000) -> ClassU:
    """Eq. (36): ``delta(0) > 0`` and the phase in ``[-pi, pi/2]`` for all ``w >= 0``.

    The phase is unwrapped continuously from ``w = 0`` on a logarithmic grid four decades
    beyond the slowest and fastest pole and zero, with ``w -> inf`` taken from the leading
    coefficients' relative degree."""
    n, d = check_delta(num, den)
    dc = float(np.polyval(n, 0.0) / np.polyval(d, 0.0)) if np.polyval(d, 0.0) != 0 else math.inf
    roots = np.abs(np.r_[np.roots(d) if d.size > 1 else [], np.roots(n) if n.size > 1 else []])
    roots = roots[roots > 0]
    lo = roots.min() if roots.size else 1.0
    hi = roots.max() if roots.size else 1.0
    w = np.r_[0.0, np.logspace(np.log10(lo) - 4, np.log10(hi) + 4, n_grid)]
    val = np.polyval(n, 1j * w) / np.polyval(d, 1j * w)
    if not dc > 0:
        ph = np.unwrap(np.angle(val))
        return ClassU(
            False,
            dc,
            float(ph.min()),
            float(ph.max()),
            0.0,
            0.0,
            f"delta(0) = {dc:.4g} is not positive",
        )
    ph = np.unwrap(np.angle(val))
    ph -= 2 * np.pi * round(ph[0] / (2 * np.pi))  # start at angle delta(0) = 0
    i_min, i_max = int(np.argmin(ph)), int(np.argmax(ph))
    tol = 1e-9
    if ph[i_min] < -np.pi - tol:
        reason = (
            f"phase {math.degrees(ph[i_min]):.1f} deg at w = {w[i_min]:.4g} rad/s is below -180 deg"
        )
    elif ph[i_max] > np.pi / 2 + tol:
        reason = (
            f"phase {math.degrees(ph[i_max]):.1f} deg at w = {w[i_max]:.4g} rad/s is above 90 deg"
        )
    else:
        reason = ""
    return ClassU(
        not reason,
        dc,
        float(ph[i_min]),
        float(ph[i_max]),
        float(w[i_min]),
        float(w[i_max]),
        reason or "delta(0) > 0 and the phase stays in [-180, 90] deg",
    )


def parse_uncertainty(
    entries, sysids, allowed: set[str], where: str = "uncertainty"
) -> tuple[Uncertainty, ...]:
    """Check the mission's ``[[uncertainty]]`` list (module doc); one entry per agent and
    channel at most. ``allowed``: the keys of an entry (the mission's key table declares
    them)."""
    if not isinstance(entries, list):
        raise UncertaintyError(f"{where}: expected a list of [[uncertainty]] tables")
    ids = list(sysids)
    out, seen = [], {}
    for k, e in enumerate(entries):
        w = f"{where}[{k}]"
        if not isinstance(e, dict):
            raise UncertaintyError(f"{w}: expected a table")
        unknown = sorted(set(e) - allowed)
        if unknown:
            raise UncertaintyError(
                f"{w}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})"
            )
        agents = e.get("agents", ALL)
        if agents != ALL:
            if not isinstance(agents, list) or not agents:
                raise UncertaintyError(f'{w}.agents: a list of sysids or "all", got {agents!r}')
            for a in agents:
                if isinstance(a, bool) or a not in ids:
                    raise UncertaintyError(
                        f"{w}.agents: {a!r} is not a mission agent (sysids {ids})"
                    )
            agents = tuple(int(a) for a in agents)
        chans = e.get("channels", ALL)
        if chans != ALL:
            if not isinstance(chans, list) or not chans:
                raise UncertaintyError(
                    f'{w}.channels: a list of {" ".join(CHANNELS)} or "all", got {chans!r}'
                )
            for c in chans:
                if c not in CHANNELS:
                    raise UncertaintyError(
                        f"{w}.channels: unknown channel {c!r} (one of {' '.join(CHANNELS)})"
                    )
            chans = tuple(chans)
        kind = e.get("kind", "input")
        if kind not in KINDS:
            raise UncertaintyError(f"{w}.kind: one of {', '.join(KINDS)}, got {kind!r}")
        num = _coeffs(e.get("num"), f"{w}.num")
        den = _coeffs(e.get("den"), f"{w}.den")
        check_delta(num, den, w)
        u = Uncertainty(agents, chans, kind, num, den)
        for a in u.agent_ids(ids):
            for c in u.channel_names():
                if (a, c) in seen:
                    raise UncertaintyError(
                        f"{w}: agent {a} channel {c} already has {where}[{seen[a, c]}] "
                        "(one delta per agent and channel)"
                    )
                seen[a, c] = k
        out.append(u)
    return tuple(out)


def delta_of(uncertainties, sysids) -> dict[tuple[int, str], Uncertainty]:
    """``{(agent, channel): entry}`` for every perturbed agent and channel."""
    out = {}
    for u in uncertainties:
        for a in u.agent_ids(sysids):
            for c in u.channel_names():
                out[a, c] = u
    return out


def perturb(num_m, den_m, kind: str, num_d, den_d) -> tuple[np.ndarray, np.ndarray]:
    """The perturbed channel (module doc) as ``(num, den)``."""
    nm, dm = np.asarray(num_m, float), np.asarray(den_m, float)
    nd, dd = np.asarray(num_d, float), np.asarray(den_d, float)
    if kind in ("input", "output"):
        num = np.polymul(nm, np.polyadd(dd, nd))
    elif kind == "additive":
        num = np.polyadd(np.polymul(nm, dd), np.polymul(nd, dm))
    else:
        raise UncertaintyError(f"kind: one of {', '.join(KINDS)}, got {kind!r}")
    num = np.trim_zeros(num, "f")
    return (num if num.size else np.zeros(1)), np.polymul(dm, dd)


def perturbed_models(model, uncertainties, sysids) -> dict[str, dict[int, tuple]]:
    """``{channel: {agent: (num, den)}}``: the model ``{channel: (num, den)}`` with each agent's
    delta applied."""
    per = delta_of(uncertainties, sysids)
    out = {}
    for c in CHANNELS:
        nm, dm = model[c]
        out[c] = {}
        for a in sysids:
            u = per.get((a, c))
            out[c][a] = (
                (np.asarray(nm, float), np.asarray(dm, float))
                if u is None
                else perturb(nm, dm, u.kind, u.num, u.den)
            )
    return out


def dc_gain(num, den) -> float:
    d0 = float(np.polyval(den, 0.0))
    return math.inf if d0 == 0 else float(np.polyval(num, 0.0)) / d0


def _coeff_text(v) -> str:
    return ",".join(repr(float(x)) for x in v)


def sitl_args(uncertainties, sysid: int, sysids) -> list[str]:
    """``--uncertainty CHANNEL:KIND:NUM:DEN`` (repeatable) for one agent's ``tiltswarm sitl``."""
    out = []
    per = delta_of(uncertainties, sysids)
    for c in CHANNELS:
        u = per.get((sysid, c))
        if u is not None:
            out += ["--uncertainty", f"{c}:{u.kind}:{_coeff_text(u.num)}:{_coeff_text(u.den)}"]
    return out
