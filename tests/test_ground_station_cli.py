"""The ground-station commands on bad input: a clear error before anything takes off."""

import json
import subprocess
from pathlib import Path

import pytest

from ground_station.design.gate import builtin_model_path
from sitl.launch import free_udp_port
from tests.sitl_helpers import tiltswarm_cmd


def _run(*args, timeout=60):
    return subprocess.run(
        [*tiltswarm_cmd(), *args], capture_output=True, text=True, timeout=timeout
    )


def test_up_refuses_a_broken_mission_before_starting_anything(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text('name = "x"\nspeed = 3\n')
    r = _run("up", str(p), "--log", str(tmp_path / "logs"))
    assert r.returncode == 2 and "unknown key 'speed'" in r.stderr
    assert not (tmp_path / "logs").exists() or not any((tmp_path / "logs").iterdir())


@pytest.mark.slow  # spawns tiltswarm processes: seconds each
def test_gs_names_an_unreachable_vehicle(tmp_path):
    ports = [free_udp_port() for _ in range(2)]
    p = tmp_path / "m.toml"
    p.write_text(
        "[controller]\n"
        + "".join(
            f"{c} = {{ num = [1.0, 3.0], den = [1.0, 1.0] }}\n"
            for c in ("x", "y", "z", "phi", "theta", "psi")
        )
        + "".join(
            f'[[agents]]\nsysid = {i + 1}\nmavlink = "udpout:127.0.0.1:{port}"\n'
            f"start = [{2.0 * i}, 0.0]\n"
            for i, port in enumerate(ports)
        )
        + '[graph]\nedges = [[1, 2, 1.0]]\npinning = { "1" = 1.0 }\n'
        + "[[reference]]\nt = 0.0\nr = [0.0, 0.0, -2.0, 0.0, 0.0, 0.0]\n"
        + '[[formation]]\nt = 0.0\noffsets = { "1" = [1.0, 0, 0, 0, 0, 0], '
        + '"2" = [-1.0, 0, 0, 0, 0, 0] }\n'
        + "[health]\nconnect_timeout_s = 1.0\n"
    )
    r = _run("gs", str(p), "--summary-json", str(tmp_path / "s.json"))
    assert r.returncode == 1, r.stderr
    assert "vehicle 1, 2 unreachable: no HEARTBEAT in 1 s" in r.stderr
    s = json.loads((tmp_path / "s.json").read_text())
    assert s["completed"] is False and "unreachable" in s["failure"]
    kinds = [e["kind"] for e in s["events"]]
    assert kinds.count("error") == 1 and "stage" not in kinds  # nothing armed or commanded
    assert set(kinds) == {"shard", "error"}, kinds  # the shard joined, then its error


def test_analyze_prints_the_design(tmp_path):
    import tomli_w

    from ground_station.mission import default_mission_doc

    mission = tmp_path / "m.toml"
    mission.write_text(tomli_w.dumps(default_mission_doc()))
    r = _run("analyze", str(builtin_model_path()), str(mission), "--json", str(tmp_path / "d.json"))
    assert r.returncode == 0, r.stderr
    d = json.loads((tmp_path / "d.json").read_text())
    assert d["sigma"] == d["sigma_star"] / 2 and d["limiting_channel"] in d["channels"]
    assert "sigma* (sampled" in r.stdout


@pytest.mark.slow  # spawns tiltswarm processes: seconds each
def test_bad_link_impairment_is_one_line_before_anything_starts(tmp_path):
    for args, needle in (
        (["--link", "all:loss=200"], "all.loss_pct: 200.0 must be a percentage"),
        (["--link", "bogus"], "expected WHICH:SPEC"),
        (["--link", "9:loss=5"], "agent 9 is not in the mission"),
        (["--signing-key", "abc"], "--signing-key"),
    ):
        r = _run("up", *args, "--log", str(tmp_path / "logs"))
        assert r.returncode == 2, (args, r.stderr)
        assert needle in r.stderr and len(r.stderr.strip().splitlines()) == 1, (args, r.stderr)
        assert not (tmp_path / "logs").exists()
    p = tmp_path / "m.toml"
    p.write_text(
        (Path(__file__).parent / "missions" / "zenoh_partition.toml")
        .read_text()
        .replace("groups = [[1, 2, 3], [4, 5, 6]]", "groups = [[1, 2], [2, 3]]")
    )
    r = _run("up", str(p), "--log", str(tmp_path / "logs"))
    assert r.returncode == 2 and "agent 2 twice" in r.stderr, r.stderr


def test_report_names_an_empty_folder(tmp_path):
    r = _run("report", str(tmp_path))
    assert r.returncode == 2 and str(tmp_path) in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
