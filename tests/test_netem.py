"""The link-impairment tests on the real kernel path: a ``tiltswarm sitl`` vehicle inside a
network namespace, the ground station's :class:`VehicleLink` in the root namespace, a veth pair
between them (:mod:`sitl.netns`); with ``tc netem`` on the vehicle's end of the pair, the
kernel drops and delays what the vehicle sends. Root and iproute2 are needed, and the
``sch_netem`` kernel module for the netem test; elsewhere these tests skip with the reason."""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from ground_station.mission import default_mission
from ground_station.runtime.supervisor import HEARTBEAT_WINDOWS
from ground_station.runtime.vehicle_link import Ack, VehicleLink
from onboard.commander import FlightMode
from sitl import netns
from sitl.launch import sitl_argv
from tiltswarm.flightlog import read_flight_log
from tiltswarm.mavlink import mav

pytestmark = pytest.mark.slow

PORT = 14541
ALT_M = 1.0
#: the vehicle's link is cut this long at the end, so that its sent count stops [s]
CUT_S = 6.0
LOSS_PCT, DELAY_MS, JITTER_MS = 20.0, 50.0, 10.0


class StampedLink(VehicleLink):
    """A ground-station link that keeps the arrival time of every message, by type."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.arrivals: dict[str, list[float]] = {}

    def absorb(self, m, wall_s: float | None = None) -> None:
        t = time.monotonic() if wall_s is None else wall_s
        self.arrivals.setdefault(m.get_type(), []).append(t)
        super().absorb(m, wall_s)

    def max_gap_s(self, mtype: str | None, t_from: float, t_to: float) -> float:
        """Longest time without a message (of ``mtype``; None: any) within [t_from, t_to]."""
        if mtype is None:
            ts = sorted(t for v in self.arrivals.values() for t in v)
        else:
            ts = self.arrivals.get(mtype, [])
        ts = [t_from, *(t for t in ts if t_from < t < t_to), t_to]
        return max(b - a for a, b in itertools.pairwise(ts))


class NsVehicle:
    """``tiltswarm sitl`` (realtime, flight log) inside ``ns``, a :class:`StampedLink` to it."""

    def __init__(self, ns: netns.Netns, tmp: Path) -> None:
        self.log_dir = tmp / "logs"
        argv = sitl_argv(1, PORT, "realtime", self.log_dir, host=ns.ns_ip)
        self.stderr_path = tmp / "sitl.stderr"
        self._err = open(self.stderr_path, "wb")  # noqa: SIM115
        self.proc = subprocess.Popen(
            ns.argv(argv), stdout=subprocess.DEVNULL, stderr=self._err, start_new_session=True
        )
        self.gcs = StampedLink(f"udpout:{ns.ns_ip}:{PORT}", 1)

    def stderr(self) -> str:
        if not self._err.closed:
            self._err.flush()
        return self.stderr_path.read_text(errors="replace")

    def stop(self) -> None:
        """SIGTERM (the flight log is closed), SIGKILL if it hangs."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self.gcs.close()
        self._err.close()

    def link_log(self) -> list[dict]:
        return [
            m.data for m in read_flight_log(self.log_dir / "vehicle1.mcap").topic("/vehicle/link")
        ]


def _namespace(request, netem: bool):
    reason = netns.probe(netem=netem)
    if reason is not None:
        pytest.skip(reason)
    ns = netns.Netns()
    request.addfinalizer(ns.delete)
    return ns.create()


@pytest.fixture
def ns_only(request):
    """A namespace with a veth pair to this one (deleted at teardown, even on failure)."""
    return _namespace(request, netem=False)


@pytest.fixture
def ns_netem(request):
    """The same, where ``tc netem`` works too."""
    return _namespace(request, netem=True)


@pytest.fixture
def vehicle_in(tmp_path, request):
    """``vehicle_in(ns)``: start the vehicle in ``ns``; stopped at teardown (before the
    namespace goes)."""

    def start(ns: netns.Netns) -> NsVehicle:
        v = NsVehicle(ns, tmp_path)
        request.addfinalizer(v.stop)
        return v

    return start


def ack(g: VehicleLink, command: int, *params: float, tries: int = 10) -> tuple[Ack, float]:
    """Send ``command`` until its COMMAND_ACK arrives (an ACK may be dropped on its way back;
    these commands can be repeated). Returns the ACK and its round trip [s]."""
    for _ in range(tries):
        n0, t0 = len(g.state.acks), time.monotonic()
        g.command(command, *params)
        try:
            g.wait_for(
                f"COMMAND_ACK of {command}",
                lambda st, n0=n0: any(a.command == command for a in st.acks[n0:]),
                1.0,
            )
        except TimeoutError:
            continue
        return next(a for a in g.state.acks[n0:] if a.command == command), time.monotonic() - t0
    raise TimeoutError(f"no COMMAND_ACK of command {command} in {tries} tries")


def fly(v: NsVehicle) -> dict:
    """Streams as the ground station sets them, arm, take off to ``ALT_M``, hover (settled, then
    2 s within 2 cm), land.
    Returns the flight's times and the command round trips."""
    g = v.gcs
    try:
        g.wait_message("HEARTBEAT", timeout_s=30.0)
    except TimeoutError:
        raise AssertionError(f"vehicle in the namespace silent: {v.stderr()[-600:]}") from None
    m = default_mission()
    rtts = []

    def ok(command: int, *params: float) -> None:
        a, rtt = ack(g, command, *params)
        assert a.accepted, f"command {command} refused: {g.state.texts[-3:]}"
        rtts.append(rtt)

    for mid, iv in (  # as GroundStation._configure: HEARTBEAT at the mission rate, 50 Hz state
        (mav.MAVLINK_MSG_ID_HEARTBEAT, 1e6 / m.heartbeat_rate_hz),
        (mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 1e6 * m.control_period_s),
        (mav.MAVLINK_MSG_ID_ATTITUDE, 1e6 * m.control_period_s),
    ):
        ok(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mid, iv)
    g.wait_for("estimate before arming", lambda st: "LOCAL_POSITION_NED" in st.latest)
    t_start = time.monotonic()
    ok(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    ok(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, ALT_M)
    g.wait_for(
        f"hover at {ALT_M} m",
        lambda st: (
            st.latest["HEARTBEAT"].custom_mode == FlightMode.HOLD
            and abs(-st.latest["LOCAL_POSITION_NED"].z - ALT_M) < 0.01
        ),
        30.0,
    )
    t_hover = time.monotonic()  # through 1 m +- 1 cm in HOLD: it may still overshoot
    g.wait_for("settling", lambda st: time.monotonic() > t_hover + 2.0, 3.0)
    ps = []
    while time.monotonic() < t_hover + 4.0:
        p = g.wait_message("LOCAL_POSITION_NED", timeout_s=2.0)
        ps.append((p.x, p.y, -p.z))
    mean = [sum(c) / len(c) for c in zip(*ps, strict=True)]
    drift = max(math.dist(q, mean) for q in ps)
    alt_err = max(abs(q[2] - ALT_M) for q in ps)
    assert drift < 0.02 and alt_err < 0.02, f"hover: {drift:.3f} m drift, {alt_err:.3f} m off"
    assert g.armed and g.mode == FlightMode.HOLD
    ok(mav.MAV_CMD_NAV_LAND)
    g.wait_for("landed and disarmed", lambda st: not g.armed, 30.0)
    g.wait_message(
        "EXTENDED_SYS_STATE", lambda m: m.landed_state == mav.MAV_LANDED_STATE_ON_GROUND, 5.0
    )
    return {"t_start": t_start, "t_end": time.monotonic(), "rtts": rtts, "mission": m}


def counts(v: NsVehicle) -> tuple[int, int]:
    """(messages the vehicle sent, messages the ground station received), whole run.

    The vehicle's link is cut (``MAV_CMD_INJECT_FAILURE``, MAVLink signal) for ``CUT_S``: from
    then on it sends nothing and its ``/vehicle/link`` ``tx_messages`` stays put; once nothing
    has arrived for 1 s the ground station's count is final too, and the vehicle is stopped
    (flight log closed) while still cut, with two once-a-second link records written in the
    cut."""
    g = v.gcs
    g.command(
        mav.MAV_CMD_INJECT_FAILURE,
        mav.FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL,
        mav.FAILURE_TYPE_OFF,
        1,
        CUT_S,
    )
    t0 = time.monotonic()
    n = g.link.stats.rx_messages
    last = time.monotonic()
    while time.monotonic() - last < 1.0:
        assert time.monotonic() - t0 < 4.0, "the link cut did not silence the vehicle"
        g.poll()
        if g.link.stats.rx_messages != n:
            n, last = g.link.stats.rx_messages, time.monotonic()
        time.sleep(0.01)
    rx = g.link.stats.rx_messages
    while time.monotonic() - last < 2.3:  # two records of the vehicle's in the cut
        g.poll()
        time.sleep(0.01)
    assert g.link.stats.rx_messages == rx, "messages after the cut"
    assert time.monotonic() - t0 < CUT_S - 1.0
    v.stop()
    recs = v.link_log()
    assert len(recs) >= 3 and recs[-1]["tx_messages"] == recs[-2]["tx_messages"], recs[-3:]
    assert "Traceback" not in v.stderr()
    return recs[-1]["tx_messages"], rx


def test_hover_and_back_through_a_veth_pair(ns_only, vehicle_in):
    """The vehicle in its own namespace, the ground station here: the kernel's path (veth,
    routing, ARP), no impairment. Every message the vehicle sent arrived."""
    v = vehicle_in(ns_only)
    fly(v)
    tx, rx = counts(v)
    print(f"veth: vehicle sent {tx}, ground station received {rx}")
    assert tx > 1000 and rx == tx


def test_netem_loss_and_delay_on_the_veth(ns_netem, vehicle_in):
    """``netem loss 20% delay 50ms 10ms`` on what the vehicle sends: it still hovers and lands
    (commands resent until their ACK gets through), the ground station receives ~20 % fewer
    messages than the vehicle sent, the command round trips carry the delay, and the gaps stay
    inside the supervisor's windows (any message: the window; HEARTBEAT: three windows)."""
    ns = ns_netem
    ns.netem(LOSS_PCT, DELAY_MS, JITTER_MS, end="ns")
    v = vehicle_in(ns)
    f = fly(v)
    w = f["mission"].heartbeat_window_s
    gap_any = v.gcs.max_gap_s(None, f["t_start"], f["t_end"])
    gap_hb = v.gcs.max_gap_s("HEARTBEAT", f["t_start"], f["t_end"])
    qdisc = ns.qdisc_stats("ns")
    tx, rx = counts(v)
    lost = 1.0 - rx / tx
    print(
        f"netem: vehicle sent {tx}, ground station received {rx} ({lost:.1%} lost); "
        f"largest gap {gap_any * 1e3:.0f} ms (any), {gap_hb * 1e3:.0f} ms (HEARTBEAT); "
        f"command round trip min {min(f['rtts']) * 1e3:.0f} ms\n{qdisc}"
    )
    assert tx > 1000
    assert abs(lost - LOSS_PCT / 100) < 0.08, f"{lost:.1%} lost, netem drops {LOSS_PCT:g} %"
    assert min(f["rtts"]) >= (DELAY_MS - JITTER_MS - 5.0) / 1e3  # the delay is on the path
    assert gap_any < w, f"nothing for {gap_any:.3f} s (window {w:.2f} s)"
    assert gap_hb < HEARTBEAT_WINDOWS * w, f"no HEARTBEAT for {gap_hb:.3f} s"
