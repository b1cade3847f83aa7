"""Every key of a mission file, declared once (:data:`KEYS`): its name, type, range, unit,
default, what it means and an example. The parser (:func:`ground_station.mission.parse_mission`)
takes from here which keys each table allows, the defaults and the checks of every plain value
(:func:`value`); the writer (:func:`ground_station.mission.mission_doc`) writes the keys that
map to one attribute of the mission (:attr:`Key.attr`) from here; ``docs/mission-file.md`` is
:func:`markdown` (``tests/test_mission_keys.py`` holds the two equal, and that every key
round-trips through the parser and the writer).

A name is a dotted path; ``[]`` marks an array of tables (``agents[].sysid``: the ``sysid`` of
each ``[[agents]]``) and ``<channel>`` any of ``x y z phi theta psi``. What a key's value must
satisfy beyond its own type and range - a connected graph, a stable controller, two agents
never closer than 0.5 m - is checked by the parser and said in the key's doc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

#: ``Key.default`` of a key that must be given.
REQUIRED = "required"


@dataclass(frozen=True)
class Key:
    """One mission-file key (module doc). ``type``: number, integer, boolean, string, choice
    (one of ``choices``), list (of ``size`` numbers, or any length when None), table, tables
    (an array of tables), or sigma (a number or "auto"). ``range``: inclusive ``(lo, hi)``;
    ``positive``: > 0. ``default``: the value when absent (:data:`REQUIRED`, a value, or a text
    saying how it is found). ``attr``: the :class:`~ground_station.mission.Mission` attribute
    (for a key of an array of tables: the item's) that holds the value, when it is one to one.
    ``param``: the vehicle parameter a ``[wind]`` key sets (its range is the parameter's).
    ``example``: a value other than the default, for the docs and the round-trip test."""

    name: str
    type: str
    doc: str
    default: object = None
    range: tuple[float, float] | None = None
    unit: str = ""
    choices: tuple = ()
    size: int | None = None
    positive: bool = False
    attr: str | None = None
    param: str | None = None
    example: object = None

    @property
    def leaf(self) -> str:
        return self.name.rsplit(".", 1)[-1].removesuffix("[]")

    @property
    def parent(self) -> str:
        return self.name.rsplit(".", 1)[0] if "." in self.name else ""


LAW_FORMS = ("incremental", "printed", "setpoint", "predictor")
FAULT_KINDS = ("kill", "link", "rotor", "tilt", "sensor")
UNCERTAINTY_KINDS = ("input", "output", "additive")
TURBULENCE_MODELS = ("none", "dryden")
#: ``wind.seed`` range: agent i gets ``seed * 1000 + sysid`` (a 32-bit signed integer)
WIND_SEED_MAX = 2_000_000

KEYS: tuple[Key, ...] = (
    Key("name", "string", "the mission's name", "the file's name", attr="name", example="ring"),
    Key(
        "swarm",
        "string",
        "zenoh key prefix of every key the mission's processes use: a non-empty name "
        "without '/' (two missions on one network need two)",
        "tiltswarm",
        attr="swarm",
        example="blue",
    ),
    Key(
        "control_rate_hz",
        "number",
        "the ground station's control rate: every node's law runs at it and every vehicle "
        "streams its telemetry at it",
        50.0,
        unit="Hz",
        positive=True,
        attr="control_rate_hz",
        example=25.0,
    ),
    Key(
        "duration_s",
        "number",
        "the formation flight, from the mission clock's start (every vehicle has taken off) "
        "to the landing",
        "the last step or fault + 20 s",
        unit="s",
        positive=True,
        attr="duration_s",
        example=30.0,
    ),
    Key("law", "table", "the formation law (eq. 35/37) and its gain"),
    Key(
        "law.form",
        "choice",
        "the law's discrete form: incremental (u_i - y_i, clipped), printed (as the paper "
        "prints it), setpoint (the setpoint steps clipped) or predictor (the incremental law on "
        "a predicted output, for a loop with delay)",
        "incremental",
        choices=LAW_FORMS,
        attr="law",
        example="predictor",
    ),
    Key(
        "law.sigma",
        "sigma",
        'the gain sigma: a positive number, or "auto": sigma* of the design model over '
        "law.gain_margin",
        "auto",
        positive=True,
        attr="sigma",
        example=0.5,
    ),
    Key(
        "law.gain_margin",
        "number",
        'sigma = sigma* / gain_margin with sigma = "auto"',
        2.0,
        positive=True,
        attr="gain_margin",
        example=3.0,
    ),
    Key(
        "law.max_increment",
        "list",
        "the clip per control period (m, m, m, rad, rad, rad), every entry positive: of "
        "u_i - y_i (incremental), of u_i - y_hat_i (predictor), of the step u_k - u_(k-1) "
        "(setpoint)",
        "0.4 m, 0.2 rad; setpoint: 1 m/s and 0.5 rad/s times the period",
        size=6,
        attr="max_increment",
        example=[0.3, 0.3, 0.3, 0.1, 0.1, 0.1],
    ),
    Key(
        "law.delay_s",
        "number",
        "the loop delay the design allows for beyond the model",
        0.06,
        range=(0.0, 1.0),
        unit="s",
        attr="delay_s",
        example=0.08,
    ),
    Key(
        "law.model",
        "string",
        'the MODEL.toml the design uses for sigma = "auto" (relative to the mission file)',
        "the built-in SITL model",
        attr="model",
        example="/tmp/MODEL.toml",
    ),
    Key(
        "law.force",
        "boolean",
        "fly a sigma the design gate refuses (a loud warning before take-off)",
        False,
        attr="force",
        example=True,
    ),
    Key(
        "controller",
        "table",
        "the controller K(s) of every channel, one table a channel",
        REQUIRED,
    ),
    Key(
        "controller.<channel>",
        "table",
        "one channel's transfer function num / den (descending powers of s): proper and stable",
        REQUIRED,
    ),
    Key("controller.<channel>.num", "list", "numerator coefficients", REQUIRED),
    Key("controller.<channel>.den", "list", "denominator coefficients", REQUIRED),
    Key("agents", "tables", "one [[agents]] table a vehicle, at least one", REQUIRED),
    Key(
        "agents[].sysid",
        "integer",
        "the vehicle's MAVLink system id; no two agents share one",
        REQUIRED,
        range=(1, 254),
        attr="sysid",
        example=7,
    ),
    Key(
        "agents[].mavlink",
        "string",
        "where the ground station reaches the vehicle (a pymavlink URL)",
        "udpout:127.0.0.1:(14540 + sysid)",
        attr="mavlink",
        example="udpout:127.0.0.1:15000",
    ),
    Key(
        "agents[].start",
        "list",
        "where the vehicle starts: north, east",
        [0.0, 0.0],
        unit="m",
        size=2,
        attr="start",
        example=[1.0, -2.0],
    ),
    Key(
        "agents[].params",
        "table",
        "this vehicle's airframe, sensors and controller gains: any SIM_ / SENS_ / SMC_ "
        "parameter (sitl/params.py, onboard/params.py), in its range; SIM_WIND_* are [wind]'s",
        {},
        attr="params",
        example={"SIM_MASS": 1.3},
    ),
    Key(
        "graph",
        "table",
        "the communication graph: connected, with at least one agent pinned",
        REQUIRED,
    ),
    Key(
        "graph.edges",
        "list",
        "[agent, agent, weight] for each link of the graph (undirected, weight > 0)",
        [],
    ),
    Key("graph.pinning", "table", '"sysid" = gain: the agents that see the reference', {}),
    Key("reference", "tables", "the leader's reference r_0(t), a step each", REQUIRED),
    Key("reference[].t", "number", "when the step begins", REQUIRED, unit="s"),
    Key("reference[].r", "list", "x, y, z, phi, theta, psi", REQUIRED, unit="m, rad", size=6),
    Key("formation", "tables", "the formation h(t), a step each", REQUIRED),
    Key("formation[].t", "number", "when the step begins", REQUIRED, unit="s"),
    Key("formation[].name", "string", "the step's name", "formation <k>"),
    Key(
        "formation[].offsets",
        "table",
        '"sysid" = six offsets (m, rad) for every agent; no two agents within 0.5 m',
        REQUIRED,
    ),
    Key("health", "table", "how the supervisor hears its vehicles"),
    Key(
        "health.heartbeat_rate_hz",
        "number",
        "every vehicle's HEARTBEAT rate",
        10.0,
        range=(0.2, 50.0),
        unit="Hz",
        attr="heartbeat_rate_hz",
        example=20.0,
    ),
    Key(
        "health.missed_heartbeats",
        "integer",
        "an agent silent for this many heartbeat periods (the window) is lost",
        3,
        range=(1, 100),
        attr="missed_heartbeats",
        example=5,
    ),
    Key(
        "health.connect_timeout_s",
        "number",
        "a vehicle silent this long at start (wall time) is unreachable",
        20.0,
        unit="s",
        positive=True,
        attr="connect_timeout_s",
        example=30.0,
    ),
    Key("faults", "tables", "faults injected during the formation flight", [], attr="faults"),
    Key("faults[].t", "number", "when", REQUIRED, unit="s", attr="t_s", example=12.0),
    Key("faults[].agent", "integer", "on which agent", REQUIRED, attr="agent", example=2),
    Key(
        "faults[].kind",
        "choice",
        "kill (SIGKILL of the vehicle's process), link (its MAVLink cut for duration_s), "
        "rotor / tilt / sensor (MAV_CMD_INJECT_FAILURE)",
        REQUIRED,
        choices=FAULT_KINDS,
        attr="kind",
        example="rotor",
    ),
    Key(
        "faults[].instance",
        "integer",
        "which rotor, tilt servo or sensor",
        1,
        range=(1, 3),
        attr="instance",
        example=2,
    ),
    Key(
        "faults[].duration_s",
        "number",
        "how long (0: for good); positive for a link cut",
        0.0,
        unit="s",
        attr="duration_s",
        example=1.5,
    ),
    Key(
        "links",
        "table",
        "simulated impairment of every link - seed; mavlink, zenoh and agent.N tables of "
        "loss_pct, burst, latency_ms, jitter_ms, reorder_pct, blackouts; [[links.partition]] - "
        "the grammar of --link, declared with it in tiltswarm/impair.py (docs/network.md)",
        {},
    ),
    Key(
        "uncertainty",
        "tables",
        "a delta(s) applied on board; the design checks the perturbed loop (docs/robustness.md)",
        [],
    ),
    Key(
        "uncertainty[].agents",
        "list",
        'the sysids it applies to, or "all"',
        "all",
        attr="agents",
        example=[1, 2],
    ),
    Key(
        "uncertainty[].channels",
        "list",
        'the channels, or "all"',
        "all",
        attr="channels",
        example=["x", "y"],
    ),
    Key(
        "uncertainty[].kind",
        "choice",
        "where delta acts: at the loop's input, its output, or added",
        "input",
        choices=UNCERTAINTY_KINDS,
        attr="kind",
        example="output",
    ),
    Key("uncertainty[].num", "list", "delta's numerator", REQUIRED, attr="num", example=[2.0]),
    Key(
        "uncertainty[].den",
        "list",
        "delta's denominator (stable, proper)",
        REQUIRED,
        attr="den",
        example=[1.0, 2.0],
    ),
    Key("wind", "table", "wind over every vehicle"),
    Key(
        "wind.steady_ned_m_s",
        "list",
        "steady wind: north, east, down (each in its SIM_WIND_N / E / D range)",
        [0.0, 0.0, 0.0],
        unit="m/s",
        size=3,
        attr="steady_ned_m_s",
        example=[1.0, -1.0, 0.0],
    ),
    Key(
        "wind.gust_m_s",
        "number",
        "1-cosine gust amplitude along the wind (0: none)",
        0.0,
        unit="m/s",
        param="SIM_WIND_GUST",
        range=(0.0, 20.0),
        attr="gust_m_s",
        example=2.0,
    ),
    Key(
        "wind.gust_interval_s",
        "number",
        "mean quiet time between gusts",
        10.0,
        unit="s",
        param="SIM_WIND_GUST_T",
        range=(0.5, 3600.0),
        attr="gust_interval_s",
        example=5.0,
    ),
    Key(
        "wind.gust_duration_s",
        "number",
        "one gust's duration",
        2.0,
        unit="s",
        param="SIM_WIND_GUST_DUR",
        range=(0.1, 60.0),
        attr="gust_duration_s",
        example=1.0,
    ),
    Key(
        "wind.turbulence",
        "choice",
        "the turbulence model",
        "none",
        choices=TURBULENCE_MODELS,
        attr="turbulence",
        example="dryden",
    ),
    Key(
        "wind.turbulence_m_s",
        "number",
        "turbulence intensity, 1 sigma: > 0 with a model, 0 without",
        0.0,
        unit="m/s",
        param="SIM_WIND_TURB",
        range=(0.0, 10.0),
        attr="turbulence_m_s",
        example=0.5,
    ),
    Key(
        "wind.turbulence_length_m",
        "number",
        "the Dryden length scale",
        20.0,
        unit="m",
        param="SIM_WIND_TURB_L",
        range=(1.0, 1000.0),
        attr="turbulence_length_m",
        example=30.0,
    ),
    Key(
        "wind.seed",
        "integer",
        "the gusts' and turbulence's seed (agent i gets seed * 1000 + i); required for them "
        "under --clock lockstep",
        "none",
        range=(0, WIND_SEED_MAX),
        attr="seed",
        example=11,
    ),
)

BY_NAME = {k.name: k for k in KEYS}


def key(name: str) -> Key:
    return BY_NAME[name]


def children(parent: str) -> set[str]:
    """The keys a table allows (``""``: the file's top level; ``"agents[]"``: each
    ``[[agents]]`` table; ``"controller.<channel>"``: each channel's)."""
    return {k.leaf for k in KEYS if _parent_of(k.name) == parent}


def _parent_of(name: str) -> str:
    """``agents[].sysid`` -> ``agents[]``; ``law.form`` -> ``law``; ``law`` -> ``""``."""
    return name.rsplit(".", 1)[0] if "." in name else ""


def default(name: str):
    d = key(name).default
    return None if d == REQUIRED else d


def param_range(k: Key) -> tuple[float, float, str]:
    """``(lo, hi, unit)`` of a key that sets a vehicle parameter: the parameter's own
    (sitl/params.py, under its name or the long alias the vehicle accepts), else the key's."""
    import sitl.params as sp

    specs = {s.name: s for s in sp.SIM_SPECS}
    spec = specs.get(k.param) or specs.get(getattr(sp, "SIM_ALIASES", {}).get(k.param, ""))
    if spec is not None:
        return spec.minimum, spec.maximum, spec.unit
    return k.range[0], k.range[1], k.unit


def range_text(lo: float, hi: float, unit: str) -> str:
    return f"{lo:g}..{hi:g}" + (f" {unit}" if unit else "")


def value(name: str, v, where: str | None = None, error: type[Exception] = ValueError):
    """``v`` checked as the key ``name`` says (type, range, choices), as the parser keeps it;
    ``where``: the name to say (default ``name``: ``agents[2].sysid`` for ``agents[].sysid``)."""
    k = key(name)
    w = where or name
    if k.type in ("number", "sigma"):
        if k.type == "sigma" and v == "auto":
            return v
        v = value_number(v, w, error, k.positive)
        if k.range is not None and not k.range[0] <= v <= k.range[1]:
            raise error(f"{w}: {range_text(*k.range, k.unit)}, got {v}")
        return float(v)
    if k.type == "integer":
        lo, hi = k.range if k.range is not None else (-math.inf, math.inf)
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise error(f"{w}: an integer {lo}..{hi}, got {v!r}")
        return v
    if k.type == "boolean":
        if not isinstance(v, bool):
            raise error(f"{w}: true or false, got {v!r}")
        return v
    if k.type == "choice":
        if v not in k.choices:
            raise error(f"{w}: one of {', '.join(k.choices)}, got {v!r}")
        return v
    if k.type == "string":
        if not isinstance(v, str):
            raise error(f"{w}: expected a string, got {v!r}")
        return v
    if k.type == "list" and k.size is not None:
        if not isinstance(v, list) or len(v) != k.size:
            raise error(f"{w}: expected a list of {k.size} numbers, got {v!r}")
        return tuple(value_number(x, f"{w}[{i}]", error) for i, x in enumerate(v))
    return v


def value_number(
    v, where: str, error: type[Exception] = ValueError, positive: bool = False
) -> float:
    """``v`` as a finite number (> 0 with ``positive``), else ``error`` naming ``where``."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise error(f"{where}: expected a finite number, got {v!r}")
    if positive and not v > 0:
        raise error(f"{where}: must be positive, got {v!r}")
    return float(v)


def get(table: dict, name: str, where: str | None = None, error: type[Exception] = ValueError):
    """The key ``name`` of ``table`` (the table it lives in), checked; its default when absent."""
    k = key(name)
    if k.leaf not in table:
        return default(name)
    w = where or name
    return value(name, table[k.leaf], w, error)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, str):
        return v if v in (REQUIRED,) or " " in v or v.startswith(("the ", "udpout")) else f'"{v}"'
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{a} = {_cell(b)}" for a, b in v.items()) + " }" if v else "{}"
    if isinstance(v, list):
        return "[" + ", ".join(_cell(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _type_text(k: Key) -> str:
    if k.type == "choice":
        return "one of " + ", ".join(f'"{c}"' for c in k.choices)
    if k.type == "list" and k.size is not None:
        return f"{k.size} numbers"
    if k.type == "tables":
        return "array of tables"
    if k.type == "sigma":
        return 'number or "auto"'
    return k.type


def markdown() -> str:
    """``docs/mission-file.md``: every key, from :data:`KEYS`."""
    lines = [
        "# The mission file",
        "",
        "Every key of a mission file (TOML), with its type, range, unit and default. This page",
        "is written from the one table the parser and the writer use",
        "(`ground_station/mission_keys.py`, `KEYS`); `tests/test_mission_keys.py` holds it",
        "equal to the table and every key to a round trip through the parser and the writer.",
        "Working examples: the built-in mission (`tiltswarm up` with no file;",
        "`ground_station.mission.default_mission_doc()`) and `tests/missions/*.toml`. Times are",
        "mission time: simulation seconds since the formation flight began. An unknown key, a",
        "wrong type or a value out of range is an error naming the key, before anything takes",
        "off. `[]` marks an array of tables (`[[agents]]`), `<channel>` any of",
        "`x y z phi theta psi`; a range is inclusive.",
        "",
        "| key | type | range | unit | default | what it is |",
        "|---|---|---|---|---|---|",
    ]
    for k in KEYS:
        rng = ""
        if k.param is not None:
            rng = "{:g}..{:g}".format(*param_range(k)[:2])
        elif k.range is not None:
            rng = f"{k.range[0]:g}..{k.range[1]:g}"
        elif k.positive:
            rng = "> 0"
        doc = k.doc + (f" (the vehicle's {k.param}, in its range)" if k.param else "")
        lines.append(
            f"| `{k.name}` | {_type_text(k)} | {rng} | {k.unit} | {_cell(k.default)} | "
            f"{doc.replace('|', '/')} |"
        )
    lines += [
        "",
        "Regenerate after changing the table:",
        "`python3 -c 'import ground_station.mission_keys as k; k.write_markdown()'`.",
        "",
    ]
    return "\n".join(lines)


DOC_FILE = "docs/mission-file.md"


def write_markdown(root=None):
    from pathlib import Path

    root = Path(root) if root is not None else Path(__file__).resolve().parents[1]
    path = root / DOC_FILE
    path.write_text(markdown())
    return path
