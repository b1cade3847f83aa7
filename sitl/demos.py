"""Single-vehicle demonstrations: the spiral of the paper's Fig. 4-5 and the boundary layer.

Each demo flies :class:`~sitl.vehicle.VehicleSim` (physics + onboard SMC + allocation), writes
PNG figures and a JSON of the same numbers, and returns the summary it wrote.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from onboard.params import CHANNELS, onboard_params
from onboard.setpoint import Setpoint6
from sitl.params import noiseless_sensor_params
from sitl.trajectories import Spiral
from sitl.vehicle import FlightRecord, VehicleSim

_DECIMATE_TO_HZ = 20.0


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _series(rec: FlightRecord, hz: float = _DECIMATE_TO_HZ) -> dict[str, list]:
    """Time series decimated for the JSON: time, reference and output per channel."""
    dt = float(np.median(np.diff(rec.t_s))) if len(rec.t_s) > 1 else 1.0
    step = max(1, round(1.0 / (hz * dt)))
    names = ("north_m", "east_m", "down_m", "roll_rad", "pitch_rad", "yaw_rad")
    out: dict[str, list] = {"t_s": np.round(rec.t_s[::step], 4).tolist()}
    for i, n in enumerate(names):
        out[f"ref_{n}"] = np.round(rec.reference[::step, i], 6).tolist()
        out[f"out_{n}"] = np.round(rec.output[::step, i], 6).tolist()
    return out


def spiral_metrics(rec: FlightRecord) -> dict[str, float]:
    """Tracking figures of a flight: position RMS / max error [m], attitude max [deg]."""
    e = rec.error
    pos = np.linalg.norm(e[:, :3], axis=1)
    return {
        "position_rms_m": float(np.sqrt(np.mean(pos**2))),
        "position_max_m": float(pos.max()),
        "north_rms_m": float(np.sqrt(np.mean(e[:, 0] ** 2))),
        "east_rms_m": float(np.sqrt(np.mean(e[:, 1] ** 2))),
        "down_rms_m": float(np.sqrt(np.mean(e[:, 2] ** 2))),
        "attitude_max_deg": float(np.degrees(np.abs(rec.output[:, 3:]).max())),
        "saturated_ticks": int(rec.saturated.sum()),
    }


def fly_spiral(
    out_dir: Path | str, duration_s: float = 60.0, seed: int = 0, noise: bool = True
) -> dict:
    """Fly the spiral with zero attitude; write ``spiral.png``, ``spiral_attitude.png`` and
    ``spiral.json`` into ``out_dir``. Returns the JSON content."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    traj = Spiral()
    sim = VehicleSim(sensors=None if noise else noiseless_sensor_params(), seed=seed)
    sim.hover_at(*traj.start)
    rec = sim.run(duration_s, traj)
    summary = {
        "demo": "spiral",
        "duration_s": duration_s,
        "seed": seed,
        "sensor_noise": noise,
        "trajectory": {
            "radius_m": traj.radius_m,
            "period_s": traj.period_s,
            "climb_m_s": traj.climb_m_s,
            "start_ned_m": list(traj.start),
            "ramp_s": traj.ramp_s,
        },
        "metrics": spiral_metrics(rec),
        "series": _series(rec),
    }
    plt = _pyplot()
    fig = plt.figure(figsize=(11, 4.5))
    ax = fig.add_subplot(1, 2, 1, projection="3d")
    ax.plot(
        rec.reference[:, 1],
        rec.reference[:, 0],
        -rec.reference[:, 2],
        "k--",
        lw=1,
        label="reference",
    )
    ax.plot(rec.output[:, 1], rec.output[:, 0], -rec.output[:, 2], "C0", lw=1.5, label="vehicle")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.set_zlabel("altitude [m]")
    ax.legend(loc="upper left")
    ax.set_title("Spiral tracking with SMC (cf. paper Fig. 4)")
    ax2 = fig.add_subplot(1, 2, 2)
    for i, lab in enumerate(("north", "east", "down")):
        ax2.plot(rec.t_s, 100 * rec.error[:, i], label=lab)
    ax2.set_xlabel("time [s]")
    ax2.set_ylabel("position error [cm]")
    ax2.grid(True, alpha=0.3)
    ax2.legend()
    m = summary["metrics"]
    ax2.set_title(f"RMS {100 * m['position_rms_m']:.2f} cm, max {100 * m['position_max_m']:.2f} cm")
    fig.tight_layout()
    fig.savefig(out / "spiral.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, lab in enumerate(("roll", "pitch", "yaw")):
        ax.plot(rec.t_s, np.degrees(rec.output[:, 3 + i]), label=lab)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("attitude [deg]")
    ax.set_title("Attitude during the spiral, reference zero (cf. paper Fig. 5)")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "spiral_attitude.png", dpi=110)
    plt.close(fig)
    (out / "spiral.json").write_text(json.dumps(summary, indent=1))
    return summary


def _total_variation(x: np.ndarray) -> float:
    return float(np.abs(np.diff(x, axis=0)).sum())


def boundary_layer_comparison(out_dir: Path | str, duration_s: float = 8.0) -> dict:
    """Fly the same 0.5 m x-step with ``sgn`` (BL = 0) and with the default boundary layer;
    write ``boundary_layer.png`` and ``boundary_layer.json``. Returns the JSON content.

    Chattering is measured as the total variation of the tilt and rotor-speed commands per
    second over the last half of the flight, after the step has settled.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    runs = {}
    for label, bl_zero in (("sgn", True), ("boundary layer", False)):
        over = {f"SMC_{c}_BL": 0.0 for c in CHANNELS} if bl_zero else {}
        sim = VehicleSim(sensors=noiseless_sensor_params(), onboard=onboard_params(**over))
        sim.hover_at(0.0, 0.0, -2.0)
        rec = sim.run(duration_s, Setpoint6(0.5, 0.0, -2.0))
        late = rec.t_s >= duration_s / 2
        span = duration_s / 2
        runs[label] = {
            "rec": rec,
            "tilt_variation_rad_s": _total_variation(rec.tilt_rad[late]) / span,
            "rotor_variation_rad_s2": _total_variation(rec.rotor_speed_rad_s[late]) / span,
            "final_north_error_m": float(rec.error[-1, 0]),
        }
    summary = {
        "demo": "boundary_layer",
        "step_north_m": 0.5,
        "boundary_layer_widths": {c: onboard_params()[f"SMC_{c}_BL"] for c in CHANNELS},
        "runs": {k: {kk: vv for kk, vv in v.items() if kk != "rec"} for k, v in runs.items()},
    }
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for label, r in runs.items():
        rec = r["rec"]
        axes[0].plot(rec.t_s, rec.output[:, 0], label=label)
        axes[1].plot(rec.t_s, np.degrees(rec.tilt_rad[:, 0]), label=label)
        axes[2].plot(rec.t_s, rec.rotor_speed_rad_s[:, 2], label=label)
    axes[0].set_ylabel("north [m]")
    axes[1].set_ylabel("tilt 1 [deg]")
    axes[2].set_ylabel("rotor 3 speed [rad/s]")
    axes[2].set_xlabel("time [s]")
    axes[0].set_title("0.5 m step: sgn reaching law chatters, boundary layer does not")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best")
    fig.tight_layout()
    fig.savefig(out / "boundary_layer.png", dpi=110)
    plt.close(fig)
    (out / "boundary_layer.json").write_text(json.dumps(summary, indent=1))
    return summary


def format_spiral(summary: dict) -> str:
    m = summary["metrics"]
    return (
        f"spiral {summary['duration_s']:.0f} s: position RMS {100 * m['position_rms_m']:.2f} cm, "
        f"max {100 * m['position_max_m']:.2f} cm, attitude max {m['attitude_max_deg']:.3f} deg, "
        f"saturated ticks {m['saturated_ticks']}"
    )


__all__ = ["boundary_layer_comparison", "fly_spiral", "format_spiral", "spiral_metrics"]
