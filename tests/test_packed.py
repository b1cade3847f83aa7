"""Several vehicles in one ``tiltswarm sitl`` process (``--sysid 1-8``, ``up
--vehicles-per-process K``): each is to the outside what a vehicle alone in its process is.

Real processes, real MAVLink on loopback, real MCAP logs."""

import subprocess
from pathlib import Path

import pytest

from ground_station.runtime.up import default_vehicles_per_process
from ground_station.runtime.vehicle_link import VehicleLink
from sitl.host import HostError, parse_sysids
from tests.conftest import up_out
from tests.sitl_helpers import tiltswarm_cmd, wait_until
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

MISSIONS = Path(__file__).parent / "missions"

#: The short impaired mission with what a vehicle's command line carries per vehicle: an
#: agent's own parameters, wind with gusts and turbulence, a delta on one channel, a fault.
PACKED_MISSION = (MISSIONS / "short_impaired.toml").read_text().replace(
    "sysid = 2\nstart = [-3.0, 0.0]",
    "sysid = 2\nstart = [-3.0, 0.0]\nparams = { SIM_MASS = 1.05 }",
) + (
    "\n[wind]\nseed = 3\nsteady_ned_m_s = [1.0, 0.5, 0.0]\ngust_m_s = 1.0\ngust_interval_s = 2.0\n"
    'turbulence = "dryden"\nturbulence_m_s = 0.3\n'
    '\n[[uncertainty]]\nagents = [3]\nchannels = ["x"]\nkind = "input"\n'
    "num = [0.1, 0.0]\nden = [1.0, 1.0]\n"
    '\n[[faults]]\nt = 5.0\nagent = 6\nkind = "rotor"\ninstance = 2\n'
)


@pytest.mark.slow
def test_packed_vehicles_fly_the_same_flight_as_alone(tmp_path):
    """Under lockstep, one vehicle a process and all six in one (K = 8) give byte-identical
    vehicle logs for the same seed: parameters, wind, uncertainty, faults and the impaired
    links each reach their own vehicle."""
    mission = tmp_path / "packed.toml"
    mission.write_text(PACKED_MISSION)
    logs = {}
    for k in (1, 8):
        run = tmp_path / f"k{k}"
        run.mkdir()
        summary, log, out = up_out(
            run, str(mission), "--no-figures", "--vehicles-per-process", str(k)
        )
        assert summary["completed"], summary["failure"]
        assert f"vehicles: 6 in {6 if k == 1 else 1} processes" in out
        logs[k] = log
    assert sorted(p.name for p in logs[8].glob("*.out")) == ["vehicles1-6.out"]
    for a in range(1, 7):
        alone = (logs[1] / f"vehicle{a}.mcap").read_bytes()
        packed = (logs[8] / f"vehicle{a}.mcap").read_bytes()
        assert alone == packed, f"vehicle {a}: packed log differs from the lone one"
    v2 = read_flight_log(logs[8] / "vehicle2.mcap")
    v6 = read_flight_log(logs[8] / "vehicle6.mcap")
    assert v2.complete and v6.complete
    assert any("rotor 2 dead" in m.data["text"] for m in v6.topic("/vehicle/events"))
    assert "/vehicle/wind" in v2.topics and v2.metadata["wind_seed"]
    assert "uncertainty" in read_flight_log(logs[8] / "vehicle3.mcap").metadata


def _sitl(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*tiltswarm_cmd(), "sitl", *args], capture_output=True, text=True, timeout=60, **kw
    )


def test_sysid_lists_and_ranges():
    assert parse_sysids("4") == [4]
    assert parse_sysids("1-3,7,9-10") == [1, 2, 3, 7, 9, 10]
    for bad, why in (
        ("1,2,1", "1 given twice"),
        ("250-256", "1..255"),
        ("0", "1..255"),
        ("5-3", "backwards"),
        ("1-x", "expected N, A-B"),
    ):
        with pytest.raises(HostError, match=why):
            parse_sysids(bad)


def test_bad_packed_command_lines_are_refused_before_any_vehicle_starts(tmp_path):
    """A repeated id, a range beyond 255, a value for a vehicle the process does not fly, and
    one vehicle's invalid parameter: refused with the reason, and no vehicle opened its log."""
    log = tmp_path / "logs"
    cases = [
        (["--sysid", "1,2,2"], "2 given twice"),
        (["--sysid", "254-257"], "1..255"),
        (["--sysid", "1-2", "--seed", "3:7"], "vehicle 3 is not one of this process's (1, 2)"),
        (["--sysid", "1-3", "--param", "2:SIM_MASS=-1"], "vehicle 2: SIM_MASS"),
        (["--sysid", "1-2", "--mavlink", "udpin:127.0.0.1:14600"], "give it as SYSID:URL"),
    ]
    for args, why in cases:
        r = _sitl(*args, "--clock", "lockstep", "--log", str(log), "--duration", "1")
        assert r.returncode != 0 and why in r.stderr, (args, r.stderr)
    assert not log.exists() or not list(log.iterdir())


def test_a_packed_vehicle_that_fails_does_not_take_its_neighbours_down(tmp_path):
    """Vehicle 2's software raises in its step (``--fault 2:software@1``): it says EMERGENCY
    and why on its link and goes silent, its log closed whole with the reason; vehicle 1, in
    the same process, flies on and answers."""
    from sitl.launch import free_udp_port

    ports = {1: free_udp_port(), 2: free_udp_port()}
    # the vehicles send to us from their start (udpout): nothing waits on who spoke first
    links = {s: VehicleLink(f"udpin:127.0.0.1:{p}", s) for s, p in ports.items()}
    log = tmp_path / "logs"
    proc = subprocess.Popen(
        [
            *tiltswarm_cmd(),
            "sitl",
            "--sysid",
            "1-2",
            "--clock",
            "speedup:4",
            "--log",
            str(log),
            *(f"--mavlink={s}:udpout:127.0.0.1:{p}" for s, p in ports.items()),
            "--fault",
            "2:software@1",
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )
    try:
        for link in links.values():
            link.wait_message("HEARTBEAT", timeout_s=30)

        def failed(st) -> bool:
            return any("flight software failed" in t for _, t in st.texts)

        st = links[2].wait_for("its EMERGENCY text", failed, timeout_s=30)
        assert st.latest["HEARTBEAT"].system_status == mav.MAV_STATE_EMERGENCY
        # STATUSTEXT carries 50 characters a message: the reason's rest comes in the next ones
        reason = "InjectedSoftwareError: injected software fault at 1 s"
        links[2].wait_for(
            "the reason, whole", lambda st: reason in "".join(t for _, t in st.texts), timeout_s=5
        )
        wait_until(
            "vehicle 2's log closed", lambda: read_flight_log(log / "vehicle2.mcap").complete
        )
        links[1].wait_message("HEARTBEAT", timeout_s=10)  # its neighbour flies on
        assert proc.poll() is None
        with pytest.raises(TimeoutError):  # silent
            links[2].wait_message("HEARTBEAT", timeout_s=1.5)
        v2 = read_flight_log(log / "vehicle2.mcap")
        assert "flight software failed" in v2.topic("/vehicle/events")[-1].data["text"]
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=30)
        for link in links.values():
            link.close()
    assert proc.returncode == 1, err  # a vehicle failed
    assert b"tiltswarm sitl 2: failed in its step" in err
    assert read_flight_log(log / "vehicle1.mcap").complete


def test_a_process_that_cannot_keep_up_is_warned_before_it_starts():
    from sitl.host import capacity_warning

    assert capacity_warning(8, "realtime") is None
    assert capacity_warning(300, "lockstep") is None
    why = capacity_warning(8, "speedup:10")
    assert why is not None and "want about 2.4 cores" in why and "--clock lockstep" in why


def test_default_packing():
    assert default_vehicles_per_process(6, "lockstep", cores=2)[0] == 3
    assert default_vehicles_per_process(100, "lockstep", cores=2)[0] == 50
    assert default_vehicles_per_process(3, "realtime", cores=2)[0] == 1
    assert default_vehicles_per_process(30, "realtime", cores=2)[0] == 8
    assert default_vehicles_per_process(100, "realtime", cores=2)[0] == 25
