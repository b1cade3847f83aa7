"""The vehicle's subcommands: ``tiltswarm sitl`` (one simulated vehicle process) and
``tiltswarm demo`` (single-vehicle demonstrations), and the MAVLink 2 signing-key flag that the
ground station's commands share.

Consumes the parsed command line; publishes nothing but the subcommands' parsers
(:func:`add_demo_parser`, :func:`add_sitl_parser`, added by :mod:`ground_station.cli`, the
entry point) and their handlers, which start a vehicle or a demonstration. Only argparse and
:mod:`sitl.launch` load with the parser: a vehicle process's start-up pays for nothing else.
"""

from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from tiltswarm.usage import CliError, usage


def _cmd_demo_spiral(args: argparse.Namespace) -> int:
    from sitl.demos import fly_spiral, format_spiral

    if not args.duration > 0:
        raise CliError(f"--duration must be positive, got {args.duration}")
    summary = fly_spiral(
        args.out, duration_s=args.duration, seed=args.seed, noise=not args.no_noise
    )
    print(format_spiral(summary))
    print(f"wrote {args.out}/spiral.png, spiral_attitude.png, spiral.json")
    return 0


def _cmd_demo_boundary_layer(args: argparse.Namespace) -> int:
    from sitl.demos import boundary_layer_comparison

    summary = boundary_layer_comparison(args.out)
    for label, r in summary["runs"].items():
        print(
            f"{label:>15}: tilt command variation {r['tilt_variation_rad_s']:.4f} rad/s, "
            f"rotor {r['rotor_variation_rad_s2']:.2f} rad/s^2"
        )
    print(f"wrote {args.out}/boundary_layer.png, boundary_layer.json")
    return 0


def signing_key(args: argparse.Namespace) -> bytes | None:
    """``--signing-key HEX``, else the ``TILTSWARM_SIGNING_KEY`` environment variable (which
    keeps the secret off command lines: ``tiltswarm up`` hands it to its vehicles that way)."""
    import os

    from sitl.launch import SIGNING_KEY_ENV

    text = args.signing_key
    what = "--signing-key"
    if text is None and os.environ.get(SIGNING_KEY_ENV):
        text, what = os.environ[SIGNING_KEY_ENV], SIGNING_KEY_ENV
    if text is None:
        return None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise CliError(f"{what}: not a hexadecimal string") from None
    if len(key) != 32:
        raise CliError(f"{what}: need 32 bytes (64 hex digits), got {len(key)}")
    return key


def signing_arg(p: argparse.ArgumentParser) -> None:
    from sitl.launch import SIGNING_KEY_ENV

    p.add_argument(
        "--signing-key",
        metavar="HEX",
        help=f"MAVLink 2 signing secret (32 bytes; default: ${SIGNING_KEY_ENV})",
    )


def _gcs_type(text: str) -> str:
    from sitl.launch import gcs_url

    try:
        return gcs_url(text)
    except ValueError as exc:  # argparse: "argument --gcs: <why>", exit status 2
        raise argparse.ArgumentTypeError(str(exc)) from None


def gcs_arg(p: argparse.ArgumentParser, what: str) -> None:
    """``--gcs URL`` (repeatable; ``tiltswarm sitl`` and ``tiltswarm up``): one more link a
    vehicle sends on to a ground station's port; ``what``: the help's first words."""
    from sitl.launch import GCS_URL_FORMS

    p.add_argument(
        "--gcs",
        action="append",
        default=[],
        type=_gcs_type,
        metavar="URL",
        help=f"{what} (repeatable): {GCS_URL_FORMS}, all meaning udpout (send to HOST:PORT), "
        "e.g. udpout:127.0.0.1:14550, where QGroundControl listens by default (MAVProxy: "
        "--master udpin:127.0.0.1:14550, then 'vehicle N' to switch)",
    )


def _floats(text: str, n: tuple[int, ...], what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise CliError(f"{what} {text!r}: expected {' or '.join(map(str, n))} numbers") from None
    if len(vals) not in n or not all(math.isfinite(v) for v in vals):
        raise CliError(f"{what} {text!r}: expected {' or '.join(map(str, n))} finite numbers")
    return vals


#: ``SYSID:VALUE``: an option's value for one vehicle of a process that hosts several.
_FOR_VEHICLE = re.compile(r"^(\d+):(.*)$", re.DOTALL)


def _per_vehicle(values, sysids: list[int], what: str) -> tuple[list[str], dict[int, list[str]]]:
    """Split an option's values into those for every vehicle and those for one (``N:VALUE``);
    a value for a vehicle the process does not host is an error naming it."""
    common: list[str] = []
    own: dict[int, list[str]] = {s: [] for s in sysids}
    for v in values:
        m = _FOR_VEHICLE.match(v)
        if m is None:
            common.append(v)
            continue
        sysid = int(m.group(1))
        if sysid not in own:
            raise CliError(
                f"{what} {v!r}: vehicle {sysid} is not one of this process's ({_ids(sysids)})"
            )
        own[sysid].append(m.group(2))
    return common, own


def _ids(sysids: list[int]) -> str:
    return ", ".join(map(str, sysids))


def _one(values, sysids, what: str, default: str) -> dict[int, str]:
    """A single-valued option: the last value for every vehicle, then each vehicle's own."""
    common, own = _per_vehicle(values, sysids, what)
    base = common[-1] if common else default
    return {s: (own[s][-1] if own[s] else base) for s in sysids}


def _sitl_configs(args: argparse.Namespace) -> list:
    """The :class:`~sitl.process.VehicleConfig` of every vehicle ``--sysid`` names, each
    option's value for every vehicle or, as ``SYSID:VALUE``, for one."""
    from sitl.host import HostError, parse_sysids

    try:
        sysids = parse_sysids(args.sysid)
    except HostError as exc:
        raise CliError(str(exc)) from None
    from sitl.uncertainty import parse_specs

    common_u, own_u = _per_vehicle(args.uncertainty, sysids, "--uncertainty")
    try:  # before the vehicle's modules load: a bad delta costs nothing
        uncertainty = {s: parse_specs([*common_u, *own_u[s]]) for s in sysids}
    except ValueError as exc:
        raise CliError(str(exc)) from None
    from sitl.process import FaultSpec, VehicleConfig, parse_clock

    parse_clock(args.clock)
    home = _floats(args.home, (3,), "--home")
    if not (-90 <= home[0] <= 90 and -180 <= home[1] <= 180):
        raise CliError(f"--home {args.home!r}: latitude or longitude out of range")
    common_m, own_m = _per_vehicle(args.mavlink, sysids, "--mavlink")
    if common_m and len(sysids) > 1:
        raise CliError(
            f"--mavlink {common_m[0]!r}: with several vehicles in a process each link is one "
            "vehicle's: give it as SYSID:URL (a ground station every vehicle sends to: --gcs)"
        )
    starts = _one(args.start, sysids, "--start", "0,0")
    yaws = _one(args.yaw_deg, sysids, "--yaw-deg", "0")
    seeds = _one(args.seed, sysids, "--seed", "0")
    common_p, own_p = _per_vehicle(args.param, sysids, "--param")
    common_f, own_f = _per_vehicle(args.fault, sysids, "--fault")
    key = signing_key(args)
    if args.duration is not None and not args.duration > 0:
        raise CliError(f"--duration must be positive, got {args.duration}")
    configs = []
    for s in sysids:
        urls = [*common_m, *own_m[s]] or [f"udpin:127.0.0.1:{14540 + s}"]
        urls = list(dict.fromkeys([*urls, *args.gcs]))  # --gcs: links after the first (link_for)
        start = _floats(starts[s], (2, 3), "--start")
        start = (start[0], start[1], start[2] if len(start) == 3 else 0.0)
        params = {}
        for item in [*common_p, *own_p[s]]:
            name, sep, value = item.partition("=")
            if not sep:
                raise CliError(f"--param {item!r}: expected NAME=VALUE")
            try:
                params[name.strip()] = float(value)
            except ValueError:
                raise CliError(f"--param {item!r}: value is not a number") from None
        try:
            seed = int(seeds[s])
        except ValueError:
            raise CliError(f"--seed {seeds[s]!r}: not a whole number") from None
        yaw = _floats(yaws[s], (1,), "--yaw-deg")[0]
        configs.append(
            VehicleConfig(
                sysid=s,
                mavlink_urls=urls,
                clock=args.clock,
                log_dir=None if args.no_log else Path(args.log),
                home=home,
                start_ned=start,
                start_yaw_rad=math.radians(yaw),
                seed=seed,
                signing_key=key,
                params=params,
                faults=[FaultSpec.parse(f) for f in [*common_f, *own_f[s]]],
                duration_s=args.duration if args.duration is not None else math.inf,
                uncertainty=uncertainty[s],
            )
        )
    return configs


#: The compiled entries a ``tiltswarm sitl`` process calls (:func:`tiltswarm.jit.warm` loads
#: them before the loop): the physics step, the sensor estimate, the flight controller's tick
#: and the allocator alone (a blind descent)
SITL_KERNELS = ("physics_step", "estimate_entry", "fc_entry", "allocate_entry")


def _cmd_sitl(args: argparse.Namespace) -> int:
    import os

    # before numpy loads: a vehicle's matrices are 6x6, and OpenBLAS's thread pool only costs
    # start-up (about 0.1 s of CPU a process, which 30 vehicles started at once feel)
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    configs = _sitl_configs(args)
    from sitl.host import HostError
    from sitl.host import main as host_main
    from tiltswarm.jit import warm

    warm(names=SITL_KERNELS)  # says so when the on-disk cache is cold (a first run)
    try:
        return host_main(configs, control_stdin=args.control_stdin)
    except HostError as exc:
        raise CliError(str(exc)) from None


def add_demo_parser(sub: argparse._SubParsersAction) -> None:
    """``tiltswarm demo spiral | boundary-layer``."""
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
    demo.set_defaults(func=lambda a: usage(demo))


def _sitl_vehicle_args(st: argparse.ArgumentParser) -> None:
    """The options of the vehicles themselves: log, home and start, seed, parameters,
    faults, uncertainty, run length, control."""
    st.add_argument("--log", default="logs", metavar="DIR", help="flight-log folder")
    st.add_argument("--no-log", action="store_true", help="write no flight log")
    st.add_argument(
        "--home",
        default="47.397742,8.545594,488.0",
        metavar="LAT,LON,ALT",
        help="home (origin of local NED) in degrees and metres AMSL",
    )
    st.add_argument(
        "--start",
        action="append",
        default=[],
        metavar="N,E[,D]",
        help="start position in the home frame [m] (default 0,0)",
    )
    st.add_argument(
        "--yaw-deg", action="append", default=[], metavar="DEG", help="start heading [deg]"
    )
    st.add_argument(
        "--seed", action="append", default=[], metavar="N", help="sensor-noise seed (default 0)"
    )
    signing_arg(st)
    st.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="set a parameter at start (SIM_, SENS_ or vehicle; repeatable)",
    )
    st.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="SPEC",
        help="schedule a fault, e.g. rotor:2@10 (repeatable)",
    )
    st.add_argument(
        "--uncertainty",
        action="append",
        default=[],
        metavar="CHANNEL:KIND:NUM:DEN",
        help="a stable, proper delta(s) on one channel (x y z phi theta psi), applied on board "
        "in OFFBOARD: KIND input (the tracked setpoint becomes u + delta u), output (the "
        "reported output becomes y + delta y) or additive (y + delta u); NUM, DEN in descending "
        "powers of s, e.g. x:input:1:1,1,1 for 1/(s^2+s+1) (repeatable, one per channel)",
    )
    st.add_argument("--duration", type=float, help="stop after this much simulation time [s]")
    st.add_argument(
        "--control-stdin",
        action="store_true",
        help="read lines 'kill SYSID' on standard input: that vehicle ends as a killed process "
        "does (how tiltswarm up injects a kill fault into a vehicle sharing a process)",
    )


def add_sitl_parser(sub: argparse._SubParsersAction) -> None:
    """``tiltswarm sitl``: one vehicle process."""
    st = sub.add_parser(
        "sitl",
        help="one simulated vehicle speaking MAVLink 2",
        description="One software-in-the-loop tricopter: physics, onboard flight software, "
        "MAVLink 2 links and an MCAP flight log. Faults: KIND[:INSTANCE]@T[:DURATION] with "
        "KIND rotor, tilt, sensor, link or software (e.g. rotor:2@10, link@12:3, software@6).",
    )
    st.add_argument(
        "--sysid",
        required=True,
        metavar="IDS",
        help="MAVLink system id (1..255), or several - a range 1-8 or a list 1,3,5-8 - for "
        "one process flying several vehicles, each with its own links, parameters, seed, "
        "faults and log; an option's value for one of them: SYSID:VALUE (e.g. --seed 3:17, "
        "--mavlink 3:udpin:127.0.0.1:14543, --param 3:SIM_MASS=1.2)",
    )
    st.add_argument(
        "--mavlink",
        action="append",
        metavar="URL",
        default=[],
        help="udpin:HOST:PORT or udpout:HOST:PORT (repeatable); "
        "default udpin:127.0.0.1:<14540+sysid>",
    )
    gcs_arg(
        st,
        "a ground station the vehicle also streams its telemetry to and obeys commands from, "
        "besides its --mavlink links",
    )
    st.add_argument(
        "--clock",
        default="realtime",
        help="realtime | speedup:F | lockstep (lockstep: the vehicle steps when its ground "
        "station, sysid 255, grants a step over MAVLink)",
    )
    _sitl_vehicle_args(st)
    st.set_defaults(func=_cmd_sitl)
