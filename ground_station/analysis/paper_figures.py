"""The paper's Section 7 case study written out (:func:`reproduce`, ``tiltswarm paper``): the
numbers of :func:`ground_station.analysis.paper_case.study` as ``paper.json`` beside its figures
- characteristic loci, Bode plots with the NI phase band, each case's outputs and formation."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ground_station.analysis.loci import loci, pinned_laplacian, with_uncertainty
from ground_station.analysis.paper_case import (
    CHANNELS,
    DELTA,
    G_PAPER,
    L_PAPER,
    paper_controller,
    paper_plant,
    study,
)
from tiltswarm.lti import elements


def reproduce(out_dir: Path | str) -> dict:
    """Run the three cases; write PNG figures and ``paper.json`` into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    doc, runs = study()
    M, K = paper_plant(), paper_controller()
    write_figures(out, M, K, pinned_laplacian(L_PAPER, G_PAPER), runs)
    (out / "paper.json").write_text(json.dumps(doc, indent=1))
    return doc


def write_figures(out: Path, M, K, LG, runs) -> None:
    """The characteristic loci (nominal, with the paper's delta), the Bode plots of M and K with
    the NI phase band, and each case's channels and 3D formation, as PNGs in ``out``.
    Kept in one piece: figure after figure, each a few lines of matplotlib."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # characteristic loci (Fig. 12 / 15)
    w = np.logspace(-4, 4, 1500)
    import control

    fig, axes = plt.subplots(1, 2, figsize=(12, 5))
    for label, Mx, ax in (
        ("nominal", M, axes[0]),
        ("with delta = 1/(s^2+s+1)", with_uncertainty(M, control.tf(*DELTA)), axes[1]),
    ):
        rho = loci(LG, K, Mx, w)
        for i in range(rho.shape[0]):
            for j in range(rho.shape[1]):
                z = rho[i, j]
                ax.plot(
                    z.real, z.imag, color=f"C{j}", lw=0.8, label=CHANNELS[j] if i == 0 else None
                )
                ax.plot(z.real, -z.imag, color=f"C{j}", lw=0.4, ls=":")
        ax.plot([-1.0], [0.0], "kx", ms=9, label="-1/sigma, sigma = 1")
        ax.set_xscale("symlog", linthresh=1.0)
        ax.set_yscale("symlog", linthresh=1.0)
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(0, color="k", lw=0.5)
        ax.set_title(f"characteristic loci of L_G (x) K M, {label}")
        ax.set_xlabel("Re (symlog)")
        ax.set_ylabel("Im (symlog)")
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "paper_loci.png", dpi=110)
    plt.close(fig)

    # Bode with the NI phase band
    fig, axes = plt.subplots(2, 2, figsize=(12, 7), sharex=True)
    for col, (sys, name) in enumerate(((M, "m"), (K, "k"))):
        for j, g in enumerate(elements(sys)):
            resp = np.array([complex(g(1j * x)) for x in w])
            axes[0, col].loglog(w, np.abs(resp), label=f"{name}{j + 1}")
            axes[1, col].semilogx(w, np.degrees(np.unwrap(np.angle(resp))))
        axes[1, col].axhspan(-180, 0, color="green", alpha=0.08, label="NI phase band")
        axes[0, col].set_title(f"{name}_j(jw)")
        axes[0, col].legend(fontsize=8)
        axes[1, col].set_xlabel("w [rad/s]")
        axes[1, col].legend(fontsize=8)
    axes[0, 0].set_ylabel("|.|")
    axes[1, 0].set_ylabel("phase [deg]")
    fig.tight_layout()
    fig.savefig(out / "paper_bode.png", dpi=110)
    plt.close(fig)

    for case, (resp, _) in runs.items():
        fig, axes = plt.subplots(2, 3, figsize=(13, 6.5), sharex=True)
        for j, ax in enumerate(axes.flat):
            for i in range(resp.y.shape[1]):
                ax.plot(resp.t_s, resp.y[:, i, j], color=f"C{i}", lw=1, label=f"agent {i + 1}")
                ax.plot(resp.t_s, resp.target[:, i, j], color=f"C{i}", lw=0.6, ls="--")
            ax.set_title(CHANNELS[j])
            ax.grid(True, alpha=0.3)
        axes[0, 0].legend(fontsize=7)
        for ax in axes[1]:
            ax.set_xlabel("t [s]")
        fig.suptitle(f"paper case study, {case}: outputs (solid) and r + h_i (dashed)")
        fig.tight_layout()
        fig.savefig(out / f"paper_channels_{case}.png", dpi=100)
        plt.close(fig)
        fig = plt.figure(figsize=(7, 6))
        ax = fig.add_subplot(projection="3d")
        for i in range(resp.y.shape[1]):
            ax.plot(
                resp.y[:, i, 0],
                resp.y[:, i, 1],
                resp.y[:, i, 2],
                color=f"C{i}",
                label=f"agent {i + 1}",
            )
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(f"formation, {case} (cf. Fig. {dict(ideal=17, uncertain=24, fault=25)[case]})")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / f"paper_formation_{case}.png", dpi=100)
        plt.close(fig)
