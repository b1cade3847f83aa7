"""Cost of the NI analysis toolkit on large networks.

* ``sigma_star_loci_s``: sigma* and the characteristic loci (500 frequencies) of the paper's
  K and M on a random connected graph of N = 1,000 agents (target < 2 s);
* ``network_sim_s``: the exact linear network simulation of N = 100 agents x 6 channels x
  20 s at 100 Hz with the paper's K and M (target < 10 s).

    python bench/ni_analysis.py [--agents 1000] [--sim-agents 100]
"""

from __future__ import annotations

import argparse
import sys
import time
import warnings
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench._common import write_result
from ground_station.analysis.loci import (
    laplacian_from_adjacency,
    loci,
    pinned_laplacian,
    sigma_star,
)
from ground_station.analysis.network_sim import Segment, simulate
from ground_station.analysis.paper_case import paper_controller, paper_plant


def random_graph(n: int, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = np.zeros((n, n))
    for i in range(1, n):
        j = int(rng.integers(0, i))
        A[i, j] = A[j, i] = 1.0
    for _ in range(2 * n):
        i, j = rng.integers(0, n, 2)
        if i != j:
            A[i, j] = A[j, i] = 1.0
    g = np.zeros(n)
    g[0] = 1.0
    return pinned_laplacian(laplacian_from_adjacency(A), g)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agents", type=int, default=1000)
    ap.add_argument("--sim-agents", type=int, default=100)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    K, M = paper_controller(), paper_plant()
    LG = random_graph(args.agents)
    t0 = time.perf_counter()
    ss = sigma_star(LG, K, M)
    rho = loci(LG, K, M, np.logspace(-4, 4, 500))
    t_loci = time.perf_counter() - t0
    n = args.sim_agents
    LGs = random_graph(n, seed=2)
    rng = np.random.default_rng(3)
    segs = [
        Segment(
            0.0,
            LGs,
            np.eye(n)[0],
            np.ones(n),
            np.array([4.0, 3, 2, 0, 0, 0]),
            rng.normal(size=(n, 6)),
        ),
        Segment(
            10.0,
            LGs,
            np.eye(n)[0],
            np.ones(n),
            np.array([-1.0, 5, 3.2, 0, 0, 0]),
            rng.normal(size=(n, 6)),
        ),
    ]
    t0 = time.perf_counter()
    resp = simulate(K, M, segs, 20.0, 0.01)
    t_sim = time.perf_counter() - t0
    metrics = {
        "sigma_star_loci_s": round(t_loci, 3),
        "network_sim_s": round(t_sim, 3),
        "loci_points": int(rho.size),
        "sim_samples": int(resp.y.size),
        "sigma_star": None if not np.isfinite(ss.sigma_star) else ss.sigma_star,
    }
    path = write_result("ni_analysis", metrics, {"agents": args.agents, "sim_agents": n})
    print(f"sigma* + loci, N = {args.agents}: {t_loci:.3f} s  (target < 2 s)")
    print(f"network simulation, N = {n} x 6 channels x 20 s: {t_sim:.3f} s  (target < 10 s)")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
