"""A lag model of the vehicle's closed loop from a formation flight: one third-order NI model
per position channel, fitted over every agent's record at once (docs/identification.md,
"A model that predicts the flight").

Consumes: a run folder's ``gs.mcap`` (the setpoint ``u`` each node sent and the output ``y`` it
read, every control period, per agent) and a prior MODEL.toml (its attitude channels are kept,
its position channels start the fit).
Publishes: :func:`fit_pooled` (the output-error fit), :func:`formation_records` and
:func:`lag_model_toml`; ``tiltswarm lag-model RUN --prior P --out MODEL.toml``.

The model per channel is

    M(s) = a0 p (1 + s / z) / ((s^2 + a1 s + a0) (s + p)),     M(0) = 1,

(a1, a0, p, z > 0), fitted by output error (free run from the record's first output, at the
sample time of the records) to the setpoints the nodes *sent* and the outputs they *read*: the
telemetry delay, the estimator and the rotor / servo lag are inside the data, so the model
carries the loop's lag and needs no extra delay (``delay_s = 0``). Its relative degree is 2, so
its phase can stay in [-pi, 0]: each fitted channel is checked NI by
:func:`identification.ni_properties.classify` and by the NI lemma (the certificate P is
written); a channel that is not NI is refused (:class:`ValueError`). A Pade approximation of a
delay in series would not do: its all-pass phase takes any strictly proper M beyond -pi.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

POSITION = ("x", "y", "z")
#: Bounds on log(a1, a0, p, z): the lag pole and the zero kept off the origin (a pole-zero pair
#: near 0 fits a slow drift and leaves the NI lemma without a certificate).
LOWER = np.log([1e-2, 1e-2, 0.3, 0.3])
UPPER = np.log([1e3, 1e4, 1e3, 1e3])
ATTITUDE = ("phi", "theta", "psi")


def lag_tf(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(num, den)`` of the module's model from ``log([a1, a0, p, z])``."""
    a1, a0, p, z = np.exp(np.asarray(theta, float))
    return a0 * p * np.array([1.0 / z, 1.0]), np.polymul([1.0, a1, a0], [1.0, p])


def _free_run(num, den, u: np.ndarray, dt_s: float) -> np.ndarray:
    """Output at every sample for the input held from each sample (y[k] from u[:k])."""
    nd, dd, _ = cont2discrete((num, den), dt_s, "zoh")
    nd = np.squeeze(nd)
    yh = u[0] + lfilter(nd, dd, u - u[0])  # from the equilibrium at u[0] (DC gain 1)
    return np.r_[u[0], yh[:-1]]


def fit_pooled(records: list[tuple[np.ndarray, np.ndarray]], dt_s: float, start_den) -> dict:
    """Output-error fit of the module's model to ``records`` ((u, y) pairs, the same sample
    time ``dt_s``), each simulated from the equilibrium at its first input. ``start_den``: a
    second-order denominator to start from (the prior's). Returns ``num``, ``den``,
    ``fit_percent`` (over all records), ``poles``, ``zero``."""
    recs = [(np.asarray(u, float), np.asarray(y, float)) for u, y in records]
    d = np.asarray(start_den, float)

    def resid(th):
        num, den = lag_tf(th)
        return np.concatenate([y[1:] - _free_run(num, den, u, dt_s)[1:] for u, y in recs])

    best = None
    for z0 in (3.0, 10.0, 30.0):
        th0 = np.log([d[1], d[2], 10.0, z0])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = least_squares(resid, th0, bounds=(LOWER, UPPER))
        if best is None or sol.cost < best.cost:
            best = sol
    num, den = lag_tf(best.x)
    yy = np.concatenate([y[1:] for _, y in recs])
    fit = 100.0 * (1.0 - np.linalg.norm(best.fun) / np.linalg.norm(yy - yy.mean()))
    return {
        "num": num,
        "den": den,
        "fit_percent": float(fit),
        "poles": np.roots(den),
        "zero": -float(np.exp(best.x[3])),
    }


def formation_records(
    run_dir: Path | str, t_end_s: float | None = None
) -> tuple[dict[str, list], float]:
    """``(records, dt_s)``: per channel the ``(u, y)`` of every agent from a run's ``gs.mcap``:
    the samples while the agent flew the law (``u`` sent), up to ``t_end_s`` mission time
    (default: the first fault injected, when the run's events say one; else the whole
    flight)."""
    from ground_station.mission import CHANNELS
    from ground_station.summary import agent_records
    from tiltswarm.flightlog import read_flight_log

    gs = read_flight_log(Path(run_dir) / "gs.mcap")
    if t_end_s is None:
        faults = [
            m.data.get("t_mission_s")
            for m in gs.topic("/gs/events")
            if m.data.get("kind") == "fault" and m.data.get("t_mission_s") is not None
        ]
        t_end_s = min(faults) if faults else np.inf
    out: dict[str, list] = {ch: [] for ch in CHANNELS}
    dts = []
    for _, recs in sorted(agent_records(gs).items()):
        r = [x for x in recs if x.get("u") is not None and x["t_mission_s"] < t_end_s]
        if len(r) < 50:
            continue
        dts.append(float(np.median(np.diff([x["t_mission_s"] for x in r]))))
        for i, ch in enumerate(CHANNELS):
            out[ch].append((np.array([x["u"][i] for x in r]), np.array([x["y"][i] for x in r])))
    if not dts:
        raise ValueError(f"{run_dir}: no agent flew the law for 50 control periods")
    return out, float(np.median(dts))


def channel_doc(num, den, fit_percent: float) -> dict:
    """A MODEL.toml channel table (as ``tiltswarm identify`` writes) with the NI checks."""
    import control

    from identification.ni_properties import classify, ni_lemma

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ss = control.tf2ss(control.tf(list(num), list(den)))
    A, B, C, D = (np.asarray(m, float) for m in (ss.A, ss.B, ss.C, ss.D))
    labels = classify(control.tf(list(num), list(den))).labels
    cert = ni_lemma(A, B, C, D)
    if not cert.feasible or not any(lb in ("NI", "SNI") for lb in labels):
        raise ValueError(f"the fitted model {num} / {den} is not NI ({labels}, {cert.status})")
    return {
        "A": A.tolist(),
        "B": B.tolist(),
        "C": C.tolist(),
        "D": D.tolist(),
        "num": [float(v) for v in num],
        "den": [float(v) for v in den],
        "order": int(len(den) - 1),
        "fit_percent": round(float(fit_percent), 3),
        "is_ni": True,
        "ni_class": labels[0],
        "certificate_P": np.asarray(cert.P, float).tolist(),
    }


def lag_model_toml(run_dir: Path | str, prior: Path | str, source: str | None = None) -> str:
    """The MODEL.toml text: the position channels fitted (:func:`fit_pooled`) on the run's
    formation records, the attitude channels the prior's, ``delay_s = 0``."""
    import tomllib

    import tomli_w

    pdoc = tomllib.loads(Path(prior).read_text())
    recs, dt = formation_records(run_dir)
    doc = {
        "source": source or str(run_dir),
        "prior": str(prior),
        "delay_s": 0.0,
        "channels": {},
    }
    for ch in POSITION:
        fit = fit_pooled(recs[ch], dt, pdoc["channels"][ch]["den"])
        doc["channels"][ch] = channel_doc(fit["num"], fit["den"], fit["fit_percent"])
        doc["channels"][ch]["records"] = len(recs[ch])
    for ch in ATTITUDE:
        doc["channels"][ch] = {**pdoc["channels"][ch], "from_prior": str(prior)}
    return tomli_w.dumps(doc)
