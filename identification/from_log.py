"""``tiltswarm identify LOG.mcap``: NI models from a flight log, MODEL.toml, figures, JSON.

Any flight log of a vehicle: each channel the OFFBOARD stretch excites
(:mod:`identification.flight_data`) is identified with its initial state and output offset
estimated (:func:`identification.identify`), on the samples before the last
``1 - ESTIMATION_SHARE`` of the channel's movement, and validated on that held-out part - a
part that moves, not a still tail - by the free-run simulation of the whole window (the
validation fit). Both the NI-constrained model and the unconstrained one (the classic
baseline: least-squares B on the same A and C) are fitted; the empirical frequency response
at the square wave's odd harmonics is set beside their Bode plots.

A channel that is not excited is reported and left out, or taken from a prior model
(``prior``: a MODEL.toml). A validation fit below ``POOR_FIT_PERCENT``, or far below the
estimation fit, and what :func:`identification.identify` finds the data do not support, are
warnings in the summary (``"warnings"``); ``poor`` channels are listed so that the command
line can refuse to write them silently. With a prior, each channel's DC gain and bandwidth
are compared with the prior's (``"comparison"``).
"""

from __future__ import annotations

import json
import tomllib
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from identification.flight_data import CHANNELS, ChannelRecord, load_flight_data
from identification.identify import (
    IdentifiedModel,
    fit_percent,
    holdout_block,
    identify,
)
from identification.subspace import IdentificationError

ESTIMATION_SHARE = 0.7  # of the channel's movement; the rest validates
DEFAULT_POLE = 1.0
POOR_FIT_PERCENT = 80.0
MAX_VALIDATION_DROP_PERCENT = 15.0  # validation this far below estimation: a warning


def unconstrained_twin(m: IdentifiedModel, t, u, y, rows=None) -> IdentifiedModel:
    """The classic baseline on the same A and C: B (and the initial state and offset) by
    unconstrained least squares on the ``rows``."""
    import control

    from identification.ni_fit import (
        fit_b_least_squares,
        nuisance_columns,
        nuisance_fit,
        regressor,
    )
    from identification.ni_properties import siso_properties

    dt = float(np.median(np.diff(t)))
    u, y = np.asarray(u, float), np.asarray(y, float)
    du, dy = u - m.u0, y - m.y0
    r = np.ones(u.size, bool) if rows is None else rows
    if m.x0.size:
        Psi = nuisance_columns(m.A, m.C, u.size, dt, True)
        B = fit_b_least_squares(m.A, m.C, du, dy, dt, nuisance=Psi, rows=r)
        theta = nuisance_fit(regressor(m.A, m.C, du, dt), B, Psi, dy, r)
        free = replace(m, B=B, certificate=None, x0=theta[:-1], y0=m.y0 + float(theta[-1]))
    else:
        B = fit_b_least_squares(m.A, m.C, du, dy, dt, rows=r)
        free = replace(m, B=B, certificate=None)
    fit = fit_percent(y[r], free.predict(u, dt)[r])
    is_ni = siso_properties(control.ss2tf(control.ss(m.A, B, m.C, m.D))).is_ni
    return replace(free, fit_percent=fit, is_ni=is_ni)


def identify_channel(
    rec: ChannelRecord,
    pole: float,
    order: int | None,
    form: str = "po-moesp",
    initial_condition: str = "estimate",
) -> dict:
    with warnings.catch_warnings():  # scipy's "badly conditioned" for 1e-7 numerator terms
        warnings.simplefilter("ignore")
        return _identify_channel(rec, pole, order, form, initial_condition)


def _identify_channel(rec, pole, order, form, initial_condition) -> dict:
    """Kept in one piece: one channel's fit, validation and verdict, step after step as
    docs/identification.md tells them."""
    t, u, y = rec.t_s, rec.u, rec.y
    val, kind = holdout_block(u, y, rec.dt_s, pole, share=1.0 - ESTIMATION_SHARE)
    est = ~val
    split = int(np.argmax(val))
    if initial_condition == "lead-in":  # the former path: fit the part before it alone
        est = np.arange(t.size) < split
        val, kind = ~est, "last"
        ni = identify(
            t[:split],
            u[:split],
            y[:split],
            laguerre_pole=pole,
            order=order,
            form=form,
            initial_condition="lead-in",
        )
    else:
        ni = identify(t, u, y, laguerre_pole=pole, order=order, form=form, rows=est)
    free = unconstrained_twin(ni, t, u, y, est)
    yhat = ni.predict(u, rec.dt_s)
    fit_val = fit_percent(y[val], yhat[val])
    fit_est = fit_percent(y[est], yhat[est])
    fit_val_free = fit_percent(y[val], free.predict(u, rec.dt_s)[val])
    edges = np.flatnonzero(np.diff(np.concatenate([[0], val.astype(np.int8), [0]])))
    pieces = [
        round(fit_percent(y[a:b], yhat[a:b]), 2) if np.ptp(y[a:b]) > 0 else None
        for a, b in zip(edges[::2], edges[1::2], strict=True)
    ]
    notes = list(ni.warnings)
    if fit_val < POOR_FIT_PERCENT:
        notes.append(
            f"validation fit {fit_val:.1f} % is below {POOR_FIT_PERCENT:g} %: the model does not "
            "describe this flight"
        )
    if fit_val < fit_est - MAX_VALIDATION_DROP_PERCENT:
        notes.append(
            f"validation fit {fit_val:.1f} % is far below the estimation fit {fit_est:.1f} %"
        )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tf = ni.transfer_function()
        tf_free = free.transfer_function()
        bw = ni.bandwidth_rad_s()
    lyap = np.linalg.eigvalsh(ni.A @ ni.certificate + ni.certificate @ ni.A.T)
    return {
        "model": ni,
        "free": free,
        "record": rec,
        "validation": val,
        "summary": {
            "excited": True,
            "order": ni.order,
            "laguerre_pole": pole,
            "initial_condition": initial_condition,
            "fit_percent": round(fit_val, 3),
            "fit_percent_unconstrained": round(fit_val_free, 3),
            "fit_percent_estimation": round(fit_est, 3),
            "holdout_fit_percent": round(ni.holdout_fit_percent, 3),
            "poor": bool(fit_val < POOR_FIT_PERCENT),
            "warnings": notes,
            "is_ni": bool(ni.is_ni),
            "is_ni_unconstrained": bool(free.is_ni),
            "num": np.asarray(tf.num[0][0], float).tolist(),
            "den": np.asarray(tf.den[0][0], float).tolist(),
            "num_unconstrained": np.asarray(tf_free.num[0][0], float).tolist(),
            "den_unconstrained": np.asarray(tf_free.den[0][0], float).tolist(),
            "dc_gain": ni.dc_gain(),
            "bandwidth_rad_s": bw,
            "poles": [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(ni.A)],
            "certificate_eigs_APPA": lyap.tolist(),
            "singular_values": [float(v) for v in ni.singular_values[:8]],
            "singular_value_gap": ni.singular_value_gap,
            "excitation_ratio": ni.excitation_ratio,
            "trim_input": ni.u0,
            "trim_output": ni.y0,
            "initial_state": ni.x0.tolist(),
            "t_start_s": float(t[0]),
            "validation_part": kind,
            "validation_pieces_fit_percent": pieces,
            "validation_share_of_samples": round(float(np.mean(val)), 3),
            "t_end_s": float(t[-1]),
            "samples": int(t.size),
            "input_excitation": rec.excitation.as_dict() if rec.excitation else None,
        },
    }


def load_prior(path: Path | str) -> dict[str, dict]:
    """``{channel: table}`` of a MODEL.toml (``num``, ``den`` at least, per channel)."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except FileNotFoundError:
        raise IdentificationError(f"--prior {p}: no such file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise IdentificationError(f"--prior {p}: not a TOML file ({exc})") from None
    chans = doc.get("channels")
    if not isinstance(chans, dict):
        raise IdentificationError(f"--prior {p}: no [channels] table (a MODEL.toml?)")
    out = {}
    for ch, c in chans.items():
        if not (isinstance(c, dict) and "num" in c and "den" in c):
            raise IdentificationError(f"--prior {p}: channels.{ch} has no num / den")
        try:
            num = np.asarray(c["num"], float)
            den = np.asarray(c["den"], float)
        except (TypeError, ValueError):
            raise IdentificationError(
                f"--prior {p}: channels.{ch} num / den are not numbers"
            ) from None
        if den.size < 2 or not np.all(np.isfinite(np.r_[num, den])) or den[-1] == 0:
            raise IdentificationError(f"--prior {p}: channels.{ch} is not a usable model")
        out[ch] = dict(c)
    return out


def tf_figures(num, den) -> tuple[float, float]:
    """(DC gain, bandwidth [rad/s]) of ``num / den``."""
    import control

    g = control.tf(np.asarray(num, float), np.asarray(den, float))
    return float(control.dcgain(g)), float(control.bandwidth(g))


def compare(results: dict, prior: dict[str, dict]) -> dict:
    """Per channel identified here and in the prior: DC gain and bandwidth, and their ratios."""
    out = {}
    for ch, r in results.items():
        if ch not in prior:
            continue
        s = r["summary"]
        dc_p, bw_p = tf_figures(prior[ch]["num"], prior[ch]["den"])
        out[ch] = {
            "dc_gain": s["dc_gain"],
            "dc_gain_prior": dc_p,
            "bandwidth_rad_s": s["bandwidth_rad_s"],
            "bandwidth_prior_rad_s": bw_p,
            "bandwidth_ratio": s["bandwidth_rad_s"] / bw_p,
        }
    return out


def identify_log(
    path: Path | str,
    pole: float = DEFAULT_POLE,
    order: int | None = None,
    form: str = "po-moesp",
    initial_condition: str = "estimate",
):
    data = load_flight_data(path)
    if not data.records:
        quiet = ", ".join(f"{c} {e.ratio:.2g}" for c, e in data.not_excited.items())
        raise IdentificationError(
            f"{Path(path).name}: no channel is excited in the OFFBOARD stretch (setpoint "
            f"movement over output noise: {quiet}; want >= 3)"
        )
    results = {}
    for ch in CHANNELS:
        if ch in data.records:
            try:
                results[ch] = identify_channel(
                    data.records[ch], pole, order, form, initial_condition
                )
            except IdentificationError as exc:
                raise IdentificationError(f"channel {ch}: {exc}") from None
    return data, results


def model_toml(results: dict, source: str, prior: dict | None = None, prior_path=None) -> str:
    """MODEL.toml: the identified channels, and the prior's for the channels not identified."""
    import tomli_w

    doc = {"source": source, "channels": {}}
    for ch, r in results.items():
        m = r["model"]
        s = r["summary"]
        doc["channels"][ch] = {
            "A": m.A.tolist(),
            "B": m.B.tolist(),
            "C": m.C.tolist(),
            "D": m.D.tolist(),
            "num": s["num"],
            "den": s["den"],
            "order": s["order"],
            "laguerre_pole": s["laguerre_pole"],
            "fit_percent": s["fit_percent"],
            "fit_percent_unconstrained": s["fit_percent_unconstrained"],
            "poor": s["poor"],
            "warnings": s["warnings"],
            "is_ni": s["is_ni"],
            "certificate_P": m.certificate.tolist(),
            "certificate_eigs_APPA": s["certificate_eigs_APPA"],
            "trim_input": s["trim_input"],
            "trim_output": s["trim_output"],
        }
    for ch, c in (prior or {}).items():
        if ch not in doc["channels"]:
            doc["channels"][ch] = {**c, "from_prior": str(prior_path)}
    return tomli_w.dumps(doc)


def summary_doc(path, data, results, prior=None, prior_path=None) -> dict:
    """The JSON summary: per channel the identified model's figures, or why there is none."""
    chans = {}
    for ch in CHANNELS:
        if ch in results:
            chans[ch] = results[ch]["summary"]
        elif ch in data.not_excited:
            chans[ch] = {
                "excited": False,
                "input_excitation": data.not_excited[ch].as_dict(),
                "from_prior": str(prior_path) if prior and ch in prior else None,
            }
    doc = {
        "source": str(path),
        "log_complete": data.complete,
        "log_problem": data.problem,
        "offboard_s": list(data.offboard_s),
        "channels": chans,
        "not_excited": [c for c in CHANNELS if c in data.not_excited],
        "poor": [c for c, r in results.items() if r["summary"]["poor"]],
        "warnings": {
            c: r["summary"]["warnings"] for c, r in results.items() if r["summary"]["warnings"]
        },
    }
    if prior:
        doc["prior"] = str(prior_path)
        doc["comparison"] = compare(results, prior)
    return doc


def write_outputs(
    path,
    data,
    results,
    out_model: Path | None,
    fig_dir: Path | None,
    json_path,
    prior: dict | None = None,
    prior_path=None,
):
    """The JSON summary (returned, and written to ``json_path``), the figures, and MODEL.toml
    (unless ``out_model`` is None: the command line withholds a poor model)."""
    doc = summary_doc(path, data, results, prior, prior_path)
    if out_model is not None:
        out_model.parent.mkdir(parents=True, exist_ok=True)
        out_model.write_text(model_toml(results, str(path), prior, prior_path))
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=1))
    if fig_dir is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _figures(Path(fig_dir), results)
    return doc


def empirical_response(rec: ChannelRecord, m: IdentifiedModel, period_s: float | None = None):
    """``(w, H)`` at the odd harmonics of the excitation, from the DFT over whole periods."""
    du = rec.u - m.u0
    dy = rec.y - m.predict(rec.u, rec.dt_s) + m.simulate(du, rec.dt_s)  # initial state removed
    moved = np.nonzero(np.abs(np.diff(du)) > 1e-9)[0]
    if moved.size < 3:
        return np.array([]), np.array([])
    if period_s is None:
        period_s = 2 * float(np.median(np.diff(rec.t_s[moved + 1])))
    n_per = round(period_s / rec.dt_s)
    start = moved[0] + 1
    k = (rec.t_s.size - start) // n_per
    if k < 1:
        return np.array([]), np.array([])
    seg = slice(start, start + k * n_per)
    U = np.fft.rfft(du[seg])
    Y = np.fft.rfft(dy[seg])
    idx = np.arange(k, U.size, 2 * k)[:8]  # fundamental and odd harmonics
    w = 2 * np.pi * idx / (k * n_per * rec.dt_s)
    return w, Y[idx] / U[idx]


def _figures(out: Path, results: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    chans = list(results)
    fig, axes = plt.subplots(2, len(chans), figsize=(3.2 * len(chans), 6), squeeze=False)
    w = np.logspace(-2, 2, 400)
    for j, ch in enumerate(chans):
        r = results[ch]
        for model, label, style in (
            (r["model"], "NI-constrained", "C0"),
            (r["free"], "unconstrained", "C1--"),
        ):
            g = model.to_control()
            H = np.array([complex(g(1j * x)) for x in w])
            axes[0, j].loglog(w, np.abs(H), style, label=label)
            axes[1, j].semilogx(w, np.degrees(np.unwrap(np.angle(H))), style)
        we, He = empirical_response(r["record"], r["model"])
        if we.size:
            axes[0, j].loglog(we, np.abs(He), "k.", label="data (odd harmonics)")
            axes[1, j].semilogx(we, np.degrees(np.angle(He)), "k.")
        axes[1, j].axhspan(-180, 0, color="green", alpha=0.08)
        axes[0, j].set_title(f"{ch}: fit {r['summary']['fit_percent']:.1f} %")
        axes[1, j].set_xlabel("w [rad/s]")
    axes[0, 0].legend(fontsize=7)
    axes[0, 0].set_ylabel("|m(jw)|")
    axes[1, 0].set_ylabel("phase [deg] (green: NI band)")
    fig.tight_layout()
    fig.savefig(out / "identified_bode.png", dpi=100)
    plt.close(fig)
    fig, axes = plt.subplots(len(chans), 1, figsize=(9, 2.0 * len(chans)), squeeze=False)
    for j, ch in enumerate(chans):
        r = results[ch]
        rec, m = r["record"], r["model"]
        yhat = m.predict(rec.u, rec.dt_s)
        ax = axes[j, 0]
        ax.plot(rec.t_s, rec.u, "k:", lw=0.8, label="setpoint")
        ax.plot(rec.t_s, rec.y, "C7", lw=1, label="measured")
        ax.plot(rec.t_s, yhat, "C0", lw=1, label="model (free run)")
        v = r["validation"].astype(np.int8)
        edges = np.flatnonzero(np.diff(np.concatenate([[0], v, [0]])))
        for a, b in zip(edges[::2], edges[1::2], strict=True):
            ax.axvspan(rec.t_s[a], rec.t_s[b - 1], color="r", alpha=0.08)
        ax.set_ylabel(ch)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s] (red band: held out for validation)")
    fig.tight_layout()
    fig.savefig(out / "identified_validation.png", dpi=100)
    plt.close(fig)


__all__ = ["identify_log", "model_toml", "write_outputs"]
