"""The ``tiltswarm`` command line.

Subcommands arrive with their issues; each has ``--help``. Bad input exits non-zero with a
one-line reason on stderr.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path

from tiltswarm import __version__


class CliError(Exception):
    """Bad input from the user: reported as one line on stderr, exit status 2."""


def _cmd_demo_spiral(args: argparse.Namespace) -> int:
    from sitl.demos import fly_spiral, format_spiral

    if not args.duration > 0:
        raise CliError(f"--duration must be positive, got {args.duration}")
    summary = fly_spiral(args.out, duration_s=args.duration, seed=args.seed,
                         noise=not args.no_noise)  # fmt: skip
    print(format_spiral(summary))
    print(f"wrote {args.out}/spiral.png, spiral_attitude.png, spiral.json")
    return 0


def _cmd_demo_boundary_layer(args: argparse.Namespace) -> int:
    from sitl.demos import boundary_layer_comparison

    summary = boundary_layer_comparison(args.out)
    for label, r in summary["runs"].items():
        print(f"{label:>15}: tilt command variation {r['tilt_variation_rad_s']:.4f} rad/s, "
              f"rotor {r['rotor_variation_rad_s2']:.2f} rad/s^2")  # fmt: skip
    print(f"wrote {args.out}/boundary_layer.png, boundary_layer.json")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tiltswarm",
        description="Flight-stack software for swarms of multi-tilt tricopters.",
    )
    parser.add_argument("--version", action="version", version=f"tiltswarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    demo = sub.add_parser("demo", help="single-vehicle demonstrations (figures + JSON)")
    demo_sub = demo.add_subparsers(dest="demo", metavar="DEMO")
    sp = demo_sub.add_parser("spiral", help="fly the spiral of the paper's Fig. 4-5")
    sp.add_argument("--out", type=Path, default=Path("out/spiral"), help="output folder")
    sp.add_argument("--duration", type=float, default=60.0, help="flight time [s]")
    sp.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    sp.add_argument("--no-noise", action="store_true", help="perfect state estimate")
    sp.set_defaults(func=_cmd_demo_spiral)
    bl = demo_sub.add_parser(
        "boundary-layer", help="sgn versus boundary-layer reaching law (chattering figure)"
    )
    bl.add_argument("--out", type=Path, default=Path("out/boundary_layer"), help="output folder")
    bl.set_defaults(func=_cmd_demo_boundary_layer)
    demo.set_defaults(func=lambda a: _usage(demo))
    return parser


def _usage(parser: argparse.ArgumentParser) -> int:
    parser.print_help(sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        return _usage(parser)
    try:
        return int(args.func(args))
    except CliError as exc:
        print(f"tiltswarm: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # ParamError and other bad-input errors
        print(f"tiltswarm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
