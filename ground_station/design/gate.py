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

    incremental law  u = y + sigma K e:            z^d d_M d_K - n_M (d_K - mu n_K) = 0
    printed law      u = sigma K e:                z^d d_M d_K + mu n_M n_K = 0
    setpoint law     u_k = u_(k-1) + sigma dt K e_k:
                                         (z - 1) z^d d_M d_K + mu z n_M n_K = 0

(for the setpoint law ``n_K`` carries the period ``dt``) and the loop is stable when every root
lies inside the unit circle. ``sigma*`` is the largest sigma for which every sigma in
(0, sigma*] is stable; ``auto`` takes ``sigma*/gain_margin``.

The model may be perturbed: the mission's ``[[uncertainty]]``
(``ground_station/analysis/uncertainty.py``) turns ``M`` into ``M (1 + delta)`` or ``M + delta`` per
agent and channel. When every agent carries the same delta on a channel (or none) the per-eigenvalue
decomposition above holds; when agents differ, the channel is checked on the whole network's sampled
closed loop (the state space of all agents, :func:`network_matrix`), and the continuous loci are not
reported.

The incremental law relies on the vehicle's DC gain being 1: with ``M(0) (1 + delta(0)) = 2``
(the paper's ``delta = 1/(s^2 + s + 1)``) the loop ``y -> u = y + ... -> y`` has a gain of 2 at
DC and a real closed-loop root outside the unit circle for every small sigma; the gate refuses it
and names that reason. The setpoint law integrates on the setpoint it last sent, so any positive
DC gain keeps zero steady error (``docs/formation.md``).

``law.force = true`` flies an explicit sigma the gate refuses: the design then carries
``forced`` and a loud warning, and the re-check of a reconfigured topology accepts it too.

The continuous-time certificate of ``docs/formation.md`` is reported beside it: the
incremental law sees the plant ``P = M / (1 - M)``, which has a pole at the origin when
``M(0) = 1``; its characteristic loci ``lambda_i k_j P_j`` are computed with the contour
indented around that pole (:func:`ground_station.analysis.loci.sigma_star`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from importlib import resources
from itertools import pairwise
from pathlib import Path

import numpy as np
from scipy.signal import cont2discrete

from ground_station.analysis.uncertainty import dc_gain, perturbed_models
from ground_station.mission import CHANNELS, Mission, keyed_doc, read_toml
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


#: The law forms that integrate on the setpoint path: ``u = y_hat + sigma K e`` with
#: ``y_hat = P_hat(z) u`` a prediction of the output from the setpoints sent - the last one
#: (setpoint: ``P_hat = z^-1``) or the nominal model's response with the design delay
#: (predictor: ``P_hat = z^-d M_d``).
SETPOINT_FORMS = ("setpoint", "predictor")


def char_poly(md, kd, mu: float, law: str, delay_steps: int, predictor=None) -> np.ndarray:
    """Closed-loop characteristic polynomial in z of one mode (module doc). ``predictor``:
    ``(n_hat, d_hat)`` of ``P_hat`` (with its delay) for the setpoint forms (default for
    ``setpoint``: ``z^-1``)."""
    (nM, dM), (nK, dK) = md, kd
    zd = np.r_[1.0, np.zeros(delay_steps)]
    lhs = np.polymul(zd, np.polymul(dM, dK))
    if law == "incremental":
        return np.polysub(lhs, np.polymul(nM, np.polysub(dK, mu * nK)))
    if law in SETPOINT_FORMS:
        nh, dh = predictor if predictor is not None else (np.ones(1), np.array([1.0, 0.0]))
        return np.polyadd(
            np.polymul(np.polysub(dh, nh), lhs), mu * np.polymul(dh, np.polymul(nM, nK))
        )
    return np.polyadd(lhs, mu * np.polymul(nM, nK))


def law_controller(num, den, law: str, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``K_d`` as the gate's polynomials use it: the ZOH of K, times ``dt`` for the setpoint
    law (whose step per period is ``sigma dt K e``)."""
    nK, dK = _zoh(num, den, dt_s)
    return (nK * dt_s if law == "setpoint" else nK), dK


def law_predictor(law: str, nominal_md, delay_steps: int):
    """``P_hat = (n_hat, d_hat)`` of a setpoint form (None for the others)."""
    if law == "setpoint":
        return np.ones(1), np.array([1.0, 0.0])
    if law == "predictor":
        nM, dM = nominal_md
        return np.asarray(nM, float), np.polymul(dM, np.r_[1.0, np.zeros(delay_steps)])
    return None


def _tf2ss(num, den):
    from scipy.signal import tf2ss

    return tf2ss(np.asarray(num, float), np.asarray(den, float))


def network_matrix(
    L_G, sigma, plants, kd, law: str, delay_steps: int, predictor=None
) -> np.ndarray:
    """State matrix of one channel's sampled closed loop over all agents.

    ``L_G`` (N, N) pinned Laplacian (or a 1 x 1 ``[[mu]]`` for one mode); ``sigma`` (N,) gains;
    ``plants`` N discrete ``(n_M, d_M)`` (ZOH of each agent's perturbed model, without the
    delay), ``kd`` the law's ``K_d`` (:func:`law_controller`), ``predictor`` the setpoint
    forms' ``P_hat`` (:func:`law_predictor`). State: every agent's plant with its
    ``delay_steps`` samples of delay, its K, and (setpoint forms) its predictor."""
    from scipy.linalg import block_diag

    L_G = np.atleast_2d(np.asarray(L_G, float))
    N = L_G.shape[0]
    S = np.diag(np.broadcast_to(np.asarray(sigma, float), (N,)))
    zd = np.r_[1.0, np.zeros(delay_steps)]
    parts = [_tf2ss(nM, np.polymul(dM, zd)) for nM, dM in plants]
    if any(np.any(p[3] != 0) for p in parts):
        raise DesignError("a plant with delay must be strictly proper (no algebraic loop)")
    Ap = block_diag(*[p[0] for p in parts])
    Bp = block_diag(*[p[1] for p in parts])
    Cp = block_diag(*[p[2] for p in parts])
    Ak, Bk, Ck, Dk = _tf2ss(*kd)
    eye = np.eye(N)
    Akb, Bkb, Ckb, dk = np.kron(eye, Ak), np.kron(eye, Bk), np.kron(eye, Ck), float(Dk[0, 0])
    if law in SETPOINT_FORMS:
        Ah, Bh, Ch, Dh = _tf2ss(*(predictor or law_predictor(law, None, delay_steps)))
        if np.any(Dh != 0):
            raise DesignError("the predictor must be strictly proper")
        Ahb, Bhb, Chb = np.kron(eye, Ah), np.kron(eye, Bh), np.kron(eye, Ch)
    else:
        Ahb = Bhb = Chb = np.zeros((0, 0))
    n_p, n_k, n_h = Ap.shape[0], Akb.shape[0], Ahb.shape[0]
    n = n_p + n_k + n_h
    ip, ik, ih = slice(0, n_p), slice(n_p, n_p + n_k), slice(n_p + n_k, n)
    E = np.zeros((N, n))  # e = -L_G y
    E[:, ip] = -L_G @ Cp
    K_out = dk * E
    K_out[:, ik] += Ckb
    U = S @ K_out
    if law == "incremental":
        U[:, ip] += Cp
    elif n_h:
        U[:, ih] += Chb
    A = np.zeros((n, n))
    A[ip, ip] = Ap
    A[ip] += Bp @ U
    A[ik, ik] = Akb
    A[ik] += Bkb @ E
    if n_h:
        A[ih, ih] = Ahb
        A[ih] += Bhb @ U
    return A


class ModeLoop:
    """One channel's sampled loop for one mode ``mu``: its state matrix is affine in mu,
    ``A(mu) = A0 + mu A1`` (:func:`network_matrix` with ``L_G = [[mu]]``), so the scans of
    sigma build it once. Its eigenvalues are better conditioned near z = 1 than the roots of
    the expanded :func:`char_poly`."""

    def __init__(self, md, kd, law: str, delay_steps: int, predictor=None) -> None:
        self.md, self.kd, self.predictor = md, kd, predictor
        self.A0 = network_matrix([[0.0]], 1.0, [md], kd, law, delay_steps, predictor)
        self.A1 = network_matrix([[1.0]], 1.0, [md], kd, law, delay_steps, predictor) - self.A0

    def radius(self, mus) -> float:
        """Largest |z| of the closed-loop poles over the modes ``mus``."""
        return max(float(np.max(np.abs(np.linalg.eigvals(self.A0 + mu * self.A1)))) for mu in mus)


def spectral_radius(mus, md, kd, law: str, delay_steps: int, predictor=None) -> float:
    """Largest |z| of the closed-loop poles over the modes ``mus`` (:class:`ModeLoop`)."""
    return ModeLoop(md, kd, law, delay_steps, predictor).radius(mus)


def _sigma_star(radius) -> float:
    """Largest sigma with ``radius(s) < 1`` for every s in (0, sigma*] (0: none; inf: no bound
    found over :data:`SIGMA_SCAN`)."""
    last = 0.0
    for s in SIGMA_SCAN:
        if radius(s) >= 1.0 - 1e-12:
            if last == 0.0:
                return 0.0
            lo, hi = last, s
            for _ in range(40):
                mid = math.sqrt(lo * hi)
                if radius(mid) < 1.0 - 1e-12:
                    lo = mid
                else:
                    hi = mid
            return lo
        last = s
    return math.inf


def stable_windows(radius) -> list[tuple[float, float]]:
    """The sigma intervals of :data:`SIGMA_SCAN` (to its resolution) where ``radius(s) < 1``."""
    out, start, prev = [], None, None
    for s in SIGMA_SCAN:
        ok = radius(s) < 1.0 - 1e-12
        if ok and start is None:
            start = s
        if not ok and start is not None:
            out.append((float(start), float(prev)))
            start = None
        prev = s
    if start is not None:
        out.append((float(start), math.inf))
    return out


def sigma_star_discrete(lams, md, kd, law: str, delay_steps: int) -> float:
    """Largest sigma with every sigma in (0, sigma*] stable (0: none; inf: no bound found)."""
    lams = np.asarray(lams, float)
    loop = ModeLoop(md, kd, law, delay_steps)
    return _sigma_star(lambda s: loop.radius(s * lams))


def incremental_plant(num, den) -> tuple[np.ndarray, np.ndarray]:
    """``P = M / (1 - M)`` for unit-DC-gain M: a pole exactly at the origin."""
    num = np.asarray(num, float)
    d = np.polysub(np.asarray(den, float), num)
    d[-1] = 0.0  # M(0) = 1: the constant term cancels exactly
    return num, np.trim_zeros(d, "f")


def continuous_plant(num, den, law: str, nominal=None) -> tuple[np.ndarray, np.ndarray]:
    """The plant the law sees in continuous time (no delay): ``M / (1 - M)`` (incremental; a
    pole at the origin when ``M(0) = 1``), ``M / s`` (setpoint), ``M / (1 - M_hat)`` with
    ``M_hat = nominal`` (predictor: the pole at the origin whatever ``M(0)``), ``M``
    (printed)."""
    num, den = np.asarray(num, float), np.asarray(den, float)
    if law == "incremental":
        if abs(dc_gain(num, den) - 1.0) < 1e-9:
            return incremental_plant(num, den)
        return num, np.polysub(den, num)
    if law == "setpoint":
        return num, np.polymul(den, [1.0, 0.0])
    if law == "predictor":
        nh, dh = np.asarray(nominal[0], float), np.asarray(nominal[1], float)
        d1 = np.polysub(dh, nh)
        d1[-1] = 0.0  # M_hat(0) = 1: the pole at the origin is exact
        return np.polymul(num, dh), np.polymul(den, np.trim_zeros(d1, "f"))
    return num, den


@dataclass(frozen=True)
class ChannelDesign:
    channel: str
    k_class: str
    sigma_star: float
    sigma_star_continuous: float | None
    slowest_radius: float
    #: perturbed DC gain over the agents (1 without uncertainty)
    dc_gain_min: float = 1.0
    dc_gain_max: float = 1.0
    #: "per-eigenvalue" (every agent the same model) or "network" (the whole network's state
    #: space: agents carry different deltas)
    method: str = "per-eigenvalue"
    note: str = ""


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
    #: the mission's sysids, in the order of its pinned Laplacian
    agents: tuple[int, ...] = ()
    #: channels whose agents differ: ``{channel: ({agent: M_d}, K_d)}``
    _network: dict = field(default_factory=dict, repr=False)
    #: ``law.force``: flown although the gate refuses, for the reason in ``refusal``
    forced: bool = False
    refusal: str = ""
    #: each ``[[uncertainty]]`` entry with its class-U verdict (eq. 36)
    uncertainty: tuple[dict, ...] = ()
    #: the setpoint forms' ``P_hat`` per channel (:func:`law_predictor`), what the nodes run
    predictors: dict = field(default_factory=dict, repr=False)

    @property
    def settle_estimate_s(self) -> float:
        """2 % settling of the slowest linear mode, ``4 / |ln r| dt``."""
        r = self.slowest_radius
        return math.inf if r >= 1.0 else 4.0 * self.dt_s / -math.log(max(r, 1e-300))

    def radius(
        self, L_G: np.ndarray, sigma: np.ndarray | float | None = None, agents=None
    ) -> float:
        """Largest closed-loop |z| for a pinned Laplacian and per-agent sigma (default all
        :attr:`sigma`); ``agents``: the sysids of L_G's rows (default :attr:`agents`; needed
        when agents carry different deltas)."""
        L_G = np.asarray(L_G, float)
        sig = np.broadcast_to(
            np.asarray(self.sigma if sigma is None else sigma, float), (L_G.shape[0],)
        )
        h = np.sqrt(sig)
        mus = np.linalg.eigvalsh(h[:, None] * L_G * h[None, :])
        r = max((loop.radius(mus) for loop in self._loops.values()), default=0.0)
        if self._network:
            ids = list(self.agents if agents is None else agents)
            for ch, (plants, kd) in self._network.items():
                A = network_matrix(
                    L_G,
                    sig,
                    [plants[a] for a in ids],
                    kd,
                    self.law,
                    self.delay_steps,
                    self.predictors.get(ch),
                )
                r = max(r, float(np.max(np.abs(np.linalg.eigvals(A)))))
        return r

    def check(self, topology: Topology) -> bool:
        """The stability re-check of a topology over its agents with sigma_i > 0 (a forced
        design accepts every connected, pinned topology: its pilot overrode the gate)."""
        from ground_station.analysis.reconfigure import laplacian_of

        members = [a for a in topology.agents if topology.sigma.get(a, 0.0) > 0]
        if not members:
            return False
        L, g = laplacian_of(topology, members)
        if np.linalg.eigvalsh(L + np.diag(g)).min() <= 1e-9:
            return False  # split or unpinned: some agent would not follow the leader
        if self.forced:
            return True
        sig = np.array([topology.sigma[a] for a in members])
        return self.radius(L + np.diag(g), sig, members) < 1.0 - 1e-9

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
            "forced": self.forced,
            **({"refusal": self.refusal} if self.refusal else {}),
            "uncertainty": list(self.uncertainty),
            "channels": {
                ch: {
                    "k_class": c.k_class,
                    "sigma_star": c.sigma_star,
                    "sigma_star_continuous": c.sigma_star_continuous,
                    "dc_gain_min": c.dc_gain_min,
                    "dc_gain_max": c.dc_gain_max,
                    "method": c.method,
                    **({"note": c.note} if c.note else {}),
                }
                for ch, c in self.channels.items()
            },
        }


def _classify(num, den) -> str:
    import control

    from identification.ni_properties import classify

    labels = classify(control.tf(list(num), list(den))).labels
    return labels[0] if labels else "?"


def _continuous_sigma_star(L_G, k, plant) -> tuple[float | None, str]:
    import control

    from ground_station.analysis.loci import PropertyError, sigma_star

    pn, pd = plant
    try:
        return (
            sigma_star(
                L_G,
                control.tf(list(k[0]), list(k[1])),
                control.tf(list(pn), list(pd)),
                allow_integrator=True,
            ).sigma_star,
            "",
        )
    except PropertyError as exc:
        return None, f"no continuous loci certificate: the plant the law sees: {exc}"


def _fmt_windows(wins: list[tuple[float, float]]) -> str:
    return ", ".join(f"[{a:.3g}, {b:.3g}]" for a, b in wins)


def _refusal_no_sigma(mission: Mission, ch: str, radius, dcs: list[float], dt: float) -> str:
    """Why no sigma in (0, s] is stable on channel ``ch`` (``dcs``: its perturbed DC gains)."""
    wins = stable_windows(radius)
    tail = (
        f"; stable only for sigma in {_fmt_windows(wins)} (conditionally: a smaller sigma "
        "destabilizes it)"
        if wins
        else "; no sigma in the scan stabilizes it"
    )
    hi = max(dcs)
    if mission.law == "incremental" and hi > 1.0 + 1e-6:
        return (
            f"law.form = 'incremental' with the mission's uncertainty: channel {ch} has DC gain "
            f"M(0) (1 + delta(0)) = {hi:.3g}, so the loop y -> u = y + sigma K e -> y has gain "
            f"{hi:.3g} > 1 at DC and a real closed-loop root outside the unit circle for every "
            f"small sigma{tail}; the incremental law needs unit DC gain (law.form = 'predictor' or "
            "'setpoint' integrate on the setpoint path and tolerate it)"
        )
    return (
        f"no sigma > 0 stabilizes channel {ch} with this controller and law ({mission.law}) at "
        f"{1.0 / dt:g} Hz{tail}"
    )


def design(mission: Mission, delay_steps: int | None = None) -> Design:
    """sigma for ``mission`` (``auto``: sigma*/gain_margin) and its certificate, on the model
    perturbed by the mission's uncertainty (module doc).

    Raises :class:`DesignError` when no sigma stabilizes the loop or a given sigma is not
    below sigma* (unless ``law.force``: then the design is returned ``forced``).
    Kept in one piece: the gate's checks in the order it makes them, each on the loop the ones
    before built.
    """
    link_delay_s = mission.links.loop_delay_s(mission.sysids)
    if delay_steps is None:
        # the design delay plus the simulated link latency the loop will meet (telemetry
        # down, neighbour outputs over zenoh, setpoints up: latency + jitter)
        delay_steps = max(1, round((mission.delay_s + link_delay_s) / mission.control_period_s))
    source = mission.model or str(builtin_model_path())
    model = load_model(source)
    per_agent = perturbed_models(model, mission.uncertainty, mission.sysids)
    dt = mission.control_period_s
    law = mission.law
    ids = list(mission.sysids)
    L_G = mission.pinned_laplacian()
    lams = np.linalg.eigvalsh(L_G)
    loops, network, found, radius_fns, predictors = {}, {}, {}, {}, {}
    for ch in CHANNELS:
        kn, kdn = mission.controller[ch]
        kd = law_controller(kn, kdn, law, dt)
        pred = law_predictor(law, _zoh(*model[ch], dt), delay_steps)
        if pred is not None:
            predictors[ch] = pred
        models = per_agent[ch]
        first = models[ids[0]]
        same = all(
            np.array_equal(models[a][0], first[0]) and np.array_equal(models[a][1], first[1])
            for a in ids
        )
        dcs = [dc_gain(*models[a]) for a in ids]
        if same:
            loops[ch] = ModeLoop(_zoh(*first, dt), kd, law, delay_steps, pred)

            def rad(s, loop=loops[ch]):
                return loop.radius(s * lams)

            s_ct, note = _continuous_sigma_star(
                L_G, (kn, kdn), continuous_plant(*first, law, model[ch])
            )
            method = "per-eigenvalue"
        else:
            network[ch] = ({a: _zoh(*models[a], dt) for a in ids}, kd)

            A0 = network_matrix(
                L_G, 0.0, [network[ch][0][a] for a in ids], kd, law, delay_steps, pred
            )
            A1 = (
                network_matrix(
                    L_G, 1.0, [network[ch][0][a] for a in ids], kd, law, delay_steps, pred
                )
                - A0
            )

            def rad(s, A0=A0, A1=A1):  # affine in a common sigma
                return float(np.max(np.abs(np.linalg.eigvals(A0 + s * A1))))

            s_ct, method = None, "network"
            note = (
                "agents carry different deltas: checked on the whole network's sampled closed "
                "loop (no per-eigenvalue decomposition, no continuous loci)"
            )
        radius_fns[ch] = rad
        found[ch] = dict(
            k_class=_classify(kn, kdn),
            sigma_star=_sigma_star(rad),
            sigma_star_continuous=s_ct,
            dc_gain_min=min(dcs),
            dc_gain_max=max(dcs),
            method=method,
            note=note,
        )
    limiting = min(CHANNELS, key=lambda c: found[c]["sigma_star"])
    s_star = found[limiting]["sigma_star"]
    refusal = ""
    if s_star == 0.0:
        refusal = _refusal_no_sigma(
            mission,
            limiting,
            radius_fns[limiting],
            [found[limiting]["dc_gain_min"], found[limiting]["dc_gain_max"]],
            dt,
        )
    if mission.sigma == "auto":
        if refusal:
            raise DesignError(refusal)
        if math.isinf(s_star):
            raise DesignError("sigma* is unbounded: give law.sigma explicitly")
        sigma = s_star / mission.gain_margin
    else:
        sigma = float(mission.sigma)
        if not refusal and sigma >= s_star:
            refusal = (
                f"law.sigma = {sigma:g} is not below sigma* = {s_star:.4g} "
                f"(channel {limiting}) with a loop delay of {delay_steps * dt * 1e3:.0f} ms"
                + (f" ({link_delay_s * 1e3:.0f} ms of it link latency)" if link_delay_s else "")
                + ": the formation would be unstable (delay margin too small)"
            )
        if refusal and not mission.force:
            raise DesignError(refusal + " (law.force = true flies it anyway)")
    radii = {ch: radius_fns[ch](sigma) for ch in CHANNELS}
    chans = {ch: ChannelDesign(ch, slowest_radius=radii[ch], **found[ch]) for ch in CHANNELS}
    unc = tuple(
        {**keyed_doc(u, "uncertainty[]"), "class_u": u.class_u.to_dict()}
        for u in mission.uncertainty
    )
    d = Design(
        law,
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
        agents=tuple(ids),
        _network=network,
        forced=bool(refusal),
        refusal=refusal,
        uncertainty=unc,
        predictors=predictors,
    )
    return replace(d, warnings=_warnings(mission, d))


def _warnings(mission: Mission, d: Design) -> tuple[str, ...]:
    """What the pilot should hear before take-off: the loop is stable, but slow or close; a
    forced sigma; a steady error the law cannot remove; a delta outside the class U."""
    out = []
    if d.forced:
        out.append(
            f"FORCED (law.force = true): sigma = {d.sigma:g} flies although the design gate "
            f"refuses it: {d.refusal}. The formation may diverge; the supervisor's hold is the "
            "only safeguard"
        )
    for k, u in enumerate(mission.uncertainty):
        cu = u.class_u
        if not cu.in_u:
            out.append(
                f"uncertainty[{k}]: delta is not in the class U of eq. 36 ({cu.reason}): "
                "Theorem 3 does not cover it; the gate checks the perturbed loop itself"
            )
    if d.law == "incremental":
        for ch, c in d.channels.items():
            off = max(abs(c.dc_gain_min - 1.0), abs(c.dc_gain_max - 1.0))
            if off > 1e-6 and c.sigma_star > 0:
                out.append(
                    f"channel {ch}: DC gain {c.dc_gain_min:.3g}..{c.dc_gain_max:.3g} with the "
                    "mission's uncertainty: the incremental law leaves a steady formation error "
                    "(it needs unit DC gain); law.form = 'predictor' removes it"
                )
    if d.link_delay_s > 0:
        out.append(
            f"link latency adds {d.link_delay_s * 1e3:.0f} ms to the loop delay "
            f"({d.delay_steps} periods in all): sigma* is {d.sigma_star:.3g}"
        )
    times = [t for t, _ in mission.formation] + [mission.duration_s]
    shortest = min((b - a for a, b in pairwise(times)), default=math.inf)
    if not d.forced and d.settle_estimate_s > shortest:
        out.append(
            f"delay margin too small for the mission: the slowest linear mode settles in "
            f"{d.settle_estimate_s:.0f} s, longer than the shortest formation phase "
            f"({shortest:g} s)"
        )
    return tuple(out)
