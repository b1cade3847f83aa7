"""``tiltswarm robustness``: the paper's robustness claims flown on the SITL, beside the design.

Consumes: a mission (the built-in one by default). Builds the cases of issue 15 from it, flies
each as ``tiltswarm up MISSION --clock lockstep`` (a subprocess: every case starts from clean
processes, and a case the gate refuses or that fails is a row of the table, not a crash of the
run) and reads each run's summary JSON.

Publishes, in ``--out DIR``:

- ``robustness.json``: one row per case - the claim it tests, the law, the uncertainty, the
  certified sigma* (the discrete design's and the continuous loci's), the flown sigma, whether
  the gate refused it (and why), completed / diverged / settled, per phase the settling time
  (5 cm band), RMS and peak error flown, and the linear network simulation's prediction beside
  them (``ground_station.design.predict``) when the case flies;
- ``robustness_sweep.png``: settling and peak error against sigma / sigma*, flown and
  predicted, for the nominal model and for the uncertainty; divergence marked;
- ``robustness_cases.png``: the cases' errors beside the nominal one;
- ``cases/<name>/``: each case's mission file, summary and logs (replayable, identifiable).

The cases:

======================  =====================================================================
``nominal``             the mission as it is (the reference for the others)
``delta-incremental``   the paper's delta = 1/(s^2+s+1), input-multiplicative on every channel
                        of every agent, with the incremental law: the gate must refuse it
``delta-predictor``     the same delta with the law that adds ``sigma K e`` to the nominal
                        model's prediction of its own setpoints (``law.form = "predictor"``):
                        certified, must complete and settle (its phases stretched to the
                        slower loop's settling, ``PHASE_OVER_SETTLE``)
``delta-output``,       Remark 3: the same delta output-multiplicative ((I + D) M) and additive
``delta-additive``      (M + D), predictor law, stretched likewise
``conditional-below``,  the paper's conditional stability: the incremental law under the delta
``conditional-window``  at sigma = 1 (the roots: unstable) and 1.8 (inside the window they find
                        stable), forced past the gate
``unlike``              masses 0.7x ... 1.3x across the agents, 3 m/s wind with gusts
``turbulence``          ``unlike`` with Dryden turbulence (seeded)
``sweep-nominal-*``     sigma from well below to above the design's sigma* (and around the
                        continuous one), the nominal model, ``law.force`` above sigma*
``sweep-delta-*``       the same with the paper's delta and the predictor law (stretched)
======================  =====================================================================

A sweep flies a short mission made from the given one: its first two formations, no faults.
"""

from __future__ import annotations

import copy
import json
import math
import subprocess
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from itertools import pairwise
from pathlib import Path

from ground_station.mission import Mission, MissionError, mission_doc, parse_mission, write_mission

#: The paper's Section 7.2 uncertainty: delta(s) = 1 / (s^2 + s + 1) on every axis.
PAPER_DELTA = {"num": [1.0], "den": [1.0, 1.0, 1.0]}
#: The law form that tolerates a DC-gain error (``docs/formation.md``): u = y_hat + sigma K e,
#: y_hat the nominal model's response to the setpoints sent.
TOLERANT_LAW = "predictor"
#: A case's phases are stretched (every time of the mission scaled) until the shortest phase
#: lasts this many times the design's settling estimate of its slowest mode: a phase shorter
#: than the loop's settling cannot show that it settles.
PHASE_OVER_SETTLE = 2.0
#: Sweep points, as multiples of the design's sigma*.
SWEEP_FACTORS = (0.25, 0.5, 0.8, 1.25, 2.0, 3.0)
#: Sweep points around the continuous-time sigma* (when the loci give a finite one).
CONTINUOUS_FACTORS = (0.9, 1.1)
#: Masses of ``unlike`` across the agents, as multiples of the airframe's 1.5 kg.
MASS_SPREAD = (0.7, 1.3)
NOMINAL_MASS_KG = 1.5
#: ``unlike``'s wind: steady 3 m/s from the north-west, 1-cosine gusts on top.
UNLIKE_WIND = {
    "steady_ned_m_s": [2.1, 2.1, 0.0],
    "gust_m_s": 1.5,
    "gust_interval_s": 6.0,
    "gust_duration_s": 2.0,
    "seed": 7,
}
#: ``unlike``'s agents also integrate in x and y (off by default: it slows the nominal
#: formation's settling ~10 %), taking up the steady wind force (docs/smc.md).
UNLIKE_SMC = {"SMC_X_I": 8.0, "SMC_Y_I": 8.0}
TURBULENCE = {"turbulence": "dryden", "turbulence_m_s": 0.5, "turbulence_length_m": 50.0}
#: Wall-time limit of one case (a lockstep mission of the built-in length takes 10-20 s).
CASE_TIMEOUT_S = 600.0
#: A sweep flight: this long after its second formation starts.
SWEEP_TAIL_S = 15.0
#: The paper's conditional-stability case on the SITL: the incremental law under the delta
#: is unstable for every small sigma and stable only in a window (about [1.58, 2] for the
#: built-in mission): one sigma below it, one inside, both forced past the gate.
CONDITIONAL = (("conditional-below", 1.0, "diverges"), ("conditional-window", 1.8, "either"))
CASE_NAMES = (
    "nominal",
    "delta-incremental",
    "delta-predictor",
    "delta-output",
    "delta-additive",
    "conditional-below",
    "conditional-window",
    "unlike",
    "turbulence",
)


@dataclass
class Case:
    """One flight of the robustness run."""

    name: str
    claim: str
    doc: dict
    expect: str  # "completes" (and settles), "flies" (completes, no divergence), "refused",
    # "diverges" or "either"
    group: str = "case"  # "case", "sweep-nominal" or "sweep-delta"
    sigma_factor: float | None = None  # of the design's sigma* (sweeps)
    sigma_basis: str = ""  # "discrete" or "continuous" (sweeps)
    row: dict = field(default_factory=dict)
    #: Phases from this one on must settle (``delta-predictor``: the first phase also carries
    #: the swing from the nominal setpoints to the perturbed loop's, see :func:`build_cases`).
    settle_from: int = 0


# ------------------------------------------------------------------ building the cases
def _with_delta(doc: dict, delta: dict = PAPER_DELTA, kind: str = "input") -> dict:
    out = copy.deepcopy(doc)
    out["uncertainty"] = [{"agents": "all", "channels": "all", "kind": kind, **delta}]
    return out


def _with_law(doc: dict, **law) -> dict:
    out = copy.deepcopy(doc)
    out["law"] = {**out.get("law", {}), **law}
    if law.get("form") and "max_increment" in out["law"] and law["form"] != doc["law"].get("form"):
        del out["law"]["max_increment"]  # the clip's meaning differs between the forms
    return out


def _unlike(doc: dict, turbulence: bool = False) -> dict:
    out = copy.deepcopy(doc)
    n = len(out["agents"])
    lo, hi = MASS_SPREAD
    for k, a in enumerate(out["agents"]):
        f = lo + (hi - lo) * (k / (n - 1) if n > 1 else 0.5)
        a["params"] = {
            **a.get("params", {}),
            "SIM_MASS": round(NOMINAL_MASS_KG * f, 4),
            **UNLIKE_SMC,
        }
    out["wind"] = {**UNLIKE_WIND, **(TURBULENCE if turbulence else {})}
    return out


def sweep_doc(doc: dict) -> dict:
    """The short mission of a sweep: the first two formations (and the reference steps up to
    the second's end), no faults, ``SWEEP_TAIL_S`` after the second formation starts."""
    out = copy.deepcopy(doc)
    forms = sorted(out.get("formation", []), key=lambda f: f["t"])[:2]
    t_end = (forms[-1]["t"] if forms else 0.0) + SWEEP_TAIL_S
    out["formation"] = forms
    out["reference"] = [r for r in out.get("reference", []) if r["t"] < t_end] or out.get(
        "reference", []
    )[:1]
    out.pop("faults", None)
    out["duration_s"] = t_end
    out["name"] = f"{doc.get('name', 'mission')} (sweep)"
    return out


def stretch(doc: dict, factor: float) -> dict:
    """The mission with every time (formation and reference steps, faults, its length) scaled
    by ``factor``: the same formations, each held ``factor`` times longer."""
    out = copy.deepcopy(doc)
    for key in ("formation", "reference", "faults"):
        for item in out.get(key, []):
            item["t"] = round(item["t"] * factor, 6)
    out["duration_s"] = round(out.get("duration_s", 40.0) * factor, 6)
    return out


def _shortest_phase_s(doc: dict) -> float:
    times = sorted({f["t"] for f in doc.get("formation", [])} | {r["t"] for r in doc["reference"]})
    times += [f["t"] for f in doc.get("faults", [])]
    times = sorted(set(times) | {doc.get("duration_s", 40.0)})
    gaps = [b - a for a, b in pairwise(times) if b > a]
    return min(gaps) if gaps else doc.get("duration_s", 40.0)


def stretched(doc: dict) -> dict:
    """:func:`stretch` by the factor that makes the shortest phase ``PHASE_OVER_SETTLE`` times
    the design's settling estimate (1 when it already is; the doc unchanged when the design
    refuses it: the case then says why)."""
    d, _ = _design_of(doc)
    if d is None or not math.isfinite(d.settle_estimate_s):
        return doc
    factor = PHASE_OVER_SETTLE * d.settle_estimate_s / _shortest_phase_s(doc)
    return doc if factor <= 1.0 else stretch(doc, math.ceil(factor * 4) / 4)


def _design_of(doc: dict):
    """(Design or None, the gate's reason when it refuses)."""
    from ground_station.design.gate import DesignError, design

    try:
        return design(parse_mission(doc, "robustness case")), None
    except (DesignError, MissionError) as exc:
        return None, str(exc)


def _continuous_star(d) -> float | None:
    vals = [
        c.sigma_star_continuous
        for c in d.channels.values()
        if c.sigma_star_continuous is not None and math.isfinite(c.sigma_star_continuous)
    ]
    return min(vals) if vals else None


def _sweep(doc: dict, group: str, claim: str, settle_from: int = 0) -> list[Case]:
    base = sweep_doc(doc)
    d, why = _design_of(_with_law(base, sigma="auto", force=True))
    if d is None:
        return [Case(f"{group}-design", claim, base, "refused", group, row={"refused": why})]
    points = [("discrete", f, f * d.sigma_star) for f in SWEEP_FACTORS]
    sc = _continuous_star(d)
    if sc is not None and not math.isclose(sc, d.sigma_star, rel_tol=0.05):
        points += [("continuous", f, f * sc) for f in CONTINUOUS_FACTORS]
    cases = []
    for basis, f, sigma in sorted(points, key=lambda p: p[2]):
        above = sigma > d.sigma_star
        cases.append(
            Case(
                f"{group}-{basis[0]}{f:g}",
                claim,
                _with_law(base, sigma=float(sigma), force=above),
                "either" if above else "flies",
                group,
                f,
                basis,
                settle_from=settle_from,
            )
        )
    return cases


def build_cases(doc: dict, only: Iterable[str] | None = None) -> list[Case]:
    """The cases of the module doc from a mission document (:func:`mission_doc`); ``only``
    keeps the named ones (``sweep-nominal`` / ``sweep-delta`` name a whole sweep). A case is
    built only when kept (each needs a design: about half a second).
    Kept in one piece: the cases of docs/robustness.md declared one after another."""
    keep = None if only is None else set(only)

    def wanted(name: str) -> bool:
        return keep is None or name in keep

    law = doc.get("law", {})
    build = {
        "nominal": lambda: Case("nominal", "the design flies (the reference)", doc, "completes"),
        "delta-incremental": lambda: Case(
            "delta-incremental",
            "Theorem 3: IM delta = 1/(s^2+s+1) - the incremental law's y->u->y loop has DC gain "
            "1 + delta(0) = 2",
            _with_delta(_with_law(doc, form="incremental")),
            "refused",
        ),
        "delta-predictor": lambda: Case(
            "delta-predictor",
            "Theorem 3: IM delta = 1/(s^2+s+1) with the predictor law (zero steady error "
            "whatever the DC gain)",
            stretched(_with_delta(_with_law(doc, form=TOLERANT_LAW, sigma="auto"))),
            "completes",
            # delta(0) = 1 doubles the vehicle's DC gain on the absolute position: in the first
            # phase the law also walks each setpoint from the take-off position y to y / 2
            # (metres, on a slow mode); from the second phase on a step is only the formation's
            settle_from=1,
        ),
        **{
            f"delta-{kind}": (
                lambda kind=kind: Case(
                    f"delta-{kind}",
                    f"Remark 3: the same delta {kind}"
                    f"{'-multiplicative' if kind == 'output' else ''}, predictor law",
                    stretched(
                        _with_delta(_with_law(doc, form=TOLERANT_LAW, sigma="auto"), kind=kind)
                    ),
                    "completes",
                    settle_from=1,
                )
            )
            for kind in ("output", "additive")
        },
        **{
            name: (
                lambda name=name, sigma=sigma, expect=expect: Case(
                    name,
                    f"conditional stability: the incremental law under the delta at sigma = "
                    f"{sigma:g}, {'outside' if expect == 'diverges' else 'inside'} the window "
                    "the roots find stable (forced past the gate)",
                    _with_delta(_with_law(doc, form="incremental", sigma=sigma, force=True)),
                    expect,
                )
            )
            for name, sigma, expect in CONDITIONAL
        },
        "unlike": lambda: Case(
            "unlike",
            "unlike vehicles: masses 0.7-1.3x, 3 m/s gusting wind",
            _unlike(doc),
            "completes",
        ),
        "turbulence": lambda: Case(
            "turbulence",
            "unlike vehicles in Dryden turbulence",
            _unlike(doc, turbulence=True),
            "completes",
        ),
    }
    cases = [make() for name, make in build.items() if wanted(name)]
    sweeps = {
        "sweep-nominal": lambda: _sweep(
            doc,
            "sweep-nominal",
            f"sigma sweep, nominal model, {law.get('form', 'incremental')} law",
        ),
        "sweep-delta": lambda: _sweep(
            stretched(_with_delta(_with_law(doc, form=TOLERANT_LAW))),
            "sweep-delta",
            f"sigma sweep, paper's delta, {TOLERANT_LAW} law",
            settle_from=1,
        ),
    }
    for group, make in sweeps.items():
        if keep is None or group in keep or any(k.startswith(group + "-") for k in keep):
            cases += [c for c in make() if keep is None or group in keep or c.name in keep]
    return cases


# ------------------------------------------------------------------ flying them
def _up_argv(mission_path: Path, run_dir: Path) -> list[str]:
    from sitl.launch import tiltswarm_argv

    return [
        *tiltswarm_argv(),
        "up",
        str(mission_path),
        "--clock",
        "lockstep",
        "--no-figures",
        "--quiet",
        "--log",
        str(run_dir / "logs"),
        "--summary-json",
        str(run_dir / "summary.json"),
    ]


def _phases(summary: dict) -> list[dict]:
    return [
        {
            "name": p["name"],
            "t_start_s": p["t_start_s"],
            "settle_s": p.get("settle_s"),
            "err_rms_m": p.get("err_rms_m"),
            "err_max_m": p.get("err_max_m"),
            "err_peak_m": p.get("err_max_during_m"),
        }
        for p in summary.get("phases", [])
    ]


def _predicted(mission: Mission, sigma: float | None) -> list[dict] | None:
    try:
        from ground_station.design.predict import predict_phases
    except ImportError:
        return None
    try:
        return predict_phases(mission, sigma=sigma)
    except Exception as exc:  # the prediction is beside the flight; say why it is missing
        return [{"error": f"{type(exc).__name__}: {exc}"}]


def fly(case: Case, out: Path, timeout_s: float = CASE_TIMEOUT_S) -> dict:
    """Fly one case and return its row of the table."""
    run_dir = out / "cases" / case.name
    run_dir.mkdir(parents=True, exist_ok=True)
    row = {
        "name": case.name,
        "claim": case.claim,
        "group": case.group,
        "expect": case.expect,
        "sigma_factor": case.sigma_factor,
        "sigma_basis": case.sigma_basis or None,
        "settle_from_phase": case.settle_from,
        "law": case.doc.get("law", {}).get("form", "incremental"),
        "uncertainty": case.doc.get("uncertainty", []),
        "wind": case.doc.get("wind"),
        "masses_kg": [a.get("params", {}).get("SIM_MASS") for a in case.doc["agents"]],
        **case.row,
    }
    try:
        mission = parse_mission(case.doc, f"case {case.name}")
    except MissionError as exc:
        row.update(refused=str(exc), flown=False)
        return row
    write_mission(mission, run_dir / "mission.toml")
    d, why = _design_of(case.doc)
    if d is not None:
        row.update(
            sigma_star=d.sigma_star,
            sigma_star_continuous=_continuous_star(d),
            sigma=d.sigma,
            limiting_channel=d.limiting_channel,
            forced=bool(case.doc.get("law", {}).get("force", False)),
        )
    t0 = time.monotonic()
    try:
        proc = subprocess.run(
            _up_argv(run_dir / "mission.toml", run_dir),
            capture_output=True,
            text=True,
            timeout=timeout_s,
        )
        code, err = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired as exc:
        code, err = None, f"timed out after {exc.timeout:g} s"
    (run_dir / "up.err").write_text(err or "")
    row["wall_s"] = round(time.monotonic() - t0, 2)
    row["exit_code"] = code
    summary_path = run_dir / "summary.json"
    if not summary_path.exists():
        last = [ln for ln in (err or "").splitlines() if ln.strip()]
        row.update(flown=False, refused=why or (last[-1] if last else f"exit code {code}"))
        return row
    s = json.loads(summary_path.read_text())
    phases = _phases(s)
    settled = len(phases) > case.settle_from and all(
        p["settle_s"] is not None for p in phases[case.settle_from :]
    )
    diverged = s.get("diverged")
    row.update(
        flown=True,
        refused=None,
        completed=bool(s.get("completed")),
        failure=s.get("failure"),
        diverged=diverged,
        diverged_t_s=(diverged or {}).get("t_mission_s"),
        settled=settled,
        stable=bool(s.get("completed")) and not diverged and settled,
        phases=phases,
        err_rms_m=_worst(phases, "err_rms_m"),
        err_max_m=_worst(phases, "err_max_m"),
        err_peak_m=_worst(phases, "err_peak_m"),
        settle_max_s=_worst(phases, "settle_s"),
        predicted=_predicted(mission, d.sigma if d is not None else None),
    )
    return row


def _worst(phases: Sequence[dict], key: str) -> float | None:
    vals = [p[key] for p in phases if p.get(key) is not None]
    return max(vals) if vals else None


def verdict(row: dict) -> tuple[bool, str]:
    """Whether a row is what its case expects, and the word for the table."""
    exp = row["expect"]
    if not row.get("flown"):
        word = "refused"
        return exp in ("refused", "either"), word
    word = "diverged" if row.get("diverged") else ("stable" if row.get("stable") else "unsettled")
    if exp == "completes":
        return bool(row.get("stable")), word
    if exp == "flies":  # a sweep below sigma*: its short phases need not settle
        return bool(row.get("completed")) and not row.get("diverged"), word
    if exp == "diverges":
        return bool(row.get("diverged")), word
    if exp == "refused":
        return False, word
    return True, word


# ------------------------------------------------------------------ the run
def run(
    mission: Mission,
    out: Path | str,
    only: Iterable[str] | None = None,
    figures: bool = True,
    echo=print,
) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cases = build_cases(mission_doc(mission), only)
    if not cases:
        raise ValueError(
            f"no case selected: cases are {', '.join(CASE_NAMES)}, sweep-nominal, sweep-delta"
        )
    rows = []
    for k, case in enumerate(cases, 1):
        echo(f"[{k}/{len(cases)}] {case.name}: {case.claim}")
        row = fly(case, out)
        row["as_expected"], row["verdict"] = verdict(row)
        rows.append(row)
        echo("    " + row_line(row))
        (out / "robustness.json").write_text(json.dumps(_doc(mission, rows), indent=1))
    doc = _doc(mission, rows)
    if figures:
        from ground_station.design.robustness_figures import write_figures

        doc["figures"] = [str(p) for p in write_figures(doc, out)]
    (out / "robustness.json").write_text(json.dumps(doc, indent=1))
    return doc


def _doc(mission: Mission, rows: list[dict]) -> dict:
    return {
        "mission": mission.name,
        "clock": "lockstep",
        "cases": rows,
        "all_as_expected": all(r["as_expected"] for r in rows),
    }


def _g(x, fmt: str) -> str:
    return "-" if x is None else format(x, fmt)


def row_line(row: dict) -> str:
    if not row.get("flown"):
        return f"refused: {row.get('refused')}"
    sig = f"sigma {_g(row.get('sigma'), '.3g')} (sigma* {_g(row.get('sigma_star'), '.3g')})"
    err = (
        f"settle max {_g(row.get('settle_max_s'), '.2f')} s, "
        f"rms {_g(row.get('err_rms_m'), '.3f')} m, peak {_g(row.get('err_peak_m'), '.2f')} m"
    )
    tail = "" if row["as_expected"] else f"  (expected: {row['expect']})"
    return f"{row['verdict']}: {sig}, {err}{tail}"
