"""NI / SNI / SPR checks, characteristic loci, sigma*, network simulation, paper case study."""

import json
import subprocess

import control
import numpy as np
import pytest

from ground_station.analysis.loci import (
    GraphError,
    closed_loop_stable,
    in_u_class,
    laplacian_from_adjacency,
    loci,
    loci_general,
    negative_crossings,
    pinned_laplacian,
    sigma_star,
)
from ground_station.analysis.network_sim import Segment, simulate
from ground_station.analysis.paper_case import (
    G_PAPER,
    L_PAPER,
    paper_controller,
    paper_plant,
    records,
    run,
)
from identification.ni_properties import (
    PropertyError,
    classify,
    ni_lemma,
    ni_lemma_siso,
    siso_properties,
)
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.lti import diagonal_tf

s = control.tf("s")


# ------------------------------------------------------------------ classification
def test_paper_examples_g1_to_g3_are_mixed_in_the_frequency_sense():
    G1 = (s + 1) / ((s + 6) * (s**2 + 4 * s + 8))
    G2 = (s + 1) / (s**2 + 8 * s + 32)
    G3 = (s + 1) / (s + 10) ** 3
    for g in (G1, G2, G3):
        p = siso_properties(g)
        assert p.is_mixed and not p.is_ni
        assert p.sni_bands and p.spr_bands
        assert p.sni_bands[-1][1] == np.inf  # SNI at high frequency
    assert siso_properties(G2).is_spr  # G2 is SPR throughout, NI only above sqrt(24)
    assert siso_properties(G2).sni_bands[0][0] == pytest.approx(np.sqrt(24), rel=1e-6)
    p1 = siso_properties(G1)
    assert not p1.is_spr and p1.spr_bands[0][1] < p1.sni_bands[-1][1]


def test_paper_example_g4_is_mixed_in_the_diagonal_sense():
    G4 = diagonal_tf([1 / (s + 1), 1 / (s**2 + s + 1), (s + 2) / (s**2 + 8 * s + 20)])
    c = classify(G4)
    assert c.labels == ["SNI", "SNI", "SPR"]
    assert c.is_mixed_diagonal and c.is_mixed and not c.is_ni and not c.is_spr


@pytest.mark.parametrize(
    ("g", "label"),
    [
        (1 / (s + 1), "SNI"),
        (1 / (s**2 + 0.2 * s + 4), "SNI"),  # lightly damped mode
        (3 / ((s + 1) * (s + 2)), "SNI"),
        ((s + 3) / ((s + 1) * (s + 2)), "SNI"),  # zero to the left of the poles
        ((1 - s) / (s + 1) ** 2, "none"),  # non-minimum phase
        (1 / (s + 1) ** 3, "none"),  # phase below -180 deg
        (s / (s + 1), "none"),  # Re g(0) = 0, Im > 0
        ((s + 2) / (s + 100), "SPR"),
        (-1 / (s + 1), "none"),
    ],
)
def test_known_cases(g, label):
    assert siso_properties(g).label == label


def test_frequency_test_and_ni_lemma_agree_on_200_random_stable_systems():
    rng = np.random.default_rng(2026)
    n_ni = 0
    for _ in range(200):
        order = int(rng.integers(1, 5))
        poles: list[complex] = []
        while len(poles) < order:
            if order - len(poles) >= 2 and rng.random() < 0.5:
                wn, z = 10 ** rng.uniform(-1, 1), rng.uniform(0.05, 1.0)
                poles += [
                    complex(-z * wn, wn * np.sqrt(1 - z * z)),
                    complex(-z * wn, -wn * np.sqrt(1 - z * z)),
                ]
            else:
                poles.append(-(10 ** rng.uniform(-1, 1)))
        num = rng.normal(size=int(rng.integers(0, order)) + 1)
        if rng.random() < 0.5:
            num = np.abs(num)
        g = control.tf(num, np.real(np.poly(poles)))
        freq = siso_properties(g).is_ni
        cert = ni_lemma_siso(g)
        assert freq == cert.feasible, (g, cert.status)
        if cert.feasible:
            n_ni += 1
            assert np.all(np.linalg.eigvalsh(cert.P) > 0)
            assert cert.lyapunov_eigs.max() <= 1e-6 * np.abs(cert.lyapunov_eigs).max() + 1e-12
    assert 40 < n_ni < 160  # both verdicts well represented


def test_ni_lemma_certificate_for_paper_models():
    for g in (
        control.tf([2.3662e-5, 3.515e-5], [1, 0.006301, 4.357e-5]),
        control.tf([1.419e-14, 1.49e-4], [1, 0.003192, 1.325e-4]),
    ):
        c = ni_lemma_siso(g)
        assert c.feasible, c.status
        ss = control.tf2ss(g)
        assert np.allclose(ss.B.ravel(), -(ss.A @ c.P @ ss.C.T).ravel(), rtol=1e-4, atol=1e-8)


def test_bad_systems_are_named():
    with pytest.raises(PropertyError, match="right half-plane"):
        siso_properties(1 / (s - 1))
    with pytest.raises(PropertyError, match="improper"):
        siso_properties((s**2 + 1) / (s + 1))
    with pytest.raises(PropertyError, match="not square"):
        classify(control.tf([[[1], [1]]], [[[1, 1], [1, 2]]]))
    with pytest.raises(PropertyError, match="not diagonal"):
        classify(control.tf([[[1], [1]], [[0], [1]]], [[[1, 1], [1, 2]], [[1], [1, 3]]]))
    with pytest.raises(PropertyError, match="singular"):
        ni_lemma([[0.0]], [[1.0]], [[1.0]])
    with pytest.raises(PropertyError, match="symmetric"):
        ni_lemma(-np.eye(2), np.eye(2), np.eye(2), [[0, 1], [0, 0]])


# ------------------------------------------------------------------ graphs
def test_graph_checks():
    with pytest.raises(GraphError, match="undirected"):
        pinned_laplacian([[1, -1], [0, 0]], [1, 0])
    with pytest.raises(GraphError, match="not connected"):
        pinned_laplacian(laplacian_from_adjacency([[0, 1, 0], [1, 0, 0], [0, 0, 0]]), [1, 0, 0])
    with pytest.raises(GraphError, match="pinned"):
        pinned_laplacian(L_PAPER, np.zeros(6))
    with pytest.raises(GraphError, match="pinning gains"):
        pinned_laplacian(L_PAPER, [1, 0])
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    assert np.linalg.eigvalsh(LG) == pytest.approx(
        [0.1158, 1.697, 2.283, 4.217, 5.303, 5.385], abs=2e-3
    )


def _random_connected_graph(rng, n):
    A = np.zeros((n, n))
    for i in range(1, n):  # a random spanning tree, then extra edges
        j = int(rng.integers(0, i))
        A[i, j] = A[j, i] = rng.uniform(0.5, 2.0)
    for _ in range(n):
        i, j = rng.integers(0, n, 2)
        if i != j:
            A[i, j] = A[j, i] = rng.uniform(0.5, 2.0)
    g = np.zeros(n)
    g[rng.integers(0, n)] = 1.0
    return pinned_laplacian(laplacian_from_adjacency(A), g)


@pytest.mark.parametrize("seed", range(8))
def test_closed_loop_stable_just_below_sigma_star_unstable_just_above(seed):
    rng = np.random.default_rng(seed)
    LG = _random_connected_graph(rng, int(rng.integers(3, 12)))
    # a realistic loop: SMC-like plant with roll-off and an SNI or SPR controller
    M = diagonal_tf([28 / ((s + 1.4) * (s + 20)) * 30 / (s + 30), 1 / ((s + 1) * (s + 3))])
    K = diagonal_tf(
        [
            rng.uniform(1, 20) / (s + rng.uniform(1, 20)),
            rng.uniform(1, 20) * (s + 2) / (s + rng.uniform(5, 50)),
        ]
    )
    ss = sigma_star(LG, K, M)
    assert np.isfinite(ss.sigma_star)
    assert closed_loop_stable(LG, K, M, 0.99 * ss.sigma_star)
    assert not closed_loop_stable(LG, K, M, 1.01 * ss.sigma_star)
    # the fault case: any per-agent sigma_i in [0, sigma*] (Proposition 1)
    sig = rng.uniform(0, 0.99 * ss.sigma_star, LG.shape[0])
    sig[0] = 0.0
    assert closed_loop_stable(LG, K, M, sig)


def test_loci_are_eigenvalues_of_the_kronecker_product():
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    K = diagonal_tf([5 / (s + 2), (s + 2) / (s + 9)])
    M = diagonal_tf([1 / ((s + 1) * (s + 2)), 2 / (s + 3)])
    w = np.array([0.1, 1.0, 7.0])
    rho = loci(LG, K, M, w).reshape(-1, 3)

    def km(x):
        return np.diag(
            [complex(K[0, 0](1j * x) * M[0, 0](1j * x)), complex(K[1, 1](1j * x) * M[1, 1](1j * x))]
        )

    general = loci_general(LG, km, w)
    for k in range(3):
        assert np.sort_complex(rho[:, k]) == pytest.approx(np.sort_complex(general[k]), rel=1e-9)


def test_negative_crossings_exact():
    # 1/(s+1)^3 crosses at w = sqrt(3), value -1/8
    cr = negative_crossings(np.array([1.0]), np.poly([-1, -1, -1]))
    assert cr[0][0] == pytest.approx(np.sqrt(3)) and cr[0][1] == pytest.approx(-0.125)


def test_u_class_membership():
    assert in_u_class(1 / (s**2 + s + 1))  # the paper's delta
    assert in_u_class((s + 2) / (s + 5))
    assert not in_u_class(1 / (s + 1) ** 3)  # phase below -pi
    assert not in_u_class(-1 / (s + 1))  # delta(0) < 0


def test_unstable_plant_or_improper_controller_refused():
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    with pytest.raises(PropertyError, match="not stable"):
        sigma_star(LG, diagonal_tf([1 / (s + 1)]), diagonal_tf([1 / (s - 1)]))
    with pytest.raises(PropertyError, match="improper"):
        sigma_star(LG, diagonal_tf([s**2 / (s + 1)]), diagonal_tf([1 / (s + 1)]))
    with pytest.raises(PropertyError, match="channels"):
        sigma_star(LG, diagonal_tf([1 / (s + 1)]), diagonal_tf([1 / (s + 1), 1 / (s + 2)]))


# ------------------------------------------------------------------ network simulation
def test_network_simulation_matches_python_control_for_one_agent():
    K = diagonal_tf([4 / (s + 3)])
    M = diagonal_tf([2 / ((s + 1) * (s + 2))])
    seg = Segment(
        0.0, np.array([[1.0]]), np.array([1.0]), np.ones(1), np.array([1.5]), np.zeros((1, 1))
    )
    resp = simulate(K, M, [seg], 10.0, 0.01)
    cl = control.feedback(4 / (s + 3) * 2 / ((s + 1) * (s + 2)), 1)
    ref = control.forced_response(cl, resp.t_s, 1.5 * np.ones_like(resp.t_s)).outputs
    assert np.max(np.abs(resp.y[:, 0, 0] - ref)) < 1e-6


def test_paper_design_stable_at_sigma_1_and_settles_within_5_s():
    LG = pinned_laplacian(L_PAPER, G_PAPER)
    assert closed_loop_stable(LG, paper_controller(), paper_plant(), 1.0)
    assert np.isinf(sigma_star(LG, paper_controller(), paper_plant()).sigma_star)
    resp, agents = run("ideal")
    recs = [r for r in records("ideal", resp, agents) if r["peak_err"] > 1e-6]
    assert max(r["settle_s"] for r in recs) < 5.0
    assert max(r["final_err"] for r in recs) < 1e-3
    # the other reading of the SPR gain does not reproduce the paper's claim
    resp2, _ = run("ideal", spr_gain=1e6)
    slow = [r for r in records("ideal", resp2, agents) if r["peak_err"] > 1e-6]
    assert any(r["settle_s"] is None or r["settle_s"] > 5.0 for r in slow)


def test_fault_case_reforms_with_five_agents():
    resp, agents = run("fault")
    assert 3 not in agents and len(agents) == 5
    late = resp.t_s > 18.0
    err = np.abs(resp.error[late][:, agents, :]).max()
    assert err < 0.01


@pytest.mark.slow
def test_tiltswarm_paper_writes_figures_and_json(tmp_path):
    out = tmp_path / "paper"
    r = subprocess.run(
        [*tiltswarm_cmd(), "paper", "--out", str(out), "--json", str(tmp_path / "summary.json")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    for name in (
        "paper_loci.png",
        "paper_bode.png",
        "paper_channels_ideal.png",
        "paper_channels_uncertain.png",
        "paper_channels_fault.png",
        "paper_formation_ideal.png",
        "paper_formation_uncertain.png",
        "paper_formation_fault.png",
    ):
        assert (out / name).read_bytes()[:4] == b"\x89PNG", name
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert set(doc) >= {"sigma_star", "records", "classes"}
    assert {r["case"] for r in doc["records"]} == {"ideal", "uncertain", "fault"}
    assert {(r["channel"], r["phase"]) for r in doc["records"]} == {
        (c, p) for c in ("x", "y", "z", "phi", "theta", "psi") for p in (0, 1)
    }
    assert doc["classes"]["m1"] == "SNI" and doc["classes"]["k1"] == "SNI"
    assert doc["classes"]["k2"] == "SPR"
    full = json.loads((out / "paper.json").read_text())
    assert len(full["series"]["ideal"]["t_s"]) > 100
