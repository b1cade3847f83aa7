"""The 3D view (issue 16): Foxglove's well-known schemas in the logs, the live server during a
lockstep mission, the replay of a recorded run.

The logs are read back with the ``mcap`` library and every protobuf message is decoded against
the schema record it was written with (mcap-protobuf-support builds the class from the
FileDescriptorSet); the live and replayed streams are read with a protocol client written from
the public WebSocket protocol (tests/foxglove_client.py).
"""

from __future__ import annotations

import json
import math
import re
import shutil
import socket
import subprocess
import threading
from collections import Counter
from pathlib import Path

import pytest

from ground_station.mission import default_mission, load_mission
from ground_station.view.scene import SceneRecorder, scene_topics
from tests.foxglove_client import SUBPROTOCOL, FoxgloveClient
from tests.sitl_helpers import tiltswarm_cmd
from tiltswarm.flightlog import FlightLogWriter, read_flight_log
from tiltswarm.swarm_keys import Topology

MISSIONS = Path(__file__).parent / "missions"
#: Each viewer topic and its well-known schema.
GS_SCHEMAS = {
    "/gs/tf": "foxglove.FrameTransforms",
    "/gs/scene": "foxglove.SceneUpdate",
    "/gs/slots": "foxglove.PosesInFrame",
    "/gs/reference_pose": "foxglove.PosesInFrame",
    "/gs/log": "foxglove.Log",
}
VEHICLE_SCHEMAS = {
    "/vehicle/tf": "foxglove.FrameTransforms",
    "/vehicle/scene": "foxglove.SceneUpdate",
    "/vehicle/fix": "foxglove.LocationFix",
    "/vehicle/log": "foxglove.Log",
}


def decoded(path: Path) -> tuple[dict[str, tuple[str, str, str]], list[tuple[str, int, object]]]:
    """Every channel of an MCAP file (topic -> schema name, schema encoding, message
    encoding) and every message (topic, log time, decoded), each decoded against its schema;
    asserts log time == publish time."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    factory = DecoderFactory()
    channels, out, decoders = {}, [], {}
    with open(path, "rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages():
            channels[ch.topic] = (schema.name, schema.encoding, ch.message_encoding)
            assert msg.log_time == msg.publish_time, (ch.topic, msg.log_time, msg.publish_time)
            if ch.message_encoding == "protobuf":
                dec = decoders.get(ch.id) or decoders.setdefault(
                    ch.id, factory.decoder_for("protobuf", schema)
                )
                out.append((ch.topic, msg.log_time, dec(msg.data)))
            else:
                assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
                out.append((ch.topic, msg.log_time, json.loads(msg.data)))
    return channels, out


def check_well_known(channels: dict, expected: dict[str, str]) -> None:
    for topic, name in expected.items():
        assert topic in channels, f"{topic} missing: {sorted(channels)}"
        assert channels[topic] == (name, "protobuf", "protobuf"), (topic, channels[topic])


def entity_ids(scene) -> set[str]:
    return {e.id for e in scene.entities}


# ------------------------------------------------------------------ the scene, fast
def _record(a: int, y, flying: bool = True, tilt=(0.1, -0.1, 0.0)) -> dict:
    slot = [y[0] + 0.5, y[1], y[2], 0.0, 0.0, 0.0]
    return {"agent": a, "y": y, "slot": slot, "flying": flying, "tilt_rad": list(tilt)}


def test_scene_written_in_well_known_schemas(tmp_path):
    """The recorder's messages, written and read back: the well-known schemas, every message
    decodes, every agent drawn with its rotors at their tilt, a lost agent marked, the link
    health colours, events as foxglove.Log; the JSON reader leaves these channels out."""
    m = default_mission()
    path = tmp_path / "gs.mcap"
    with FlightLogWriter(path, scene_topics(m.sysids)) as w:
        rec = SceneRecorder(m, w)
        rec.topology(
            Topology(
                1,
                tuple(m.sysids),
                tuple(e for e in m.edges if 4 not in e[:2]),
                {1: 1.0},
                dict.fromkeys(m.sysids, 0.5),
            )
        )
        rec.links({"zenoh/2->1": {"loss_pct": 20.0}, "zenoh/1->2": {"loss_pct": 1.0}})
        for k in range(3):
            t = 1.0 + 0.1 * k
            for a in m.sysids:
                rec.record(_record(a, [float(a), 2.0, -2.0, 0.0, 0.1, 0.2], a != 4), t)
            if k == 1:
                rec.event(round(t * 1e9), "lost", 4, "vehicle EMERGENCY")
            assert rec.tick(t, (0.0, 0.0, -2.0, 0.0, 0.0, 0.0))
        assert not rec.tick(1.25, None), "a scene 50 ms after the last one"
    channels, msgs = decoded(path)
    check_well_known(channels, GS_SCHEMAS)
    for a in m.sysids:
        assert channels[f"/gs/agent{a}/fix"] == ("foxglove.LocationFix", "protobuf", "protobuf")
    scenes = [x for t, _, x in msgs if t == "/gs/scene"]
    assert len(scenes) == 3
    last = scenes[-1]
    assert {f"agent{a}" for a in m.sysids} <= entity_ids(last)
    body = {e.id: e for e in last.entities}
    e1 = body["agent1"]
    assert e1.frame_id == "agent1" and e1.frame_locked
    assert len(e1.cylinders) == 3 and len(e1.lines[0].points) == 6
    # rotor 1 tilted 0.1 rad: its disc's orientation turned by that angle
    q = e1.cylinders[0].pose.orientation
    assert math.isclose(2 * math.acos(q.w), 0.1, rel_tol=1e-6)
    assert body["agent4"].texts[0].text == "4 LOST"
    assert body["agent4"].cubes[0].color.r > 0.8 and body["agent4"].cubes[0].color.g < 0.3
    assert "slot4" not in body and "slot1" in body
    links = body["links"].lines
    # the topology's 7 edges, and the mission's 2 to agent 4 drawn thin
    assert len(links) == len(m.edges)
    assert sum(ln.thickness < 0.02 for ln in links) == 2
    edge12 = next(ln for ln in links if ln.thickness > 0.02 and ln.points[0].x == 1.0)
    assert edge12.color.g < 0.7 and edge12.color.r > 0.9, "20 % loss on 2->1: amber"
    tf = next(x for t, _, x in msgs if t == "/gs/tf")
    frames = {(f.parent_frame_id, f.child_frame_id) for f in tf.transforms}
    assert ("map", "ned") in frames and ("ned", "agent6") in frames
    (log,) = [x for t, _, x in msgs if t == "/gs/log"]
    assert "agent 4" in log.message and log.level == 3  # WARNING
    slots = [x for t, _, x in msgs if t == "/gs/slots"][-1]
    assert slots.frame_id == "ned" and len(slots.poses) == len(m.sysids) - 1
    fix = next(x for t, _, x in msgs if t == "/gs/agent1/fix")
    assert 47.0 < fix.latitude < 48.0 and fix.altitude > 488.0
    log_json = read_flight_log(path)
    assert log_json.messages == [] and log_json.viewer_topics["/gs/scene"] == (
        "foxglove.SceneUpdate"
    )


# ------------------------------------------------------------------ a real run's logs
@pytest.mark.slow
def test_run_logs_carry_the_scene(default_up_run):
    """The built-in mission's logs: gs.mcap and every vehicle log carry the well-known channels
    beside the JSON ones, every message decodes, and the scene shows every agent."""
    _, log_dir = default_up_run
    channels, msgs = decoded(log_dir / "gs.mcap")
    check_well_known(channels, GS_SCHEMAS)
    assert channels["/gs/agent1"] == ("tiltswarm.gs.AgentStep", "jsonschema", "json")
    counts = Counter(t for t, _, _ in msgs)
    scenes = [x for t, _, x in msgs if t == "/gs/scene"]
    # 10 Hz through the formation and the landing
    assert counts["/gs/scene"] >= 10 * default_mission().duration_s
    agents = {f"agent{a}" for a in range(1, 7)}
    assert all(agents <= entity_ids(s) for s in scenes[5:])
    lost = [s for s in scenes if any(t.text == "4 LOST" for e in s.entities for t in e.texts)]
    assert lost, "agent 4's loss is marked in the scene"
    tilted = [
        e
        for s in scenes
        for e in s.entities
        if e.id.startswith("agent")
        and any(abs(c.pose.orientation.w) < 0.99999 for c in e.cylinders)
    ]
    assert tilted, "the rotors are drawn at their streamed tilt angles"
    for a in range(1, 7):
        ch, vmsgs = decoded(log_dir / f"vehicle{a}.mcap")
        check_well_known(ch, VEHICLE_SCHEMAS)
        tfs = [x for t, _, x in vmsgs if t == "/vehicle/tf"]
        assert tfs and {f.child_frame_id for f in tfs[-1].transforms} == {"ned", f"vehicle{a}"}
        fixes = [x for t, _, x in vmsgs if t == "/vehicle/fix"]
        assert max(f.altitude for f in fixes) > 488.0 + 1.5  # it flew


# ------------------------------------------------------------------ live
def _read_lines(proc: subprocess.Popen, lines: list[str], seen: threading.Event) -> None:
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("foxglove:"):
            seen.set()
    seen.set()


def _url(lines: list[str]) -> str:
    for line in lines:
        m = re.search(r"ws://127\.0\.0\.1:\d+", line)
        if line.startswith("foxglove:") and m:
            return m.group(0)
    raise AssertionError(f"no foxglove URL printed: {lines}")


@pytest.mark.slow
def test_live_view_while_a_lockstep_mission_flies(tmp_path):
    """``up --foxglove 0``: a viewer connects with the SDK's subprotocol, sees the advertised
    channels and schema names, subscribes and decodes a scene of every agent; a second viewer
    that connects and never reads does not stop the mission, which completes."""
    summary_path = tmp_path / "summary.json"
    proc = subprocess.Popen(
        [
            *tiltswarm_cmd(),
            "up",
            str(MISSIONS / "short_impaired.toml"),
            "--clock",
            "lockstep",
            "--foxglove",
            "0",
            "--log",
            str(tmp_path / "logs"),
            "--summary-json",
            str(summary_path),
            "--no-figures",
            "--quiet",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    seen = threading.Event()
    reader = threading.Thread(target=_read_lines, args=(proc, lines, seen), daemon=True)
    reader.start()
    stalled = None
    try:
        assert seen.wait(60), "up printed nothing"
        url = _url(lines)
        viewer = FoxgloveClient(url)
        assert viewer.subprotocol == SUBPROTOCOL
        want = {**GS_SCHEMAS, "/gs/agent3/fix": "foxglove.LocationFix"}
        chans = viewer.wait_channels([*want, "/gs/agent1"], 120)
        # a viewer that subscribes to everything and then never reads again: its socket and
        # its queue on the server fill, and the server must drop for it, not wait
        stalled = FoxgloveClient(url)
        stalled.wait_channels([*want, "/gs/agent1"], 60)
        stalled.subscribe(list(stalled.channels))
        for topic, name in want.items():
            assert chans[topic]["schemaName"] == name and chans[topic]["encoding"] == "protobuf"
        assert chans["/gs/agent1"]["encoding"] == "json"
        viewer.subscribe(["/gs/scene", "/gs/tf"])
        agents = {f"agent{a}" for a in load_mission(MISSIONS / "short_impaired.toml").sysids}
        got = viewer.wait_for(
            lambda r: r.topic == "/gs/scene" and agents <= entity_ids(r.message), 180
        )
        assert got.schema_name == "foxglove.SceneUpdate" and got.log_time_ns > 0
        tf = viewer.wait_for(lambda r: r.topic == "/gs/tf", 60)
        assert {f"agent{a}" for a in range(1, 7)} <= {
            f.child_frame_id for f in tf.message.transforms
        }
        assert proc.wait(timeout=300) == 0, "".join(lines[-40:])
    finally:
        if proc.poll() is None:
            proc.kill()
        for c in (stalled,):
            if c is not None:
                c.close()
    summary = json.loads(summary_path.read_text())
    assert summary["completed"], summary["failure"]


def _busy_port() -> socket.socket:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    return s


def _replay_on_a_busy_port(folder: Path) -> tuple[subprocess.CompletedProcess, int]:
    with _busy_port() as s:
        port = s.getsockname()[1]
        r = subprocess.run(
            [*tiltswarm_cmd(), "replay", str(folder), "--foxglove", str(port)],
            capture_output=True,
            text=True,
            timeout=60,
        )
    return r, port


def test_port_in_use_is_one_line(tmp_path):
    r, _ = _replay_on_a_busy_port(tmp_path)
    assert r.returncode == 2
    # the folder is checked first: an empty one is refused naming it
    assert "no MCAP file" in r.stderr and str(tmp_path) in r.stderr
    (tmp_path / "gs.mcap").write_bytes(b"")
    r, port = _replay_on_a_busy_port(tmp_path)
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert f"port {port}" in r.stderr and "in use" in r.stderr


# ------------------------------------------------------------------ replay
def _replay(args: list[str]) -> tuple[subprocess.Popen, list[str], threading.Event]:
    proc = subprocess.Popen(
        [*tiltswarm_cmd(), "replay", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines: list[str] = []
    seen = threading.Event()
    threading.Thread(target=_read_lines, args=(proc, lines, seen), daemon=True).start()
    return proc, lines, seen


@pytest.mark.slow
def test_replay_streams_a_recorded_run(default_up_run):
    """``tiltswarm replay LOGDIR``: waits for a viewer, then streams the ground station's and
    every vehicle's channels (the vehicles' as /vehicle<N>/...) at their log times."""
    _, log_dir = default_up_run
    proc, lines, seen = _replay([str(log_dir), "--foxglove", "0", "--speed", "20"])
    try:
        assert seen.wait(30)
        viewer = FoxgloveClient(_url(lines))
        chans = viewer.wait_channels(["/gs/scene", "/vehicle3/scene", "/vehicle3/output"], 30)
        assert chans["/vehicle3/scene"]["schemaName"] == "foxglove.SceneUpdate"
        viewer.subscribe(["/gs/scene", "/vehicle3/scene"])
        first = viewer.wait_for(lambda r: r.topic == "/gs/scene", 60)
        v3 = viewer.wait_for(lambda r: r.topic == "/vehicle3/scene", 60)
        assert v3.message.entities[0].frame_id == "vehicle3"
        later = viewer.wait_for(
            lambda r: r.topic == "/gs/scene" and r.log_time_ns > first.log_time_ns + 20e9, 60
        )
        assert {f"agent{a}" for a in range(1, 7)} <= entity_ids(later.message)
        assert proc.wait(timeout=120) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    assert any(re.match(r"replay done: \d+ messages", ln) for ln in lines), lines


def test_replay_of_a_damaged_log_streams_what_is_readable(tmp_path):
    """A log cut short mid-chunk and a file of garbage: the readable part streams, and the
    replay says where each file stopped."""
    from ground_station.view.live import LiveServer
    from ground_station.view.replay import replay

    m = default_mission()
    good = tmp_path / "whole.mcap"
    with FlightLogWriter(good, scene_topics(m.sysids), flush_interval_s=0.0) as w:
        rec = SceneRecorder(m, w)
        for k in range(50):
            for a in m.sysids:
                rec.record(_record(a, [float(a), 0.0, -2.0, 0.0, 0.0, 0.0]), 0.1 * k)
            rec.tick(0.1 * k, None)
    run = tmp_path / "run"
    run.mkdir()
    data = good.read_bytes()
    (run / "gs.mcap").write_bytes(data[: len(data) // 3])  # inside the data section
    (run / "vehicle2.mcap").write_bytes(b"\x89MCAP0\r\n" + b"\x07garbage" * 50)
    shutil.copy(good, run / "vehicle9.mcap")
    server = LiveServer(0)
    try:
        said: list[str] = []
        res = replay(run, server, float("inf"), echo=said.append)
    finally:
        server.close()
    assert set(res.problems) == {"gs.mcap", "vehicle2.mcap"}, res.problems
    assert "truncated" in res.problems["gs.mcap"] or "corrupt" in res.problems["gs.mcap"]
    assert "streamed up to" in res.problems["gs.mcap"]
    assert "corrupt" in res.problems["vehicle2.mcap"]
    whole = len(decoded(good)[1])
    assert whole < res.messages < 2 * whole  # all of vehicle9, part of gs
    assert len(said) == 2 and all(s.startswith("replay: ") for s in said)


def test_foxglove_flag_port_or_mission_after_it():
    """``--foxglove`` alone is port 8765; ``--foxglove 0`` a free port; ``--foxglove M.toml``
    the default port and that mission (the optional port took it); anything else refused."""
    from ground_station.cli import CliError, _foxglove_port, build_parser

    def port(*argv):
        args = build_parser().parse_args(["up", *argv])
        return _foxglove_port(args), args.mission

    assert port("--foxglove") == (8765, None)
    assert port("--foxglove", "0") == (0, None)
    assert port("m.toml", "--foxglove", "9000") == (9000, "m.toml")
    assert port("--foxglove", "m.toml") == (8765, "m.toml")
    assert port() == (None, None)
    with pytest.raises(CliError, match="expected a TCP port"):
        port("--foxglove", "abc")


def test_take_off_and_landing_drawn_from_the_shards_poses(tmp_path):
    """Outside the formation the shards report poses: the vehicles are drawn grey at them, with
    no slot and no edge; a pose with NaN in it is ignored. The poses survive the report's
    encoding."""
    from tiltswarm.swarm_keys import ShardReport

    m = default_mission()
    r = ShardReport("gs-1", m.swarm, m.name, "h", tuple(m.sysids), 1, "takeoff", 1.0)
    r.poses = {a: [float(a), 0.0, -1.0, 0.0, 0.0, 0.3, 0.1, 0.0, -0.1] for a in m.sysids}
    back = ShardReport.decode(r.encode())
    assert back.poses == r.poses
    path = tmp_path / "gs.mcap"
    with FlightLogWriter(path, scene_topics(m.sysids)) as w:
        rec = SceneRecorder(m, w)
        for a, pose in back.poses.items():
            rec.pose(a, pose, 1.0)
        rec.pose(1, [math.nan] * 9, 1.05)
        assert rec.tick(1.1, None)
    _, msgs = decoded(path)
    (scene,) = [x for t, _, x in msgs if t == "/gs/scene"]
    body = {e.id: e for e in scene.entities}
    assert {f"agent{a}" for a in m.sysids} <= set(body)
    assert not any(i.startswith("slot") for i in body) and body["links"].lines == []
    assert all(abs(body[f"agent{a}"].cubes[0].color.r - 0.65) < 1e-6 for a in m.sysids)
    (tf,) = [x for t, _, x in msgs if t == "/gs/tf"]
    a1 = next(f for f in tf.transforms if f.child_frame_id == "agent1")
    assert a1.translation.x == 1.0 and a1.translation.z == -1.0


def test_a_stalled_viewer_is_dropped_for_never_waited_for():
    """A viewer subscribed and not reading: the server queues a backlog for it and drops the
    rest; the writer goes on (5,000 messages of 10 kB, beyond any queue and socket buffer),
    and the viewer, reading again, gets the backlog and then the new messages."""
    from ground_station.view.live import BACKLOG, LiveServer

    server = LiveServer(0)
    viewer = None
    try:
        ch = server.channel("/big", "big", "jsonschema", b"{}", "json")
        viewer = FoxgloveClient(server.url)
        viewer.wait_channels(["/big"], 10)
        viewer.subscribe(["/big"])
        assert wait_for_subscription(server)
        data = json.dumps({"k": 0, "pad": "x" * 10_000}).encode()
        for k in range(5000):
            ch.log(data, log_time=k + 1)
        got = 0
        while True:  # what the server kept for it: the backlog and what the sockets held
            before = got
            viewer.pump(1.0)
            got += len(viewer.pending)
            viewer.pending.clear()
            if got == before:
                break
        assert 0 < got < 5000, got
        assert got <= BACKLOG + 1000  # the backlog and the socket buffers, no more
        ch.log(json.dumps({"k": 5001}).encode(), log_time=5001)
        late = viewer.wait_for(lambda r: r.log_time_ns == 5001, 10)
        assert late.message == {"k": 5001}
    finally:
        if viewer is not None:
            viewer.close()
        server.close()


def wait_for_subscription(server, deadline_s: float = 10.0) -> bool:
    import time

    end = time.monotonic() + deadline_s
    while not server.subscribed and time.monotonic() < end:
        time.sleep(0.01)
    return server.subscribed


def as_decoded(msg):
    """A Foxglove SDK message through its protobuf encoding and back, as a viewer reads it."""
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    sch = type(msg).get_schema()
    schema = Schema(id=1, name=sch.name, encoding=sch.encoding, data=bytes(sch.data))
    return DecoderFactory().decoder_for("protobuf", schema)(msg.encode())


def test_frames_and_rotor_discs_point_where_the_airframe_does():
    """The scene's geometry against the project's rotation and airframe code: ``map`` -> ``ned``
    takes north-east-down to east-north-up; a body pose is the attitude's quaternion; each
    propeller disc's axis is its rotor's thrust axis at its tilt (eq. 5), reversed."""
    from ground_station.view.scene import GEOMETRY
    from tiltswarm import viewer
    from tiltswarm.airframe import THRUST_AXIS_UNTILTED
    from tiltswarm.rotation import body_to_ned, quat_from_euler

    def rotate(q, v):
        return body_to_ned(q.w, q.x, q.y, q.z, v)

    q_map_ned = as_decoded(viewer.FrameTransforms(transforms=[viewer.ned_in_map(0)]))
    q_map_ned = q_map_ned.transforms[0].rotation
    assert rotate(q_map_ned, (1.0, 2.0, -3.0)) == pytest.approx((2.0, 1.0, 3.0))
    pose = as_decoded(viewer.PosesInFrame(poses=[viewer.pose((0, 0, 0, 0.1, -0.2, 2.0))]))
    q = pose.poses[0].orientation
    assert (q.w, q.x, q.y, q.z) == pytest.approx(quat_from_euler(0.1, -0.2, 2.0))
    tilts = (0.3, -0.2, 0.1)
    ent = viewer.tricopter_entity(0, "agent1", "agent1", GEOMETRY, tilts)
    (ent,) = as_decoded(viewer.SceneUpdate(entities=[ent])).entities
    for disc, t, a, hub in zip(
        ent.cylinders, GEOMETRY.tilt_directions, tilts, GEOMETRY.rotor_positions_m, strict=True
    ):
        thrust = [
            math.cos(a) * u + math.sin(a) * ti
            for u, ti in zip(THRUST_AXIS_UNTILTED, t, strict=True)
        ]
        axis = rotate(disc.pose.orientation, (0.0, 0.0, 1.0))
        assert axis == pytest.approx([-x for x in thrust])
        assert (disc.pose.position.x, disc.pose.position.y) == pytest.approx(hub[:2])


def test_gs_serves_the_view_only_where_the_coordinator_runs():
    r = subprocess.run(
        [*tiltswarm_cmd(), "gs", "--agents", "1", "--foxglove", "0"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "--foxglove" in r.stderr and "--coordinator" in r.stderr


def test_without_a_log_the_scene_goes_to_the_server_alone():
    """``tiltswarm gs --coordinator --foxglove`` without ``--log``: the coordinator's topics go
    to the live server through a writer with no file (LiveLog)."""
    from ground_station.runtime.station import gs_topics
    from ground_station.view.live import LiveLog, LiveServer

    m = default_mission()
    server = LiveServer(0)
    viewer = None
    try:
        sink = LiveLog(server, {**gs_topics(m.sysids), **scene_topics(m.sysids)})
        rec = SceneRecorder(m, sink)
        for a in m.sysids:
            rec.record(_record(a, [float(a), 0.0, -2.0, 0.0, 0.0, 0.0]), 0.0)
        sink.write("/gs/reference", 1, {"t_mission_s": 0.0, "r": [0.0] * 6})
        assert rec.tick(0.0, None)
        viewer = FoxgloveClient(server.url)
        viewer.wait_channels(["/gs/scene", "/gs/reference"], 10)
        viewer.subscribe(["/gs/scene"])
        assert wait_for_subscription(server)
        assert rec.tick(0.1, None)
        got = viewer.wait_for(lambda r: r.topic == "/gs/scene", 10)
        assert {f"agent{a}" for a in m.sysids} <= entity_ids(got.message)
        assert got.log_time_ns == 100_000_000
    finally:
        if viewer is not None:
            viewer.close()
        server.close()
