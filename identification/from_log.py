"""``tiltswarm identify LOG.mcap``: six NI models from a flight log, MODEL.toml, figures, JSON.

Each channel's excitation window (:mod:`identification.flight_data`) is split: the model is
estimated on the first ``ESTIMATION_SHARE`` of it and validated on the rest of a free-run
simulation of the whole window from rest (the validation fit). Both the NI-constrained
model and the unconstrained one (the classic baseline: least-squares B on the same A and C)
are fitted; the
empirical frequency response at the square wave's odd harmonics is set beside their Bode
plots.
"""

from __future__ import annotations

import json
import warnings
from dataclasses import replace
from pathlib import Path

import numpy as np

from identification.flight_data import CHANNELS, ChannelRecord, load_flight_data
from identification.identify import IdentifiedModel, fit_percent, identify
from identification.subspace import IdentificationError

ESTIMATION_SHARE = 0.7
DEFAULT_POLE = 1.0


def _validate(m: IdentifiedModel, rec: ChannelRecord, n_est: int) -> float:
    du = rec.u - m.u0
    yhat = m.simulate(du, rec.dt_s)
    return fit_percent(rec.y[n_est:] - m.y0, yhat[n_est:])


def unconstrained_twin(m: IdentifiedModel, t, u, y) -> IdentifiedModel:
    """The classic baseline on the same A and C: B by unconstrained least squares."""
    import control

    from identification.ni_fit import fit_b_least_squares
    from identification.ni_properties import siso_properties

    dt = float(np.median(np.diff(t)))
    du, dy = np.asarray(u) - m.u0, np.asarray(y) - m.y0
    B = fit_b_least_squares(m.A, m.C, du, dy, dt)
    free = replace(m, B=B, certificate=None)
    fit = fit_percent(dy, free.simulate(du, dt))
    is_ni = siso_properties(control.ss2tf(control.ss(m.A, B, m.C, m.D))).is_ni
    return replace(free, fit_percent=fit, is_ni=is_ni)


def identify_channel(
    rec: ChannelRecord, pole: float, order: int | None, form: str = "po-moesp"
) -> dict:
    with warnings.catch_warnings():  # scipy's "badly conditioned" for 1e-7 numerator terms
        warnings.simplefilter("ignore")
        return _identify_channel(rec, pole, order, form)


def _identify_channel(rec: ChannelRecord, pole: float, order: int | None, form: str) -> dict:
    n_est = int(ESTIMATION_SHARE * rec.t_s.size)
    t, u, y = rec.t_s[:n_est], rec.u[:n_est], rec.y[:n_est]
    ni = identify(t, u, y, laguerre_pole=pole, order=order, ni=True, form=form)
    free = unconstrained_twin(ni, t, u, y)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        tf = ni.transfer_function()
        tf_free = free.transfer_function()
    lyap = np.linalg.eigvalsh(ni.A @ ni.certificate + ni.certificate @ ni.A.T)
    return {
        "model": ni,
        "free": free,
        "record": rec,
        "summary": {
            "order": ni.order,
            "laguerre_pole": pole,
            "fit_percent": round(_validate(ni, rec, n_est), 3),
            "fit_percent_unconstrained": round(_validate(free, rec, n_est), 3),
            "fit_percent_estimation": round(ni.fit_percent, 3),
            "is_ni": bool(ni.is_ni),
            "is_ni_unconstrained": bool(free.is_ni),
            "num": np.asarray(tf.num[0][0], float).tolist(),
            "den": np.asarray(tf.den[0][0], float).tolist(),
            "num_unconstrained": np.asarray(tf_free.num[0][0], float).tolist(),
            "den_unconstrained": np.asarray(tf_free.den[0][0], float).tolist(),
            "poles": [[float(z.real), float(z.imag)] for z in np.linalg.eigvals(ni.A)],
            "certificate_eigs_APPA": lyap.tolist(),
            "singular_values": [float(v) for v in ni.singular_values[:8]],
            "trim_input": ni.u0,
            "trim_output": ni.y0,
            "samples": int(rec.t_s.size),
        },
    }


def identify_log(
    path: Path | str, pole: float = DEFAULT_POLE, order: int | None = None, form: str = "po-moesp"
):
    data = load_flight_data(path)
    if not data.records:
        raise IdentificationError(
            f"{Path(path).name}: no excited channel found (was an excitation flown in OFFBOARD?)"
        )
    results = {}
    for ch in CHANNELS:
        if ch in data.records:
            try:
                results[ch] = identify_channel(data.records[ch], pole, order, form)
            except IdentificationError as exc:
                raise IdentificationError(f"channel {ch}: {exc}") from None
    return data, results


def model_toml(results: dict, source: str) -> str:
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
            "is_ni": s["is_ni"],
            "certificate_P": m.certificate.tolist(),
            "certificate_eigs_APPA": s["certificate_eigs_APPA"],
            "trim_input": s["trim_input"],
            "trim_output": s["trim_output"],
        }
    return tomli_w.dumps(doc)


def empirical_response(rec: ChannelRecord, m: IdentifiedModel, period_s: float | None = None):
    """``(w, H)`` at the odd harmonics of the excitation, from the DFT over whole periods."""
    du = rec.u - m.u0
    dy = rec.y - m.y0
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


def write_outputs(path, data, results, out_model: Path, fig_dir: Path | None, json_path):
    out_model.parent.mkdir(parents=True, exist_ok=True)
    out_model.write_text(model_toml(results, str(path)))
    doc = {
        "source": str(path),
        "log_complete": data.complete,
        "log_problem": data.problem,
        "channels": {ch: r["summary"] for ch, r in results.items()},
    }
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(doc, indent=1))
    if fig_dir is not None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _figures(Path(fig_dir), results)
    return doc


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
        yhat = m.simulate(rec.u - m.u0, rec.dt_s) + m.y0
        ax = axes[j, 0]
        ax.plot(rec.t_s, rec.u, "k:", lw=0.8, label="setpoint")
        ax.plot(rec.t_s, rec.y, "C7", lw=1, label="measured")
        ax.plot(rec.t_s, yhat, "C0", lw=1, label="model (free run)")
        t_split = rec.t_s[int(ESTIMATION_SHARE * rec.t_s.size)]
        ax.axvline(t_split, color="r", lw=0.6)
        ax.set_ylabel(ch)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t [s] (red: estimation | validation)")
    fig.tight_layout()
    fig.savefig(out / "identified_validation.png", dpi=100)
    plt.close(fig)


__all__ = ["identify_log", "model_toml", "write_outputs"]
