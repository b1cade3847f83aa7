"""Identification cost and accuracy.

* ``identify_six_channels_s``: ``identification.from_log.identify_log`` on the six channels of
  an excitation flight's log (``tiltswarm excite --periods 2``, about 2 minutes at 50 Hz), end
  to end including the SDPs and the unconstrained baseline (target <= 2 s); the one-off
  import of cvxpy is timed apart (``import_s``), and so is the first call in a process
  (``identify_six_channels_first_call_s``: cvxpy sets its solver interface up on first use);
* ``fit_percent_20db`` / ``fit_percent_10db``: fit against the noise-free truth of NI plants
  identified from simulated square-wave data with output noise at 20 and 10 dB SNR (targets
  >= 97 % and >= 90 %), worst over the plants and seeds.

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
            yhat = m.simulate(u - m.u0, dt)
            fit = 100 * (1 - np.linalg.norm(clean - yhat) / np.linalg.norm(clean - clean.mean()))
            worst = min(worst, fit)
    return worst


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
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
