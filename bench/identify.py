"""Identification cost and accuracy.

* ``identify_six_channels_s``: ``identification.from_log.identify_log`` on the six channels of
  an excitation flight's log (``tiltswarm excite --periods 2``, about 2 minutes at 50 Hz), end
  to end including the SDPs and the unconstrained baseline (target <= 2 s); the one-off
  import of cvxpy is timed apart (``import_s``), and so is the first call in a process
  (``identify_six_channels_first_call_s``: cvxpy sets its solver interface up on first use);
* ``fit_percent_20db`` / ``fit_percent_10db``: fit against the noise-free truth of NI plants
  identified from simulated square-wave data with output noise at 20 and 10 dB SNR (targets
  >= 97 % and >= 90 %), worst over the plants and seeds;
* ``initial_state_matrix``: the generated plants of ``tests/test_identification_initial_state.py``
  (square wave, PRBS, multisine; lead-in, at rest, mid-motion; 20 dB) over seeds 0-5: the
  worst fit against the truth and the worst pole error, per plant (targets >= 97 %, <= 10 %),
  beside the Cramer-Rao bound of each record (``pole_std`` of the test): the largest one-sigma
  bound, the worst error in those sigmas, and how many records miss 10 % and how many miss
  the test's limit (10 %, or three sigmas where these exceed it);
* ``formation``: ``tiltswarm identify`` on the built-in mission's six vehicle logs
  (``tiltswarm up --clock lockstep``): the validation fit per vehicle and channel (target
  >= 85 %), and the DC gain and bandwidth of x, y, z beside the excitation flight's.

    python bench/identify.py
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result


def simulated_fits(snr_db: float, seeds=range(3)) -> float:
    import control

    from identification import identify
    from identification.identify import fit_percent

    s = control.tf("s")
    dt = 0.02
    t = np.arange(0.0, 120.0, dt)
    u = np.where(np.sin(2 * np.pi * (t - 5.0) / 10.0) >= 0, 0.3, -0.3)
    u[t < 5.0] = 0.0
    plants = [
        1.0 / ((s + 0.5) * (s + 2.0)),
        4.0 / (s**2 + 0.8 * s + 4.0),
        28.0 / ((s + 1.4) * (s + 20.0)),
    ]
    worst = 100.0
    for g in plants:
        clean = control.forced_response(control.c2d(g, dt, "zoh"), t, u).outputs
        for seed in seeds:
            rng = np.random.default_rng(seed)
            noise = rng.normal(size=t.size)
            noise *= np.std(clean) / np.std(noise) / 10 ** (snr_db / 20)
            m = identify(t, u, clean + noise, laguerre_pole=1.0, order=None if snr_db >= 20 else 2)
            yhat = m.predict(u, dt)
            fit = fit_percent(clean, yhat)
            worst = min(worst, fit)
    return worst


def initial_state_matrix(seeds=range(6)) -> dict:
    """Worst truth fit [%] and pole error [%] per generated plant over signals, starts, seeds."""
    import control

    import tests.test_identification_initial_state as gen
    from identification import identify

    out = {}
    for name, (g, scale) in gen.PLANTS.items():
        fits, errs, sigmas, ratios, missed = [], [], [], [], []
        for kind in gen.SIGNALS:
            for start in gen.STARTS:
                for seed in seeds:
                    t, u, clean, y = gen.record(g, scale, kind, start, seed)
                    m = identify(t, u, y, laguerre_pole=1.0 / scale)
                    fits.append(gen.truth_fit(clean, m.predict(u, t[1] - t[0])))
                    got = np.linalg.eigvals(m.A)
                    e = gen.pole_errors(got, control.poles(g)) if got.size == 2 else [np.inf]
                    sd = gen.pole_std(g, t, u, clean)
                    errs.append(100 * float(np.max(e)))
                    sigmas.append(100 * float(np.max(sd)))
                    ratios.append(float(np.max(np.asarray(e) / sd)))
                    missed.append(bool(np.any(np.asarray(e) > gen.pole_limits(g, t, u, clean))))
        out[name] = {
            "worst_fit_percent": round(min(fits), 2),
            "worst_pole_error_percent": round(max(errs), 2),
            "median_pole_error_percent": round(float(np.median(errs)), 2),
            "largest_crlb_sigma_percent": round(max(sigmas), 2),
            "worst_error_in_sigmas": round(max(ratios), 2),
            "records_beyond_10_percent": int(sum(e > 10.0 for e in errs)),
            "records_beyond_test_limit": int(sum(missed)),
            "cases": len(fits),
        }
    return out


def formation(excitation_log: Path, tmp: Path) -> dict | None:
    """The built-in mission flown once; every vehicle log identified; x, y, z compared with
    the excitation flight's models (DC gain, bandwidth)."""
    from identification.from_log import identify_log

    log = tmp / "up"
    cmd = [sys.executable, "-m", "tiltswarm", "up", "--clock", "lockstep", "--log", str(log)]
    r = subprocess.run(
        [*cmd, "--no-figures"],
        capture_output=True,
        text=True,
    )
    if r.returncode != 0:
        print(r.stdout[-2000:] + r.stderr[-2000:], file=sys.stderr)
        return None
    _, ref = identify_log(excitation_log)
    per_vehicle, figures = {}, {ch: {"dc_gain": [], "bandwidth_rad_s": []} for ch in "xyz"}
    for p in sorted(log.glob("vehicle*.mcap")):
        data, res = identify_log(p)
        per_vehicle[p.stem] = {
            "fit_percent": {ch: round(x["summary"]["fit_percent"], 2) for ch, x in res.items()},
            "not_excited": sorted(data.not_excited),
        }
        for ch in "xyz":
            for k in ("dc_gain", "bandwidth_rad_s"):
                figures[ch][k].append(res[ch]["summary"][k])
    compare = {}
    for ch in "xyz":
        bw = np.array(figures[ch]["bandwidth_rad_s"])
        dc = np.array(figures[ch]["dc_gain"])
        s_ref = ref[ch]["summary"]
        compare[ch] = {
            "dc_gain_formation": [round(float(dc.min()), 3), round(float(dc.max()), 3)],
            "dc_gain_excitation": round(s_ref["dc_gain"], 3),
            "bandwidth_formation_rad_s": [round(float(bw.min()), 3), round(float(bw.max()), 3)],
            "bandwidth_formation_median_rad_s": round(float(np.median(bw)), 3),
            "bandwidth_excitation_rad_s": round(s_ref["bandwidth_rad_s"], 3),
            "bandwidth_ratio_median": round(float(np.median(bw)) / s_ref["bandwidth_rad_s"], 3),
        }
    return {"vehicles": per_vehicle, "comparison": compare}


def main() -> int:
    warnings.simplefilter("ignore")
    t_imp = time.perf_counter()
    import cvxpy  # noqa: F401  (imported lazily by the SDP: timed apart, once per process)

    from identification.from_log import identify_log

    import_s = time.perf_counter() - t_imp

    with tempfile.TemporaryDirectory() as d:
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "tiltswarm",
                "excite",
                "--start-sitl",
                "--log",
                d,
                "--clock",
                "speedup:20",
                "--periods",
                "2",
            ],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return 1
        log = Path(d) / "vehicle1.mcap"
        t0 = time.perf_counter()
        _, results = identify_log(log)
        cold = time.perf_counter() - t0  # includes cvxpy's first-problem set-up
        t0 = time.perf_counter()
        _, results = identify_log(log)
        elapsed = time.perf_counter() - t0
        samples = sum(r["summary"]["samples"] for r in results.values())
        form = formation(log, Path(d))
    f20 = simulated_fits(20.0)
    f10 = simulated_fits(10.0)
    metrics = {
        "identify_six_channels_s": round(elapsed, 3),
        "identify_six_channels_first_call_s": round(cold, 3),
        "import_s": round(import_s, 3),
        "channels": len(results),
        "samples": samples,
        "validation_fit_min_percent": round(
            min(r["summary"]["fit_percent"] for r in results.values()), 2
        ),
        "fit_percent_20db": round(f20, 2),
        "fit_percent_10db": round(f10, 2),
        "initial_state_matrix": initial_state_matrix(),
        "formation": form,
    }
    path = write_result("identify", metrics)
    print(
        f"six channels ({samples} samples) identified in {elapsed:.2f} s (target <= 2 s; first "
        f"call in the process {cold:.2f} s); "
        f"worst validation fit {metrics['validation_fit_min_percent']} %"
    )
    print(
        f"worst fit vs truth: {f20:.2f} % at 20 dB (target >= 97), {f10:.2f} % at 10 dB "
        "(target >= 90, order given)"
    )
    for name, m in metrics["initial_state_matrix"].items():
        print(
            f"{name}: worst fit vs truth {m['worst_fit_percent']} %, worst pole error "
            f"{m['worst_pole_error_percent']} % (median {m['median_pole_error_percent']} %) "
            f"over {m['cases']} records; Cramer-Rao sigma up to "
            f"{m['largest_crlb_sigma_percent']} %, worst error {m['worst_error_in_sigmas']} "
            f"sigma; {m['records_beyond_10_percent']} records beyond 10 %, "
            f"{m['records_beyond_test_limit']} beyond the test's limit"
        )
    if form is not None:
        for v, f in form["vehicles"].items():
            print(f"{v}: validation fits {f['fit_percent']}, not excited {f['not_excited']}")
        for ch, c in form["comparison"].items():
            print(
                f"{ch}: DC gain {c['dc_gain_formation']} (formation) vs "
                f"{c['dc_gain_excitation']} (excitation); bandwidth "
                f"{c['bandwidth_formation_rad_s']} rad/s, median "
                f"{c['bandwidth_formation_median_rad_s']} vs {c['bandwidth_excitation_rad_s']} "
                f"(x {c['bandwidth_ratio_median']})"
            )
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
