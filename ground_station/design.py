"""The formation design check: sigma from the identified model, and the stability gate that
every topology passes before the ground station applies it. Pure (no sockets).

Consumes: a mission (controller K(s) per channel, law, sigma or ``auto``, gain margin, control
period) and a model of the vehicle's closed loop ``M(s)`` per channel (a MODEL.toml written by
``tiltswarm identify``; the built-in one is ``ground_station/sitl_model.toml``).
Publishes: a :class:`Design` - sigma, sigma*, the channel that limits it, the slowest
closed-loop mode and its settling estimate - and :meth:`Design.check`, the sigma* re-check of a
reconfigured topology.

The check is done on the loop that actually runs: the node samples y every ``dt`` and holds
u (zero-order hold), ``K`` is realized by its exact ZOH discretization, and ``delay_steps`` more
samples of delay (the mission's ``law.delay_s``) stand for telemetry and link latency and for
the lag the identified model leaves out. For an eigenvalue ``mu`` of
``Sigma^1/2 L_G Sigma^1/2`` and a channel with ``M_d = n_M / d_M``, ``K_d = n_K / d_K``
(``z^-d`` the delay) the closed-loop poles are the roots of

    incremental law  u = y + sigma K e:  z^d d_M d_K - n_M (d_K - mu n_K) = 0
    printed law      u = sigma K e:      z^d d_M d_K + mu n_M n_K = 0

and the loop is stable when every root lies inside the unit circle. ``sigma*`` is the largest
sigma for which every sigma in (0, sigma*] is stable; ``auto`` takes ``sigma*/gain_margin``.

The continuous-time certificate of ``docs/formation.md`` is reported beside it: the
incremental law sees the plant ``P = M / (1 - M)``, which has a pole at the origin when
``M(0) = 1``; its characteristic loci ``lambda_i k_j P_j`` are computed with the contour
indented around that pole (:func:`ground_station.loci.sigma_star`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from importlib import resources
from itertools import pairwise
from pathlib import Path

import numpy as np
from scipy.signal import cont2discrete

from ground_station.mission import CHANNELS, Mission, read_toml
from tiltswarm.swarm_keys import Topology

#: How far an identified DC gain may be from 1 before the model is refused: the inner loop
#: tracks a constant setpoint, so a model far from unit DC gain was fitted to bad data.
DC_GAIN_TOLERANCE = 0.2
SIGMA_SCAN = np.logspace(-4, 5, 181)


class DesignError(ValueError):
    """A model or design the ground station refuses to fly with; the message says why."""


def builtin_model_path() -> Path:
    return Path(str(resources.files("ground_station") / "sitl_model.toml"))


def load_model(path: Path | str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """``{channel: (num, den)}`` from a MODEL.toml, DC gain set to 1 (see module doc)."""
    p = Path(path)
    doc = read_toml(p, DesignError, "model file")
    chans = doc.get("channels")
    if not isinstance(chans, dict):
        raise DesignError(f"{p}: no [channels] table (is it a tiltswarm identify MODEL.toml?)")
    out = {}
    for ch in CHANNELS:
        c = chans.get(ch)
        if not isinstance(c, dict) or "num" not in c or "den" not in c:
            raise DesignError(f"{p}: channels.{ch} missing num / den")
        try:
            num = np.trim_zeros(np.asarray(c["num"], float), "f")
            den = np.asarray(c["den"], float)
        except (TypeError, ValueError):
            raise DesignError(f"{p}: channels.{ch} num / den are not lists of numbers") from None
        if num.size == 0 or den.size < 2 or not np.all(np.isfinite(np.r_[num, den])):
            raise DesignError(f"{p}: channels.{ch} is not a usable transfer function")
        if num.size >= den.size:
            raise DesignError(f"{p}: channels.{ch} is not strictly proper")
        if np.any(np.roots(den).real >= 0):
            raise DesignError(f"{p}: channels.{ch} is not stable (poles {np.roots(den)})")
        dc = np.polyval(num, 0.0) / np.polyval(den, 0.0)
        if abs(dc - 1.0) > DC_GAIN_TOLERANCE:
            raise DesignError(
                f"{p}: channels.{ch} has DC gain {dc:.3f}; a vehicle's position / attitude loop "
                f"tracks a constant setpoint (DC gain 1 within {DC_GAIN_TOLERANCE})"
            )
        out[ch] = (num / dc, den)
    return out


def _zoh(num, den, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    nd, dd, _ = cont2discrete((np.asarray(num, float), np.asarray(den, float)), dt_s, "zoh")
    nd = np.atleast_1d(np.squeeze(nd))
    return np.trim_zeros(nd, "f") if np.any(nd) else np.zeros(1), np.asarray(dd, float)


def char_poly(md, kd, mu: float, law: str, delay_steps: int) -> np.ndarray:
    """Closed-loop characteristic polynomial in z of one mode (module doc)."""
    (nM, dM), (nK, dK) = md, kd
    zd = np.r_[1.0, np.zeros(delay_steps)]
    lhs = np.polymul(zd, np.polymul(dM, dK))
    if law == "incremental":
        return np.polysub(lhs, np.polymul(nM, np.polysub(dK, mu * nK)))
    return np.polyadd(lhs, mu * np.polymul(nM, nK))


def spectral_radius(mus, md, kd, law: str, delay_steps: int) -> float:
    """Largest |z| of the closed-loop poles over the modes ``mus``."""
    return max(
        float(np.max(np.abs(np.roots(char_poly(md, kd, mu, law, delay_steps))))) for mu in mus
    )


def sigma_star_discrete(lams, md, kd, law: str, delay_steps: int) -> float:
    """Largest sigma with every sigma in (0, sigma*] stable (0: none; inf: no bound found)."""
    lams = np.asarray(lams, float)
    last = 0.0
    for s in SIGMA_SCAN:
        if spectral_radius(s * lams, md, kd, law, delay_steps) >= 1.0 - 1e-12:
            if last == 0.0:
                return 0.0
            lo, hi = last, s
            for _ in range(40):
                mid = math.sqrt(lo * hi)
                if spectral_radius(mid * lams, md, kd, law, delay_steps) < 1.0 - 1e-12:
                    lo = mid
                else:
                    hi = mid
            return lo
        last = s
    return math.inf


def incremental_plant(num, den) -> tuple[np.ndarray, np.ndarray]:
    """``P = M / (1 - M)`` for unit-DC-gain M: a pole exactly at the origin."""
    num = np.asarray(num, float)
    d = np.polysub(np.asarray(den, float), num)
    d[-1] = 0.0  # M(0) = 1: the constant term cancels exactly
    return num, np.trim_zeros(d, "f")


@dataclass(frozen=True)
class ChannelDesign:
    channel: str
    k_class: str
    sigma_star: float
    sigma_star_continuous: float | None
    slowest_radius: float


@dataclass(frozen=True)
class Design:
    """The mission's loop: sigma and what certifies it (module doc)."""

    law: str
    dt_s: float
    delay_steps: int
    sigma: float
    sigma_star: float
    gain_margin: float
    limiting_channel: str
    slowest_radius: float
    model_source: str
    channels: dict[str, ChannelDesign] = field(default_factory=dict)
    _loops: dict = field(default_factory=dict, repr=False)
    link_delay_s: float = 0.0  # simulated link latency in the loop delay [s]
    warnings: tuple[str, ...] = ()  # said before take-off (slow or close to the limit)

    @property
    def settle_estimate_s(self) -> float:
        """2 % settling of the slowest linear mode, ``4 / |ln r| dt``."""
        r = self.slowest_radius
        return math.inf if r >= 1.0 else 4.0 * self.dt_s / -math.log(max(r, 1e-300))

    def radius(self, L_G: np.ndarray, sigma: np.ndarray | float | None = None) -> float:
        """Largest closed-loop |z| for a pinned Laplacian and per-agent sigma (default all
        :attr:`sigma`)."""
        L_G = np.asarray(L_G, float)
        sig = np.broadcast_to(
            np.asarray(self.sigma if sigma is None else sigma, float), (L_G.shape[0],)
        )
        h = np.sqrt(sig)
        mus = np.linalg.eigvalsh(h[:, None] * L_G * h[None, :])
        return max(
            spectral_radius(mus, md, kd, self.law, self.delay_steps)
            for md, kd in self._loops.values()
        )

    def check(self, topology: Topology) -> bool:
        """The stability re-check of a topology over its agents with sigma_i > 0."""
        from ground_station.reconfigure import laplacian_of

        members = [a for a in topology.agents if topology.sigma.get(a, 0.0) > 0]
        if not members:
            return False
        L, g = laplacian_of(topology, members)
        if np.linalg.eigvalsh(L + np.diag(g)).min() <= 1e-9:
            return False  # split or unpinned: some agent would not follow the leader
        sig = np.array([topology.sigma[a] for a in members])
        return self.radius(L + np.diag(g), sig) < 1.0 - 1e-9

    def to_dict(self) -> dict:
        return {
            "law": self.law,
            "dt_s": self.dt_s,
            "delay_steps": self.delay_steps,
            "delay_s": self.delay_steps * self.dt_s,
            "link_delay_s": self.link_delay_s,
            "warnings": list(self.warnings),
            "sigma": self.sigma,
            "sigma_star": self.sigma_star,
            "gain_margin": self.gain_margin,
            "limiting_channel": self.limiting_channel,
            "slowest_radius": self.slowest_radius,
            "settle_estimate_s": self.settle_estimate_s,
            "model": self.model_source,
            "channels": {
                ch: {
                    "k_class": c.k_class,
                    "sigma_star": c.sigma_star,
                    "sigma_star_continuous": c.sigma_star_continuous,
                }
                for ch, c in self.channels.items()
            },
        }


def _classify(num, den) -> str:
    import control

    from identification.ni_properties import classify

    labels = classify(control.tf(list(num), list(den))).labels
    return labels[0] if labels else "?"


def design(mission: Mission, delay_steps: int | None = None) -> Design:
    """sigma for ``mission`` (``auto``: sigma*/gain_margin) and its certificate.

    Raises :class:`DesignError` when no sigma stabilizes the loop or a given sigma is not
    below sigma*.
    """
    from ground_station.loci import PropertyError, sigma_star

    link_delay_s = mission.links.loop_delay_s(mission.sysids)
    if delay_steps is None:
        # the design delay plus the simulated link latency the loop will meet (telemetry
        # down, neighbour outputs over zenoh, setpoints up: latency + jitter)
        delay_steps = max(1, round((mission.delay_s + link_delay_s) / mission.control_period_s))
    source = mission.model or str(builtin_model_path())
    model = load_model(source)
    dt = mission.control_period_s
    L_G = mission.pinned_laplacian()
    lams = np.linalg.eigvalsh(L_G)
    loops, found = {}, {}  # per channel: the sampled loop; (class, sigma*, continuous sigma*)
    for ch in CHANNELS:
        kn, kdn = mission.controller[ch]
        mn, mden = model[ch]
        loops[ch] = (_zoh(mn, mden, dt), _zoh(kn, kdn, dt))
        s_star = sigma_star_discrete(lams, *loops[ch], mission.law, delay_steps)
        s_ct = None
        if mission.law == "incremental":
            import control

            pn, pd = incremental_plant(mn, mden)
            try:
                s_ct = sigma_star(
                    L_G,
                    control.tf(list(kn), list(kdn)),
                    control.tf(list(pn), list(pd)),
                    allow_integrator=True,
                ).sigma_star
            except PropertyError:
                s_ct = None
        found[ch] = (_classify(kn, kdn), s_star, s_ct)
    limiting = min(CHANNELS, key=lambda c: found[c][1])
    s_star = found[limiting][1]
    if s_star == 0.0:
        raise DesignError(
            f"no sigma > 0 stabilizes channel {limiting} with this controller and law "
            f"({mission.law}) at {mission.control_rate_hz:g} Hz"
        )
    if mission.sigma == "auto":
        if math.isinf(s_star):
            raise DesignError("sigma* is unbounded: give law.sigma explicitly")
        sigma = s_star / mission.gain_margin
    else:
        sigma = float(mission.sigma)
        if sigma >= s_star:
            raise DesignError(
                f"law.sigma = {sigma:g} is not below sigma* = {s_star:.4g} "
                f"(channel {limiting}) with a loop delay of {delay_steps * dt * 1e3:.0f} ms"
                + (f" ({link_delay_s * 1e3:.0f} ms of it link latency)" if link_delay_s else "")
                + ": the formation would be unstable (delay margin too small)"
            )
    radii = {
        ch: spectral_radius(sigma * lams, *loops[ch], mission.law, delay_steps) for ch in CHANNELS
    }
    chans = {ch: ChannelDesign(ch, *found[ch], radii[ch]) for ch in CHANNELS}
    d = Design(
        mission.law,
        dt,
        delay_steps,
        sigma,
        s_star,
        s_star / sigma,
        limiting,
        max(radii.values()),
        source,
        chans,
        loops,
        link_delay_s,
    )
    return replace(d, warnings=_warnings(mission, d))


def _warnings(mission: Mission, d: Design) -> tuple[str, ...]:
    """What the pilot should hear before take-off: the loop is stable, but slow or close."""
    out = []
    if d.link_delay_s > 0:
        out.append(
            f"link latency adds {d.link_delay_s * 1e3:.0f} ms to the loop delay "
            f"({d.delay_steps} periods in all): sigma* is {d.sigma_star:.3g}"
        )
    times = [t for t, _ in mission.formation] + [mission.duration_s]
    shortest = min((b - a for a, b in pairwise(times)), default=math.inf)
    if d.settle_estimate_s > shortest:
        out.append(
            f"delay margin too small for the mission: the slowest linear mode settles in "
            f"{d.settle_estimate_s:.0f} s, longer than the shortest formation phase "
            f"({shortest:g} s)"
        )
    return tuple(out)
