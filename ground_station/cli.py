"""The ``tiltswarm`` command line: the entry point, on top of every package (nothing imports it).

Subcommands arrive with their issues; each has ``--help``. Bad input exits non-zero with a
one-line reason on stderr. The vehicle's subcommands (``sitl``, ``demo``) are
:mod:`sitl.commands`; the rest are here, each handler importing what it runs only when it runs,
so that a vehicle process starts without the ground station or identification loaded.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from sitl.commands import add_demo_parser, add_sitl_parser, gcs_arg, signing_arg, signing_key
from tiltswarm import __version__
from tiltswarm.usage import CliError, usage


def _cmd_robustness(args: argparse.Namespace) -> int:
    from ground_station.design.robustness import run

    only = None if args.cases is None else [c for c in args.cases.split(",") if c]
    doc = run(_load_mission(args.mission), args.out, only, not args.no_figures)
    bad = [r["name"] for r in doc["cases"] if not r["as_expected"]]
    print(f"wrote {Path(args.out) / 'robustness.json'}")
    if bad:
        print(f"not as expected: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0


def _cmd_predict(args: argparse.Namespace) -> int:
    import json

    from ground_station.design.predict import (
        compare,
        lag_model_path,
        predict_phases,
        summary_losses,
        table_lines,
    )
    from ground_station.summary import SETTLE_TOLERANCE_M

    try:
        summary = json.loads(Path(args.summary).read_text())
    except (OSError, ValueError) as exc:
        raise CliError(f"summary {args.summary}: {exc}") from None
    mission = _load_mission(args.mission)
    sigma = args.sigma if args.sigma is not None else summary.get("design", {}).get("sigma")
    if sigma is None:
        raise CliError(f"summary {args.summary} has no design sigma: give --sigma")
    model = args.model or lag_model_path()
    pred = predict_phases(
        mission, model, sigma, losses=summary_losses(summary), clip=not args.no_clip
    )
    rows = compare(summary, pred)
    print(f"model {model}, sigma {sigma:.4g}, band {SETTLE_TOLERANCE_M * 100:g} cm")
    print("\n".join(table_lines(rows)))
    if args.json:
        Path(args.json).write_text(json.dumps({"model": str(model), "rows": rows}, indent=1))
    return 0 if all(r["within"] for r in rows) else 1


def _cmd_lag_model(args: argparse.Namespace) -> int:
    from ground_station.design.pooled_fit import lag_model_toml

    text = lag_model_toml(args.run, args.prior, args.source)
    header = (
        "# The SITL vehicle's closed loop u -> y with the loop's lag (third order, NI):\n"
        "#   tiltswarm up --clock lockstep --log RUN\n"
        f"#   tiltswarm lag-model RUN --prior {args.prior} --out {args.out}\n"
        "# (docs/identification.md, 'A model that predicts the flight')\n"
    )
    Path(args.out).write_text(header + text)
    print(f"wrote {args.out}")
    return 0


def _cmd_layout(args: argparse.Namespace) -> int:
    from ground_station.view.layout import DEFAULT_AGENTS, LAYOUT_FILE, write_layout

    n = args.agents or len(DEFAULT_AGENTS)
    if n < 1:
        raise CliError(f"--agents must be at least 1, got {n}")
    out = write_layout(args.out or LAYOUT_FILE, range(1, n + 1))
    print(f"wrote {out} ({n} agents)")
    return 0


def _cmd_paper(args: argparse.Namespace) -> int:
    import json

    from ground_station.analysis.paper_figures import reproduce

    doc = reproduce(args.out)
    if args.json is not None:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(
            json.dumps({k: v for k, v in doc.items() if k != "series"}, indent=1)
        )
    ss = doc["sigma_star"]
    print(
        f"sigma* = {'unbounded (no negative real-axis crossing)' if ss is None else ss}, "
        f"stable at sigma = 1: {doc['stable_at_sigma_1']}"
    )
    print(f"sigma* with delta = 1/(s^2+s+1): {doc['sigma_star_uncertain']:.3g}")
    print("classes: " + ", ".join(f"{k} {v}" for k, v in doc["classes"].items()))
    for case in ("ideal", "uncertain", "fault"):
        worst = [r["settle_s"] for r in doc["records"] if r["case"] == case and r["peak_err"] > 0]
        unsettled = sum(1 for w in worst if w is None)
        fin = [w for w in worst if w is not None]
        print(
            f"{case:>9}: slowest 2 % settling {max(fin):.2f} s"
            + (f", {unsettled} channel-phases not settled" if unsettled else "")
        )
    ev = doc["spr_gain_evidence"]
    print(
        "SPR gain reading: "
        + "; ".join(
            f"{k}: slowest pole {v['slowest_pole']:.3f}, "
            f"settles within 5 s: {v['settles_within_5_s']}"
            for k, v in ev.items()
        )
    )
    print(f"wrote {args.out}/paper.json and PNG figures")
    return 0


def _cmd_excite(args: argparse.Namespace) -> int:
    from ground_station.runtime.excite import fly, start_sitl
    from ground_station.runtime.vehicle_link import VehicleLink
    from identification.excite import ExcitationPlan, amplitude_from_text

    try:
        amp = amplitude_from_text(args.amplitude) if args.amplitude else None
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.signal not in ("square", "prbs"):
        raise CliError(f"--signal {args.signal!r}: square or prbs")
    if not (args.period > 0 and args.periods >= 1 and args.hover > 0.3):
        raise CliError("--period must be positive, --periods >= 1, --hover > 0.3 m")
    if not 3 <= args.prbs_order <= 12:
        raise CliError(f"--prbs-order {args.prbs_order}: 3..12")
    kw = {
        "hover_m": args.hover,
        "period_s": args.period,
        "periods": args.periods,
        "signal": args.signal,
        "prbs_order": args.prbs_order,
    }
    plan = ExcitationPlan(**kw, amplitude=amp) if amp else ExcitationPlan(**kw)
    proc = None
    url = args.mavlink
    if args.start_sitl:
        from sitl.launch import free_udp_port

        port = free_udp_port()
        proc = start_sitl(args.sysid, port, Path(args.log), args.clock, args.seed)
        url = f"udpout:127.0.0.1:{port}"
    elif url is None:
        url = f"udpout:127.0.0.1:{14540 + args.sysid}"
    print(
        f"excitation flight: {plan.duration_s:.0f} s of excitation, {plan.signal}, "
        f"period {plan.period_s} s x {plan.periods}, vehicle {args.sysid} on {url}"
    )
    try:
        # heartbeats every 20 ms of wall time: 1 s of simulation even at speedup:50
        with VehicleLink(url, args.sysid, heartbeat_period_s=0.02) as link:
            fly(link, plan)
    except (TimeoutError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    finally:
        if proc is not None:
            proc.terminate()
            proc.wait(20)
    if args.start_sitl:
        print(f"flight log in {args.log}/")
    return 0


def _cmd_identify(args: argparse.Namespace) -> int:
    from identification.from_log import POOR_FIT_PERCENT, identify_log, load_prior, write_outputs

    if not Path(args.log).is_file():
        raise CliError(f"{args.log}: no such file")
    if args.laguerre_pole is not None and not args.laguerre_pole > 0:
        raise CliError(f"--laguerre-pole must be positive, got {args.laguerre_pole}")
    pole = args.laguerre_pole if args.laguerre_pole is not None else 1.0
    if args.form not in ("po-moesp", "eiv"):
        raise CliError(f"--form {args.form!r}: po-moesp or eiv")
    if args.initial_condition not in ("estimate", "lead-in"):
        raise CliError(f"--initial-condition {args.initial_condition!r}: estimate or lead-in")
    prior = load_prior(args.prior) if args.prior else None
    data, results = identify_log(args.log, pole, args.order, args.form, args.initial_condition)
    out = Path(args.out)
    figs = Path(args.figures) if args.figures else out.parent
    poor = [ch for ch, r in results.items() if r["summary"]["poor"]]
    withheld = bool(poor) and not args.allow_poor
    doc = write_outputs(
        args.log, data, results, None if withheld else out, figs, args.json, prior, args.prior
    )
    if not data.complete:
        print(f"note: the log is incomplete ({data.problem}); used {data.duration_s:.1f} s")
    for ch, s in doc["channels"].items():
        if not s["excited"]:
            e = s["input_excitation"]
            src = f"taken from {args.prior}" if s["from_prior"] else "left out"
            print(
                f"{ch:>5}: not excited (setpoint movement {e['ratio']:.2g} x the output noise, "
                f"want >= 3): {src}"
            )
            continue
        print(
            f"{ch:>5}: order {s['order']}, validation fit {s['fit_percent']:6.2f} % "
            f"(unconstrained {s['fit_percent_unconstrained']:6.2f} %, estimation "
            f"{s['fit_percent_estimation']:6.2f} %), NI {s['is_ni']}, DC gain "
            f"{s['dc_gain']:.3f}, bandwidth {s['bandwidth_rad_s']:.2f} rad/s"
        )
        for w in s["warnings"]:
            print(f"       warning: {w}")
    for ch, c in doc.get("comparison", {}).items():
        print(
            f"{ch:>5}: against {args.prior}: DC gain {c['dc_gain']:.3f} / "
            f"{c['dc_gain_prior']:.3f}, bandwidth {c['bandwidth_rad_s']:.2f} / "
            f"{c['bandwidth_prior_rad_s']:.2f} rad/s (x {c['bandwidth_ratio']:.2f})"
        )
    extra = f", {args.json}" if args.json else ""
    if withheld:
        print(
            f"error: validation fit below {POOR_FIT_PERCENT:g} % on {', '.join(poor)}: {out} "
            "not written "
            f"(--allow-poor writes it); figures in {figs}{extra}",
            file=sys.stderr,
        )
        return 3
    if poor:
        print(f"warning: {out} holds poor models ({', '.join(poor)}), written as --allow-poor asks")
    print(f"wrote {out}, figures in {figs}{extra}")
    return 0


def _load_mission(path, links=()):
    """The mission file (or the built-in mission), with ``--link`` items over its [links]."""
    from dataclasses import replace

    from ground_station.mission import default_mission, load_mission
    from tiltswarm.impair import LinkSpecError

    m = default_mission() if path is None else load_mission(path)
    if links:
        try:
            m = replace(m, links=m.links.with_cli(links, m.sysids))
        except LinkSpecError as exc:
            raise CliError(str(exc)) from None
    return m


def _link_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--link",
        action="append",
        default=[],
        metavar="WHICH:SPEC",
        help="simulated link impairment over the mission's [links] (repeatable): WHICH is all, "
        "mavlink, zenoh or an agent id; SPEC e.g. loss=20,burst=2:30,latency=200,jitter=50,"
        "reorder=5,blackout=22+3 (percent, ms, mission seconds)",
    )


def _foxglove_arg(p: argparse.ArgumentParser) -> None:
    from ground_station.view.live import DEFAULT_PORT

    p.add_argument(
        "--foxglove",
        nargs="?",
        const=DEFAULT_PORT,
        metavar="PORT",
        help=f"serve the ground station's topics (3D scene, errors, events) live on a Foxglove "
        f"WebSocket at ws://127.0.0.1:PORT (default {DEFAULT_PORT}; 0 picks a free port and "
        "prints it; docs/viewing.md)",
    )


def _foxglove_port(args: argparse.Namespace) -> int | None:
    """``--foxglove``'s port; ``--foxglove MISSION.toml`` (the optional port took the mission
    file) is the default port and that mission."""
    from ground_station.view.live import DEFAULT_PORT

    v = args.foxglove
    if v is None or isinstance(v, int):
        return v
    try:
        return int(v)
    except ValueError:
        if getattr(args, "mission", None) is None and v.endswith(".toml"):
            args.mission = v
            return DEFAULT_PORT
        raise CliError(f"--foxglove {v!r}: expected a TCP port number") from None


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{v}: must be at least 1")
    return v


def _zenoh_auth(args: argparse.Namespace):
    from tiltswarm.zenoh_util import zenoh_auth_from

    return zenoh_auth_from(args.zenoh_auth)


def _cmd_up(args: argparse.Namespace) -> int:
    from ground_station.runtime.up import up
    from sitl.process import parse_clock

    foxglove = _foxglove_port(args)
    parse_clock(args.clock)
    auth = _zenoh_auth(args)
    mission = _load_mission(args.mission, args.link)
    key = signing_key(args)
    from ground_station.runtime.up import LOG_FIGURES, split_agents
    from ground_station.view.progress import Progress

    if args.gs_processes is not None:
        try:
            split_agents(list(mission.sysids), args.gs_processes)
        except ValueError as exc:
            raise CliError(str(exc)) from None

    with Progress("quiet" if args.quiet else "auto", clock=args.clock) as progress:
        res = up(
            mission,
            args.clock,
            Path(args.log),
            args.summary_json,
            None if args.no_figures else (Path(args.figures) if args.figures else LOG_FIGURES),
            args.seed,
            zenoh_auth=auth,
            signing_key=key,
            gcs=args.gcs,
            progress=progress,
            gs_processes=args.gs_processes,
            foxglove=foxglove,
            vehicles_per_process=args.vehicles_per_process,
        )
    if not res.summary["completed"]:
        print(f"tiltswarm: mission not completed: {res.summary['failure']}", file=sys.stderr)
        return 130 if res.summary["failure"].startswith("interrupted") else 1
    return 0


def _agent_list(text: str, flag: str) -> list[int]:
    try:
        out = [int(a) for a in text.split(",")]
    except ValueError:
        raise CliError(f"{flag} {text!r}: expected sysids like 1,2,3") from None
    if len(set(out)) != len(out):
        raise CliError(f"{flag} {text!r}: an agent named twice")
    return out


def _cmd_gs(args: argparse.Namespace) -> int:
    import threading

    from ground_station.runtime.coordinator import CoordinatorError, remote_kill
    from ground_station.runtime.fly import conclude, fly, prepare, start_live, stop_requests
    from ground_station.view.progress import Progress
    from tiltswarm.swarm_keys import check_name
    from tiltswarm.zenoh_util import open_session

    foxglove = _foxglove_port(args)
    auth = _zenoh_auth(args)
    mission = _load_mission(args.mission, args.link)
    agents = _agent_list(args.agents, "--agents") if args.agents else None
    # no role named: the whole station (coordinator and every agent) in this process
    run_coordinator = args.coordinator or agents is None
    if agents is None and not args.coordinator:
        agents = list(mission.sysids)
    name = args.shard_name or (
        f"gs-{'-'.join(map(str, agents))}" if agents and len(agents) <= 4 else f"gs-{os.getpid()}"
    )
    try:
        check_name(name, "--shard-name")
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if foxglove is not None and not run_coordinator:
        raise CliError("--foxglove: the coordinator serves the live view (add --coordinator)")
    progress = Progress("quiet" if args.quiet else "auto", clock=args.clock)
    kind, speed, d = prepare(mission, args.clock, progress.say)
    live = start_live(foxglove, mission, progress.announce)
    session = open_session(args.zenoh_listen, args.zenoh_connect, args.zenoh_mode, auth)
    roles = {}
    if run_coordinator:
        roles["coordinator"] = {"log_path": Path(args.log) / "gs.mcap" if args.log else None}
    if agents:
        roles["shard"] = {
            "agents": agents,
            "name": name,
            "signing_key": signing_key(args),
            "kill_hook": remote_kill(session, mission.swarm),
        }
    try:
        with stop_requests(threading.Event(), signals=(signal.SIGINT, signal.SIGTERM)) as stop:
            flight = fly(
                mission,
                d,
                session,
                kind,
                speed,
                live=live,
                on_tick=progress.update,
                should_stop=stop.is_set,
                ending=lambda flight: progress.close(),
                **roles,
            )
    except CoordinatorError as exc:
        raise CliError(str(exc)) from None
    finally:
        if live is not None:
            live.close()
        session.close()
    station, shard = flight.station, flight.shard
    summary = conclude(station, args.clock, None, print, args.summary_json)
    if flight.coordinator is None:
        print(f"shard {name}: agents {agents}: {shard.stage.value}")
    failure = station.failure or station.aborted
    if flight.coordinator is None and failure is None and not shard.completed:
        failure = f"shard {name} stopped in stage {shard.stage.value}"
    if failure or (flight.coordinator is not None and not summary["completed"]):
        print(f"tiltswarm: mission not completed: {failure or summary['failure']}", file=sys.stderr)
        return 1
    return 0


def _cmd_replay(args: argparse.Namespace) -> int:
    import signal
    import threading

    from ground_station.view.live import LiveServer
    from ground_station.view.replay import log_files, replay

    files = log_files(args.logdir)
    server = LiveServer(args.foxglove, name=f"tiltswarm replay: {Path(args.logdir).name}")
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda signum, frame: stop.set())
    signal.signal(signal.SIGTERM, lambda signum, frame: stop.set())
    print(f"replay: {', '.join(p.name for p in files)} at {args.speed:g}x")
    print(f"foxglove: {server.hint}", flush=True)
    if not args.no_wait:
        print("replay: waiting for a viewer to subscribe (Ctrl-C to stop)", flush=True)
    try:
        res = replay(
            args.logdir,
            server,
            args.speed,
            stop=stop,
            wait_for=None if args.no_wait else (lambda: server.subscribed),
        )
    finally:
        server.close()
    span = "" if res.first_s is None else f", {res.first_s:.2f}-{res.last_s:.2f} s"
    how = "stopped" if res.stopped else "done"
    print(f"replay {how}: {res.messages} messages{span}")
    return 1 if res.problems and not res.messages else 0


def _cmd_router(args: argparse.Namespace) -> int:
    from tiltswarm.zenoh_router import run_router

    return run_router(args.listen, args.connect, _zenoh_auth(args))


def _cmd_analyze(args: argparse.Namespace) -> int:
    import json
    import math
    from dataclasses import replace

    from ground_station.design.gate import design
    from ground_station.mission import load_mission
    from ground_station.summary import clean

    mission = replace(load_mission(args.mission), model=str(Path(args.model).resolve()))
    d = design(mission)
    doc = clean(d.to_dict())
    print(f"law {d.law}, loop delay {d.delay_steps} periods ({d.delay_steps * d.dt_s:g} s)")
    for k, u in enumerate(doc["uncertainty"]):
        cu = u["class_u"]
        print(
            f"uncertainty[{k}]: {u['kind']} delta = {u['num']} / {u['den']} on agents "
            f"{u['agents']}, channels {u['channels']}: delta(0) = {cu['delta_0']:.4g}, phase "
            f"{cu['phase_min_deg']:.1f}..{cu['phase_max_deg']:.1f} deg -> "
            f"{'in' if cu['in_u'] else 'NOT in'} the class U of eq. 36"
        )
    for ch, c in doc["channels"].items():
        raw = d.channels[ch].sigma_star_continuous
        ct = "none" if raw is None else ("unbounded" if math.isinf(raw) else f"{raw:.4g}")
        dc = (
            ""
            if c["dc_gain_min"] == c["dc_gain_max"] == 1.0
            else f", DC gain {c['dc_gain_min']:.3g}..{c['dc_gain_max']:.3g}"
        )
        print(
            f"{ch:>5}: K {c['k_class']:<4} sigma* (sampled, +{d.delay_steps} step delay, "
            f"{c['method']}) {c['sigma_star']:.4g}, continuous loci {ct}{dc}"
            + (f" [{c['note']}]" if c.get("note") else "")
        )
    print(
        f"sigma {d.sigma:.4g} (sigma* {d.sigma_star:.4g}, limiting channel "
        f"{d.limiting_channel}, margin {d.gain_margin:g}); slowest mode |z| "
        f"{d.slowest_radius:.4f} -> 2 % in {d.settle_estimate_s:.2f} s"
    )
    for w in d.warnings:
        print(f"warning: {w}")
    if args.json:
        Path(args.json).write_text(json.dumps(doc, indent=1))
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from ground_station.view.report import ReportError, report

    mission = None
    if args.mission is not None:
        from ground_station.mission import load_mission

        mission = load_mission(args.mission)
    try:
        report(args.logdir, args.json, args.figures, mission)
    except ReportError as exc:
        raise CliError(str(exc)) from None
    return 0


def _zenoh_endpoint_args(
    p: argparse.ArgumentParser, purpose: str, prefix: str = "--zenoh-"
) -> None:
    for flag, what in (("connect", "to connect to"), ("listen", "to listen on")):
        p.add_argument(
            prefix + flag,
            action="append",
            default=[],
            metavar="ENDPOINT",
            help=f"zenoh endpoint {what}{purpose}, e.g. tcp/127.0.0.1:7447",
        )
    _zenoh_auth_arg(p)


def _zenoh_auth_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--zenoh-auth",
        metavar="FILE",
        help="zenoh user/password authentication: USER:PASSWORD lines (the first is this "
        "process's, all are accepted from peers) or a .toml with user, password, "
        "dictionary_file; default $TILTSWARM_ZENOH_AUTH, else none",
    )


CLOCK_HELP = (
    "realtime (default): simulation follows the wall clock - for people watching and for "
    "real ground-station software (QGroundControl, MAVProxy); speedup:F: free-running F times "
    "faster, best effort (the achieved factor is measured, printed and warned about when "
    "short) - for quick looks; lockstep: the ground station grants every step, as fast as the "
    "processes go and independent of machine load (same seed, same logs) - for tests, "
    "benchmarks and anything you compare"
)


def _quiet_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--quiet",
        action="store_true",
        help="print only the final summary (no live progress: in a terminal a status panel "
        "redrawn in place, in a pipe one time-stamped line per event)",
    )


def build_parser() -> argparse.ArgumentParser:
    """Kept in one piece: every command and option declared in the order --help lists them."""
    parser = argparse.ArgumentParser(
        prog="tiltswarm",
        description="Flight-stack software for swarms of multi-tilt tricopters.",
    )
    parser.add_argument("--version", action="version", version=f"tiltswarm {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    add_demo_parser(sub)

    ex = sub.add_parser("excite", help="fly an identification flight and leave its MCAP log")
    ex.add_argument("--sysid", type=int, default=1, help="vehicle system id")
    ex.add_argument("--mavlink", metavar="URL", help="vehicle link (default udpout to 14540+N)")
    ex.add_argument("--start-sitl", action="store_true", help="start a tiltswarm sitl for it")
    ex.add_argument("--clock", default="speedup:10", help="clock of the started SITL")
    ex.add_argument("--log", default="logs", metavar="DIR", help="log folder of the started SITL")
    ex.add_argument("--seed", type=int, default=0, help="sensor seed of the started SITL")
    ex.add_argument("--hover", type=float, default=2.0, help="hover height [m]")
    ex.add_argument("--signal", default="square", help="square or prbs")
    ex.add_argument("--period", type=float, default=8.0, help="excitation period [s]")
    ex.add_argument("--periods", type=int, default=3, help="periods per channel")
    ex.add_argument("--amplitude", help="one or six amplitudes (m, m, m, rad, rad, rad)")
    ex.add_argument("--prbs-order", type=int, default=5, help="PRBS register length (3..12)")
    ex.set_defaults(func=_cmd_excite)

    idf = sub.add_parser("identify", help="fit NI models to a flight log")
    idf.add_argument("log", metavar="LOG.mcap")
    idf.add_argument("--order", type=int, help="model order (default: automatic)")
    idf.add_argument("--laguerre-pole", type=float, help="Laguerre pole p [rad/s] (default 1)")
    idf.add_argument("--form", default="po-moesp", help="subspace instruments: po-moesp or eiv")
    idf.add_argument("--out", default="MODEL.toml", help="model file")
    idf.add_argument("--json", help="summary JSON")
    idf.add_argument("--figures", help="figure folder (default: beside the model)")
    idf.add_argument(
        "--prior", metavar="MODEL.toml", help="model for the channels the log does not excite"
    )
    idf.add_argument(
        "--allow-poor",
        action="store_true",
        help="write MODEL.toml even when a validation fit is below 80 %% (else exit 3)",
    )
    idf.add_argument(
        "--initial-condition",
        default="estimate",
        help="estimate (initial state and offset with the model) or lead-in (trim of a quiet "
        "lead-in, from rest)",
    )
    idf.set_defaults(func=_cmd_identify)

    pp = sub.add_parser("paper", help="reproduce the paper's Section 7 linear case study")
    pp.add_argument("--out", type=Path, default=Path("out/paper"), help="output folder")
    pp.add_argument("--json", type=Path, help="also write the summary JSON (no time series) here")
    pp.set_defaults(func=_cmd_paper)
    rb = sub.add_parser(
        "robustness",
        help="fly the paper's robustness claims on the SITL (lockstep) beside the design",
        description="Fly the cases of docs/robustness.md - the paper's uncertainty with the "
        "incremental and the setpoint law, unlike vehicles in wind and turbulence, and sigma "
        "sweeps across sigma* - each as 'tiltswarm up --clock lockstep', and write a table "
        "(robustness.json) and figures.",
    )
    rb.add_argument("mission", nargs="?", help="mission file (default: the built-in mission)")
    rb.add_argument("--out", type=Path, default=Path("out/robustness"), help="output folder")
    rb.add_argument(
        "--cases",
        help="comma-separated cases to fly (default all): nominal, delta-incremental, "
        "delta-setpoint, unlike, turbulence, sweep-nominal, sweep-delta, or one sweep point",
    )
    rb.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    rb.set_defaults(func=_cmd_robustness)
    pr = sub.add_parser(
        "predict",
        help="a run's phases, flown against the sampled loop's prediction",
        description="Settling, RMS and peak error of each phase of a run (its --summary-json), "
        "beside the linear sampled loop's prediction with the lag model (docs/identification.md"
        ", 'A model that predicts the flight'); exit 1 when a phase is outside the band.",
    )
    pr.add_argument("summary", metavar="SUMMARY.json", help="a run's --summary-json")
    pr.add_argument("--mission", help="the mission flown (default: the built-in mission)")
    pr.add_argument(
        "--model", help="MODEL.toml to predict with (default: ground_station/sitl_model_lag.toml)"
    )
    pr.add_argument("--sigma", type=float, help="default: the design's (the one flown)")
    pr.add_argument("--no-clip", action="store_true", help="leave max_increment out")
    pr.add_argument("--json", help="write the comparison here")
    pr.set_defaults(func=_cmd_predict)
    lm = sub.add_parser(
        "lag-model",
        help="a third-order NI lag model from a formation flight's gs.mcap",
        description="Fit every translational channel's closed loop with its lag, pooled over "
        "the agents of a formation flight (tiltswarm up --log RUN), the attitude channels "
        "from the prior (docs/identification.md).",
    )
    lm.add_argument("run", metavar="RUN", help="run folder (tiltswarm up --log RUN)")
    lm.add_argument("--prior", required=True, help="MODEL.toml: attitude channels, start")
    lm.add_argument("--out", required=True, help="the MODEL.toml to write")
    lm.add_argument("--source", help="what to record as the source")
    lm.set_defaults(func=_cmd_lag_model)
    ly = sub.add_parser(
        "layout",
        help="write the ready-made Foxglove layout (docs/viewing.md)",
        description="The Foxglove layout for agents 1..N: the committed "
        "docs/foxglove/tiltswarm-layout.json is N = 6.",
    )
    ly.add_argument("--agents", type=int, metavar="N", help="agents 1..N (default 6)")
    ly.add_argument("--out", metavar="FILE", help="default: docs/foxglove/tiltswarm-layout.json")
    ly.set_defaults(func=_cmd_layout)
    add_sitl_parser(sub)

    upp = sub.add_parser(
        "up",
        help="the SITL swarm and the ground station: fly a mission",
        description="Start one tiltswarm sitl per agent and the ground station, fly the mission "
        "(the built-in one when no file is given), land, print the summary, write logs and "
        "figures.",
    )
    upp.add_argument("mission", nargs="?", metavar="MISSION.toml", help="mission file")
    upp.add_argument("--clock", default="realtime", help=CLOCK_HELP)
    upp.add_argument("--log", default="logs", metavar="DIR", help="log folder (MCAP files)")
    upp.add_argument("--summary-json", metavar="FILE", help="write the summary as JSON")
    upp.add_argument("--figures", metavar="DIR", help="figure folder (default LOG/figures)")
    upp.add_argument("--no-figures", action="store_true", help="write no figures")
    upp.add_argument("--seed", type=int, default=0, help="sensor-noise seed of the vehicles")
    gcs_arg(
        upp,
        "a ground station every vehicle also streams its telemetry to and obeys commands from: "
        "one GCS on that port sees the whole swarm, each vehicle with its system id",
    )
    upp.add_argument(
        "--gs-processes",
        type=int,
        metavar="K",
        help="ground-station shard processes (default: 1 up to 48 agents, then one more a "
        "48, at most one per 2 cores: 1 on a 2-core machine)",
    )
    upp.add_argument(
        "--vehicles-per-process",
        type=_positive_int,
        metavar="K",
        help="vehicles one tiltswarm sitl process flies (default: under lockstep one process a "
        "core; in real time at most two vehicle processes a core); each is to the "
        "outside what a vehicle alone in its process is",
    )
    _quiet_arg(upp)
    _zenoh_auth_arg(upp)
    _link_arg(upp)
    signing_arg(upp)
    _foxglove_arg(upp)
    upp.set_defaults(func=_cmd_up)

    gsp = sub.add_parser(
        "gs",
        help="a ground station for vehicles started elsewhere: whole, a shard or the coordinator",
        description="One mission's ground station, whole or in parts on any host: with neither "
        "--agents nor --coordinator, the coordinator and every agent's vehicle link and node "
        "in this process; --agents 1,2,...: a shard flying those agents' vehicles (their "
        "MAVLink URLs from the mission file) and nodes, following the mission's coordinator; "
        "--coordinator: the mission clock, the supervisor and the mission's log (with --agents "
        "too: both). Processes reach each other over zenoh (--zenoh-listen / --zenoh-connect, "
        "or a host's router with --zenoh-mode client: docs/multihost.md).",
    )
    gsp.add_argument("mission", metavar="MISSION.toml", nargs="?", help="mission file")
    gsp.add_argument("--agents", help="comma-separated sysids whose vehicles and nodes run here")
    gsp.add_argument(
        "--coordinator", action="store_true", help="run the mission's coordinator here"
    )
    gsp.add_argument(
        "--shard-name", metavar="NAME", help="this shard's name (default from --agents)"
    )
    gsp.add_argument("--clock", default="realtime", help=CLOCK_HELP)
    _zenoh_endpoint_args(gsp, "")
    gsp.add_argument("--zenoh-mode", default="peer", help="peer or client (through a router)")
    gsp.add_argument("--log", metavar="DIR", help="write LOG/gs.mcap")
    gsp.add_argument("--summary-json", metavar="FILE", help="write the summary as JSON")
    _quiet_arg(gsp)
    _link_arg(gsp)
    signing_arg(gsp)
    _foxglove_arg(gsp)
    gsp.set_defaults(func=_cmd_gs)

    rpl = sub.add_parser(
        "replay",
        help="stream a recorded run to a Foxglove WebSocket, as it flew (docs/viewing.md)",
        description="Every channel of a run's MCAP logs (gs.mcap, vehicle<N>.mcap; the "
        "vehicles' topics as /vehicle<N>/...) served on ws://127.0.0.1:PORT at their log "
        "times. A truncated or partly corrupt log streams what is readable and says where it "
        "stopped.",
    )
    rpl.add_argument("logdir", metavar="LOGDIR", help="a run's log folder, or one MCAP file")
    from ground_station.view.live import DEFAULT_PORT

    rpl.add_argument(
        "--foxglove",
        type=int,
        default=DEFAULT_PORT,
        metavar="PORT",
        help=f"WebSocket port on 127.0.0.1 (default {DEFAULT_PORT}; 0 picks a free one)",
    )
    rpl.add_argument(
        "--speed", type=float, default=1.0, help="times real time (default 1; inf: flat out)"
    )
    rpl.add_argument(
        "--no-wait",
        action="store_true",
        help="start at once (default: when a viewer first subscribes)",
    )
    rpl.set_defaults(func=_cmd_replay)

    rtp = sub.add_parser(
        "router",
        help="a zenoh router for one host of a swarm that spans hosts (docs/multihost.md)",
        description="A zenoh router-mode session: the processes of this host attach to it "
        "(--zenoh-mode client --zenoh-connect), it links to the other hosts' routers. "
        "Multicast scouting off, the tiltswarm lease, zenoh auth as everywhere. Prints one "
        "line when up; runs until SIGINT / SIGTERM. Listens on tcp/0.0.0.0:7447 when no "
        "--listen is given.",
    )
    _zenoh_endpoint_args(rtp, " (repeatable)", prefix="--")
    rtp.set_defaults(func=_cmd_router)

    an = sub.add_parser(
        "analyze",
        help="sigma*, controller classes and the slowest mode of a model with a mission",
        description="The design check the ground station runs before take-off.",
    )
    an.add_argument("model", metavar="MODEL.toml")
    an.add_argument("mission", metavar="MISSION.toml")
    an.add_argument("--json", help="write the design as JSON")
    an.set_defaults(func=_cmd_analyze)

    rp = sub.add_parser(
        "report",
        help="what happened in a run, from its MCAP logs alone",
        description="Events, formation phases and losses (as the summary), link statistics, "
        "setpoint latency, vehicle events, touchdown speeds and log integrity of a tiltswarm "
        "up / gs / sitl log folder (gs.mcap, vehicle<N>.mcap; any may be missing or cut short).",
    )
    rp.add_argument("logdir", metavar="LOGDIR", help="the run's log folder")
    rp.add_argument("--json", metavar="FILE", help="write the report as JSON")
    rp.add_argument("--figures", metavar="DIR", help="write figures (PNG + JSON) here")
    rp.add_argument(
        "--mission", metavar="MISSION.toml", help="the mission flown (formation step names)"
    )
    rp.set_defaults(func=_cmd_report)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        return usage(parser)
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
