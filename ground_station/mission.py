"""Mission files (TOML): agents, graph, pinning, reference and formation schedules, controller.

Every key is checked: an unknown key, a wrong type, a disconnected graph, no pinned agent or a
formation that puts two agents at one point is a :class:`MissionError` naming the field, raised
before anything takes off. :func:`default_mission` is the built-in mission: the paper's
six-agent case study adapted to the SITL (``docs/formation.md`` will say how).

Every key - name, type, range, unit, default, meaning - is declared once, in
:data:`ground_station.mission_keys.KEYS`: the parser takes the keys each table allows, the
defaults and the checks of plain values from there, the writer (:func:`mission_doc`) the keys
that map to one attribute, and ``docs/mission-file.md`` is written from it.

Times are mission time: simulation seconds since the formation flight started (after every
vehicle has taken off).
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ground_station.analysis.loci import GraphError, laplacian_from_adjacency, pinned_laplacian
from ground_station.analysis.reconfigure import respaced_offsets
from ground_station.analysis.uncertainty import Uncertainty, UncertaintyError, parse_uncertainty
from ground_station.mission_keys import (
    BY_NAME,
    KEYS,
    TURBULENCE_MODELS,
    WIND_SEED_MAX,
    children,
    default,
    get,
    param_range,
    range_text,
    value,
    value_number,
)
from tiltswarm.impair import LinkPlan, LinkSpecError
from tiltswarm.swarm_keys import Topology

NO_IMPAIRMENT = LinkPlan()

CHANNELS = ("x", "y", "z", "phi", "theta", "psi")
TOP_KEYS = children("")
MIN_SEPARATION_M = 0.5
#: Largest step of the incremental law ahead of the measurement (m, m, m, rad, rad, rad):
#: inside the SITL's near-linear range (DESIGN.md: errors well under k / lambda^2 = 0.5 m).
DEFAULT_MAX_INCREMENT = (0.4, 0.4, 0.4, 0.2, 0.2, 0.2)
#: Loop delay the design allows for beyond the identified model [s]: one control period of
#: telemetry / link latency plus the lag the second-order model leaves out (rotor and servo
#: lag, estimator); measured on the SITL in docs/formation.md.
DEFAULT_DESIGN_DELAY_S = default("law.delay_s")
#: The setpoint law's default step clip, as a rate (m/s, m/s, m/s, rad/s, rad/s, rad/s): above
#: the SMC's terminal speed (0.71 m/s), so the clip binds only where the vehicle cannot follow.
DEFAULT_SETPOINT_RATE = (1.0, 1.0, 1.0, 0.5, 0.5, 0.5)
WIND_STEADY = ("SIM_WIND_N", "SIM_WIND_E", "SIM_WIND_D")


class MissionError(ValueError):
    """A mission file that cannot be flown; the message names the field."""


@dataclass(frozen=True)
class Agent:
    sysid: int
    mavlink: str
    start: tuple[float, float]
    #: this vehicle's ``SIM_`` / ``SENS_`` parameters, ``(name, value)`` in the file's order
    params: tuple[tuple[str, float], ...] = ()


@dataclass(frozen=True)
class Wind:
    """``[wind]``: steady wind, 1-cosine gusts along it, Dryden turbulence (every vehicle)."""

    steady_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_m_s: float = 0.0
    gust_interval_s: float = 10.0
    gust_duration_s: float = 2.0
    turbulence: str = "none"
    turbulence_m_s: float = 0.0
    turbulence_length_m: float = 20.0
    seed: int | None = None

    @property
    def random(self) -> bool:
        """Gusts or turbulence: a random process (needs a seed to repeat)."""
        return self.gust_m_s > 0 or self.turbulence != "none"

    def vehicle_params(self, sysid: int) -> list[tuple[str, float]]:
        """``(name, value)`` of the vehicle parameters for agent ``sysid``."""
        out = list(zip(WIND_STEADY, self.steady_ned_m_s, strict=True))
        if self.gust_m_s > 0:
            out += [
                ("SIM_WIND_GUST", self.gust_m_s),
                ("SIM_WIND_GUST_T", self.gust_interval_s),
                ("SIM_WIND_GUST_DUR", self.gust_duration_s),
            ]
        if self.turbulence != "none":
            out += [
                ("SIM_WIND_TURB", self.turbulence_m_s),
                ("SIM_WIND_TURB_L", self.turbulence_length_m),
            ]
        if self.seed is not None and self.random:
            out.append(("SIM_WIND_SEED", self.seed * 1000 + sysid))
        return out


@dataclass(frozen=True)
class Fault:
    t_s: float
    agent: int
    kind: str
    instance: int = 1
    duration_s: float = 0.0


@dataclass(frozen=True)
class Mission:
    name: str
    swarm: str
    control_rate_hz: float
    law: str
    sigma: float | str
    gain_margin: float
    controller: dict[str, tuple[tuple[float, ...], tuple[float, ...]]]
    agents: tuple[Agent, ...]
    edges: tuple[tuple[int, int, float], ...]
    pinning: dict[int, float]
    reference: tuple[tuple[float, tuple[float, ...]], ...]
    formation: tuple[tuple[float, dict[int, tuple[float, ...]]], ...]
    heartbeat_rate_hz: float = default("health.heartbeat_rate_hz")
    missed_heartbeats: int = default("health.missed_heartbeats")
    faults: tuple[Fault, ...] = ()
    duration_s: float = 40.0
    model: str | None = None
    max_increment: tuple[float, ...] = DEFAULT_MAX_INCREMENT
    delay_s: float = DEFAULT_DESIGN_DELAY_S
    connect_timeout_s: float = default("health.connect_timeout_s")
    formation_names: tuple[str, ...] = ()
    links: LinkPlan = NO_IMPAIRMENT
    uncertainty: tuple[Uncertainty, ...] = ()
    wind: Wind | None = None
    force: bool = default("law.force")  # fly a sigma the design gate refuses (gate.py warns)

    @property
    def heartbeat_window_s(self) -> float:
        """An agent whose vehicle sent no HEARTBEAT for this long is lost."""
        return self.missed_heartbeats / self.heartbeat_rate_hz

    @property
    def formation_steps(self) -> list[tuple[float, str]]:
        """``(t_s, name)`` of every formation step, in mission time."""
        return [(t, n) for (t, _), n in zip(self.formation, self.formation_names, strict=True)]

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_rate_hz

    @property
    def takeoff_altitude_m(self) -> float:
        return max(0.5, -self.reference[0][1][2])

    def formation_index(self, t_s: float) -> int:
        k = 0
        for i, (t0, _) in enumerate(self.formation):
            if t_s >= t0:
                k = i
        return k

    @property
    def sysids(self) -> list[int]:
        return [a.sysid for a in self.agents]

    def reference_at(self, t_s: float) -> tuple[float, ...]:
        r = self.reference[0][1]
        for t0, v in self.reference:
            if t_s >= t0:
                r = v
        return r

    def offsets_at(self, t_s: float) -> dict[int, tuple[float, ...]]:
        h = self.formation[0][1]
        for t0, v in self.formation:
            if t_s >= t0:
                h = v
        return h

    def pinned_laplacian(self) -> np.ndarray:
        ids = self.sysids
        idx = {a: k for k, a in enumerate(ids)}
        A = np.zeros((len(ids), len(ids)))
        for i, j, w in self.edges:
            A[idx[i], idx[j]] = A[idx[j], idx[i]] = w
        return pinned_laplacian(
            laplacian_from_adjacency(A), [self.pinning.get(a, 0.0) for a in ids]
        )


def _num(v, where: str, positive: bool = False) -> float:
    return value_number(v, where, MissionError, positive)


def _vec(v, n: int, where: str) -> tuple[float, ...]:
    if not isinstance(v, list) or len(v) != n:
        raise MissionError(f"{where}: expected a list of {n} numbers, got {v!r}")
    return tuple(_num(x, f"{where}[{k}]") for k, x in enumerate(v))


def _table(d, where: str, allowed: set[str]) -> dict:
    if not isinstance(d, dict):
        raise MissionError(f"{where}: expected a table")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise MissionError(
            f"{where}: unknown key {unknown[0]!r} (allowed: {', '.join(sorted(allowed))})"
        )
    return d


def _param_specs() -> dict:
    from onboard.params import ONBOARD_SPECS
    from sitl.params import SENS_SPECS, SIM_SPECS

    smc = [s for s in ONBOARD_SPECS if s.name.startswith("SMC_")]  # the controller's gains too
    return {s.name: s for s in (*SIM_SPECS, *SENS_SPECS, *smc)}


def _agent_params(raw, where: str, specs: dict) -> tuple[tuple[str, float], ...]:
    """An agent's ``params`` table checked against sitl/params.py (names, ranges, integers)."""
    if not isinstance(raw, dict):
        raise MissionError(f"{where}: expected a table of SIM_ / SENS_ / SMC_ parameters")
    out = []
    for name, v in raw.items():
        spec = specs.get(name)
        if spec is None:
            raise MissionError(
                f"{where}.{name}: not a SIM_ / SENS_ / SMC_ parameter of the vehicle"
                " (sitl/params.py, onboard/params.py)"
            )
        rng = range_text(spec.minimum, spec.maximum, spec.unit)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MissionError(f"{where}.{name}: {rng}, got {v!r}")
        if not spec.minimum <= v <= spec.maximum:
            raise MissionError(f"{where}.{name}: {rng}, got {v:g}")
        if spec.integer and v != int(v):
            raise MissionError(f"{where}.{name}: an integer {rng}, got {v!r}")
        out.append((name, int(v) if spec.integer else float(v)))
    return tuple(out)


def _wind(raw, specs: dict) -> Wind:
    w = _table(raw, "wind", children("wind"))

    def ranged(k, dflt: float) -> float:
        lo, hi, unit = param_range(k)
        v = w.get(k.leaf, dflt)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MissionError(f"{k.name}: {range_text(lo, hi, unit)}, got {v!r}")
        if not lo <= v <= hi:
            raise MissionError(f"{k.name}: {range_text(lo, hi, unit)}, got {v:g}")
        return float(v)

    steady = w.get("steady_ned_m_s", [0.0, 0.0, 0.0])
    if not isinstance(steady, list) or len(steady) != 3:
        raise MissionError(
            f"wind.steady_ned_m_s: expected [north, east, down] in m/s, got {steady!r}"
        )
    ned = []
    for k, (name, v) in enumerate(zip(WIND_STEADY, steady, strict=True)):
        spec = specs[name]
        rng = range_text(spec.minimum, spec.maximum, spec.unit)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise MissionError(f"wind.steady_ned_m_s[{k}]: {rng}, got {v!r}")
        if not spec.minimum <= v <= spec.maximum:
            raise MissionError(f"wind.steady_ned_m_s[{k}]: {rng}, got {v:g}")
        ned.append(float(v))
    dflt = Wind()
    vals = {k.leaf: ranged(k, getattr(dflt, k.leaf)) for k in KEYS if k.param is not None}
    turb = w.get("turbulence", "none")
    if turb not in TURBULENCE_MODELS:
        raise MissionError(f"wind.turbulence: one of {', '.join(TURBULENCE_MODELS)}, got {turb!r}")
    if turb == "none" and vals["turbulence_m_s"] > 0:
        raise MissionError('wind.turbulence_m_s: 0 with turbulence = "none" (name the model)')
    if turb != "none" and not vals["turbulence_m_s"] > 0:
        hi = param_range(BY_NAME["wind.turbulence_m_s"])[1]
        raise MissionError(
            "wind.turbulence_m_s: the intensity (1 sigma), "
            f">0..{hi:g} m/s with turbulence = {turb!r}, got {vals['turbulence_m_s']:g}"
        )
    seed = w.get("seed")
    if seed is not None and (
        isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= WIND_SEED_MAX
    ):
        raise MissionError(f"wind.seed: an integer 0..{WIND_SEED_MAX}, got {seed!r}")
    return Wind(steady_ned_m_s=tuple(ned), turbulence=turb, seed=seed, **vals)


def check_clock(mission: Mission, clock: str) -> None:
    """What only the clock decides, before anything starts: under ``lockstep`` a flight must
    repeat, so gusts or turbulence need ``wind.seed``."""
    w = mission.wind
    if clock.split(":")[0] == "lockstep" and w is not None and w.random and w.seed is None:
        what = "gusts" if w.gust_m_s > 0 else f"{w.turbulence} turbulence"
        raise MissionError(
            f"wind.seed: an integer 0..{WIND_SEED_MAX} is required for {what} under "
            "--clock lockstep (the same seed gives the same flight)"
        )


def _plain_keys(table: dict, parent: str, skip: tuple[str, ...] = ()) -> dict:
    """Every key of ``parent`` that is one plain value of the mission (its attribute, from the
    key table), checked and with its default: ``{attribute: value}``."""
    return {
        k.attr: get(table, k.name, error=MissionError)
        for k in KEYS
        if k.parent == parent
        and k.attr is not None
        and k.type not in ("table", "tables")
        and k.leaf not in skip
    }


def _law(doc: dict) -> dict:
    """``[law]`` and the control rate, as the :class:`Mission` fields they fill: the plain keys
    from the key table, the clip's default (it depends on the form and the rate) and the model
    path here."""
    law_t = _table(doc.get("law", {}), "law", children("law"))
    out = _plain_keys(law_t, "law", skip=("max_increment", "model"))
    rate = get(doc, "control_rate_hz", error=MissionError)
    default_inc = (
        [v / rate for v in DEFAULT_SETPOINT_RATE]
        if out["law"] == "setpoint"
        else list(DEFAULT_MAX_INCREMENT)
    )
    max_inc = value(
        "law.max_increment", law_t.get("max_increment", default_inc), error=MissionError
    )
    if not all(v > 0 for v in max_inc):
        raise MissionError("law.max_increment: every entry must be positive")
    model = law_t.get("model")
    if model is not None and (not isinstance(model, str) or not model):
        raise MissionError(f"law.model: expected a MODEL.toml path, got {model!r}")
    return {**out, "control_rate_hz": rate, "model": model, "max_increment": max_inc}


def _controller(doc: dict) -> dict:
    """``[controller]``: every channel's K(s), proper and stable."""
    ctl = _table(doc.get("controller", {}), "controller", set(CHANNELS))  # controller.<channel>
    controller = {}
    for ch in CHANNELS:
        if ch not in ctl:
            raise MissionError(f"controller.{ch}: missing (need num and den for every channel)")
        k = _table(ctl[ch], f"controller.{ch}", children("controller.<channel>"))
        for key in ("num", "den"):
            if not isinstance(k.get(key), list) or not k[key]:
                raise MissionError(f"controller.{ch}.{key}: expected a non-empty list of numbers")
        num = tuple(_num(x, f"controller.{ch}.num") for x in k["num"])
        den = tuple(_num(x, f"controller.{ch}.den") for x in k["den"])
        if len(num) > len(den):
            raise MissionError(f"controller.{ch}: improper (numerator longer than denominator)")
        if np.any(np.roots(den).real >= 0) if len(den) > 1 else den[0] == 0:
            raise MissionError(f"controller.{ch}: not stable (den roots {np.roots(den).tolist()})")
        controller[ch] = (num, den)
    return controller


def _agents(doc: dict, specs: dict) -> list[Agent]:
    """``[[agents]]``: at least one, no two with one sysid."""
    E = MissionError
    agents_raw = doc.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise MissionError("agents: expected at least one [[agents]] entry")
    agents = []
    for k, a in enumerate(agents_raw):
        a = _table(a, f"agents[{k}]", children("agents[]"))
        sid = value("agents[].sysid", a.get("sysid"), f"agents[{k}].sysid", E)
        url = a.get("mavlink", f"udpout:127.0.0.1:{14540 + sid}")
        url = value("agents[].mavlink", url, f"agents[{k}].mavlink", E)
        params = _agent_params(a.get("params", {}), f"agents[{k}] (sysid {sid}).params", specs)
        if "wind" in doc:
            taken = [n for n, _ in params if n.startswith("SIM_WIND")]
            if taken:
                raise MissionError(
                    f"agents[{k}] (sysid {sid}).params.{taken[0]}: set by [wind] for every agent"
                )
        start = get(a, "agents[].start", f"agents[{k}].start", E)
        start = tuple(start) if start is not None else (0.0, 0.0)
        agents.append(Agent(sid, url, start, params))
    ids = [a.sysid for a in agents]
    if len(set(ids)) != len(ids):
        raise MissionError("agents: two agents share a sysid")
    return agents


def _graph(doc: dict, ids: list[int]) -> tuple[list, dict]:
    """``[graph]``: edges between mission agents, and the pinning gains."""
    graph = _table(doc.get("graph", {}), "graph", children("graph"))
    edges = []
    for k, e in enumerate(graph.get("edges", [])):
        if not isinstance(e, list) or len(e) != 3:
            raise MissionError(f"graph.edges[{k}]: expected [agent, agent, weight]")
        i, j = e[0], e[1]
        if i not in ids or j not in ids or i == j:
            raise MissionError(f"graph.edges[{k}]: {i}-{j} does not join two mission agents")
        edges.append((int(i), int(j), _num(e[2], f"graph.edges[{k}] weight", positive=True)))
    pins = {}
    for key, g in _table(graph.get("pinning", {}), "graph.pinning", {str(i) for i in ids}).items():
        pins[int(key)] = _num(g, f"graph.pinning.{key}")
    return edges, pins


def _reference(doc: dict) -> list:
    """``[[reference]]``: at least one step."""
    E = MissionError
    ref = []
    for k, r in enumerate(doc.get("reference", [])):
        r = _table(r, f"reference[{k}]", children("reference[]"))
        ref.append(
            (
                value("reference[].t", r.get("t"), f"reference[{k}].t", E),
                value("reference[].r", r.get("r"), f"reference[{k}].r", E),
            )
        )
    if not ref:
        raise MissionError("reference: at least one [[reference]] step")
    return ref


def _formations(doc: dict, ids: list[int]) -> list:
    """``[[formation]]``: at least one step, every agent an offset, none two within
    :data:`MIN_SEPARATION_M`; in time order."""
    E = MissionError
    forms = []
    for k, f in enumerate(doc.get("formation", [])):
        f = _table(f, f"formation[{k}]", children("formation[]"))
        offs = _table(f.get("offsets"), f"formation[{k}].offsets", {str(i) for i in ids})
        h = {int(a): _vec(v, 6, f"formation[{k}].offsets.{a}") for a, v in offs.items()}
        missing = [a for a in ids if a not in h]
        if missing:
            raise MissionError(f"formation[{k}].offsets: no offset for agent {missing[0]}")
        pts = [np.array(h[a][:3]) for a in ids]
        for p in range(len(pts)):
            for q in range(p + 1, len(pts)):
                if np.linalg.norm(pts[p] - pts[q]) < MIN_SEPARATION_M:
                    raise MissionError(
                        f"formation[{k}]: agents {ids[p]} and {ids[q]} would be "
                        f"{np.linalg.norm(pts[p] - pts[q]):.2f} m apart "
                        f"(< {MIN_SEPARATION_M} m)"
                    )
        name = value("formation[].name", f.get("name", f"formation {k}"), f"formation[{k}].name", E)
        forms.append((value("formation[].t", f.get("t"), f"formation[{k}].t", E), h, name))
    if not forms:
        raise MissionError("formation: at least one [[formation]] step")
    forms.sort(key=lambda x: x[0])
    return forms


def _health(doc: dict) -> dict:
    """``[health]``, as the :class:`Mission` fields it fills (all plain keys)."""
    return _plain_keys(_table(doc.get("health", {}), "health", children("health")), "health")


def _faults(doc: dict, ids: list[int]) -> list[Fault]:
    """``[[faults]]``: on mission agents, a link cut with a duration."""
    E = MissionError
    faults = []
    for k, f in enumerate(doc.get("faults", [])):
        w = f"faults[{k}]"
        f = _table(f, w, children("faults[]"))
        if isinstance(f.get("agent"), bool) or f.get("agent") not in ids:
            raise MissionError(f"{w}.agent: {f.get('agent')!r} is not a mission agent")
        kind = value("faults[].kind", f.get("kind"), f"{w}.kind", E)
        inst = get(f, "faults[].instance", f"{w}.instance", E)
        dur = get(f, "faults[].duration_s", f"{w}.duration_s", E)
        if dur < 0 or (kind == "link" and dur <= 0):
            raise MissionError(f"{w}.duration_s: must be positive for a link cut")
        t_f = value("faults[].t", f.get("t"), f"{w}.t", E)
        faults.append(Fault(t_f, int(f["agent"]), kind, int(inst), dur))
    return faults


def parse_mission(doc: dict, source: str = "mission") -> Mission:
    """Validate a decoded TOML document (the keys: :mod:`ground_station.mission_keys`); the
    first thing wrong is a :class:`MissionError` naming its key."""
    E = MissionError
    _table(doc, source, TOP_KEYS)
    law = _law(doc)
    controller = _controller(doc)
    specs = _param_specs()
    agents = _agents(doc, specs)
    ids = [a.sysid for a in agents]
    edges, pins = _graph(doc, ids)
    ref = _reference(doc)
    forms = _formations(doc, ids)
    health = _health(doc)
    faults = _faults(doc, ids)
    last = max([forms[-1][0], *(t for t, _ in ref), *(f.t_s for f in faults)])
    duration = value("duration_s", doc.get("duration_s", last + 20.0), error=E)
    swarm = doc.get("swarm", default("swarm"))
    if not isinstance(swarm, str) or not swarm or "/" in swarm:
        raise MissionError(f"swarm: a non-empty name without '/', got {swarm!r}")
    links = doc.get("links", {})
    if not isinstance(links, dict):
        raise MissionError("links: expected a table")
    try:
        plan = LinkPlan.from_mapping(links, ids)
    except LinkSpecError as exc:
        raise MissionError(str(exc)) from None
    try:
        unc = parse_uncertainty(doc.get("uncertainty", []), ids, children("uncertainty[]"))
    except UncertaintyError as exc:
        raise MissionError(str(exc)) from None
    wind = _wind(doc["wind"], specs) if "wind" in doc else None
    m = Mission(
        name=str(doc.get("name", source)),
        swarm=swarm,
        controller=controller,
        agents=tuple(agents),
        edges=tuple(edges),
        pinning=pins,
        reference=tuple(sorted(ref)),
        formation=tuple((t, h) for t, h, _ in forms),
        faults=tuple(sorted(faults, key=lambda f: f.t_s)),
        duration_s=duration,
        formation_names=tuple(n for _, _, n in forms),
        links=plan,
        uncertainty=unc,
        wind=wind,
        **law,
        **health,
    )
    try:
        m.pinned_laplacian()
    except GraphError as exc:
        raise MissionError(f"graph: {exc}") from None
    return m


def read_toml(path: Path | str, error: type[Exception], what: str = "file") -> dict:
    """A TOML document; ``error`` names the file and what is wrong with it."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise error(f"{p}: no such {what}") from None
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{p}: not valid TOML: {exc}") from None


def load_mission(path: Path | str) -> Mission:
    p = Path(path)
    m = parse_mission(read_toml(p, MissionError), p.name)
    if m.model is not None and not Path(m.model).is_absolute():
        from dataclasses import replace

        m = replace(m, model=str((p.parent / m.model).resolve()))
    return m


def default_mission_doc() -> dict:
    """The paper's case study adapted to the SITL: six agents, the graph of eq. (38) with agent
    1 pinned, the diamond then the triangle of Section 7.1 at 10 s with the leader switch
    (x-y offsets first), then, as in Section 7.3, a hardware fault on agent 4 at 25 s (its
    state estimate freezes: the vehicle detects it in 0.2 s and descends blind) and the other
    five re-form; at 36 s the same triangle with attitude offsets, the "tilted triangle": the
    paper's pattern of the diamond (phi_i = gamma sin a_i, theta_i = gamma cos a_i) scaled from
    gamma = 2 rad, infeasible on an airframe, to 0.15 rad - each agent holds its slot rolled and
    pitched by up to 0.15 rad, what the tilting rotors allow and a quadrotor cannot (the
    allocator holds 0.3 rad of roll or pitch before a tilt servo reaches its limit:
    docs/formation.md); 52 s in all. (A stuck tilt servo, the first choice of fault, is benign
    at the hover tilt and was noticed onboard after 1.5 s in one run, 7 s in another and not at
    all in a third.) The vehicles take off from a 3 m circle around the diamond, so the
    formation law brings them in. Controller: the SPR lag k(s) = (s + 3) / (s + 1) on every
    channel, sigma from the SITL model (docs/formation.md).
    """
    from ground_station.analysis.paper_case import GAMMA_M, L_PAPER, offsets

    n = L_PAPER.shape[0]
    edges = [[i + 1, j + 1, 1.0] for i in range(n) for j in range(i + 1, n) if L_PAPER[i, j] < 0]

    def xy_only(h):  # the paper's formation with its attitude offsets dropped
        return {str(i + 1): [float(h[i, 0]), float(h[i, 1]), 0.0, 0.0, 0.0, 0.0] for i in range(n)}

    diamond, triangle = xy_only(offsets(0)), xy_only(offsets(1))
    att = offsets(0)[:, 3:5] * (TILTED_ATTITUDE_RAD / GAMMA_M)  # the diamond's roll, pitch
    tilted = {
        a: [*h[:3], *(round(float(v), 6) for v in att[int(a) - 1]), 0.0]
        for a, h in triangle.items()
    }
    k = {"num": [1.0, 3.0], "den": [1.0, 1.0]}
    starts = []
    for i in range(n):
        a = math.atan2(diamond[str(i + 1)][1], diamond[str(i + 1)][0])
        starts.append([round(3.0 * math.cos(a), 3), round(3.0 * math.sin(a), 3)])
    return {
        "name": "paper case study on the SITL",
        "duration_s": 52.0,
        "law": {"form": "incremental", "sigma": "auto", "gain_margin": 2.0},
        "controller": dict.fromkeys(CHANNELS, k),
        "agents": [{"sysid": i + 1, "start": starts[i]} for i in range(n)],
        "graph": {"edges": edges, "pinning": {"1": 1.0}},
        "reference": [
            {"t": 0.0, "r": [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]},
            {"t": 10.0, "r": [-1.0, 2.0, -3.0, 0.0, 0.0, 0.0]},
        ],
        "formation": [
            {"t": 0.0, "name": "diamond", "offsets": diamond},
            {"t": 10.0, "name": "triangle", "offsets": triangle},
            {"t": 36.0, "name": "tilted triangle", "offsets": tilted},
        ],
        "health": {"heartbeat_rate_hz": 10.0, "missed_heartbeats": 3},
        "faults": [{"t": 25.0, "agent": 4, "kind": "sensor"}],
    }


#: The built-in mission's attitude offsets: the largest roll / pitch of its tilted triangle
#: [rad] (half of the 0.3 rad the allocator holds without saturating, docs/formation.md).
TILTED_ATTITUDE_RAD = 0.15


def default_mission() -> Mission:
    return parse_mission(default_mission_doc(), "built-in")


def _spec_doc(spec) -> dict:
    d = spec.to_dict()
    if d["burst"] is None:
        del d["burst"]
    return d


def _toml_value(v):
    if isinstance(v, tuple) and v and all(isinstance(x, tuple) and len(x) == 2 for x in v):
        return dict(v)  # (name, value) pairs: a table
    return list(v) if isinstance(v, tuple) else v


def keyed_doc(obj, parent: str) -> dict:
    """The keys of table ``parent`` that hold one attribute of ``obj`` (the mission, or an item
    of an array of tables), from the key table; None and an empty table are left out."""
    out = {}
    for k in KEYS:
        if k.parent != parent or k.attr is None or k.type == "tables":
            continue
        v = _toml_value(getattr(obj, k.attr))
        if v is None or (k.type == "table" and not v):
            continue
        out[k.leaf] = v
    return out


def mission_doc(m: Mission) -> dict:
    """The mission file of ``m`` (a TOML document :func:`parse_mission` reads back into an
    equal mission): what ``tiltswarm up`` hands the ground-station processes it starts. The
    keys that are one attribute each come from the key table; the rest are built here."""
    doc = {
        **keyed_doc(m, ""),
        "law": keyed_doc(m, "law"),
        "controller": {c: {"num": list(n), "den": list(d)} for c, (n, d) in m.controller.items()},
        "agents": [keyed_doc(a, "agents[]") for a in m.agents],
        "graph": {
            "edges": [[i, j, w] for i, j, w in m.edges],
            "pinning": {str(a): g for a, g in m.pinning.items()},
        },
        "reference": [{"t": t, "r": list(r)} for t, r in m.reference],
        "formation": [
            {"t": t, "name": name, "offsets": {str(a): list(h) for a, h in offs.items()}}
            for (t, offs), name in zip(m.formation, m.formation_names, strict=True)
        ],
        "health": keyed_doc(m, "health"),
        "faults": [keyed_doc(f, "faults[]") for f in m.faults],
        "links": {
            "seed": m.links.seed,
            "mavlink": _spec_doc(m.links.mavlink),
            "zenoh": _spec_doc(m.links.zenoh),
            "agent": {str(a): _spec_doc(s) for a, s in m.links.agent.items()},
            "partition": [
                {"t": p.t_s, "duration_s": p.duration_s, "groups": [sorted(g) for g in p.groups]}
                for p in m.links.partitions
            ],
        },
    }
    if m.uncertainty:
        doc["uncertainty"] = [keyed_doc(u, "uncertainty[]") for u in m.uncertainty]
    if m.wind is not None:
        doc["wind"] = keyed_doc(m.wind, "wind")
    return doc


def write_mission(m: Mission, path: Path | str) -> Path:
    """``m`` as a mission file (:func:`mission_doc`)."""
    import tomli_w

    p = Path(path)
    p.write_text(tomli_w.dumps(mission_doc(m)))
    return p


def mission_hash(m: Mission) -> str:
    """What every ground-station process of one mission must agree on, as 12 hex digits: the
    whole mission but the vehicles' MAVLink URLs (each host names its own vehicles' links)."""
    import hashlib

    import orjson

    doc = mission_doc(m)
    for a in doc["agents"]:
        del a["mavlink"]
    return hashlib.sha256(orjson.dumps(doc, option=orjson.OPT_SORT_KEYS)).hexdigest()[:12]


def offsets_for(mission: Mission, t_s: float, topology: Topology) -> dict[int, tuple[float, ...]]:
    """Formation offsets at mission time ``t_s`` for the agents the topology flies (sigma > 0):
    the mission's own offsets when every agent flies, else re-spaced (reconfigure module)."""
    template = mission.offsets_at(t_s)
    flying = [a for a in topology.agents if topology.sigma.get(a, 0.0) > 0]
    if len(flying) == len(mission.sysids) or not flying:
        return dict(template)
    out = dict(template)
    out.update(respaced_offsets(flying, template))
    return out
