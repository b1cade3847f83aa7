"""tiltswarm.flightlog writes its MCAP records itself: the bytes must be those of mcap's own
Writer (zstd chunks, indexes, statistics, summary) for the same calls, and the reader must
read them back."""

import json
import math
import random

import orjson
import pytest
from mcap.writer import CompressionType, Writer

from tiltswarm.flightlog import (
    MESSAGE_ENCODING,
    SCHEMA_ENCODING,
    VEHICLE_TOPICS,
    FlightLogWriter,
    read_flight_log,
)


def _calls(seed: int) -> list[tuple[float, str, int, dict]]:
    rnd = random.Random(seed)
    topics = list(VEHICLE_TOPICS)
    out, t = [], 0.0
    for i in range(rnd.randint(0, 2000)):
        t += rnd.random() * 0.01
        rec = {"a": rnd.random(), "b": [1, 2, math.nan], "s": "x" * rnd.randint(0, 50)}
        out.append((t, rnd.choice(topics), max(0, i * 2_500_000 - rnd.randint(0, 3) * 1000), rec))
    return out


def _with_mcap(path, calls, metadata, chunk_size, flush_interval=0.5) -> None:
    """What FlightLogWriter did with mcap's Writer (the reference)."""
    clock = [0.0]
    with open(path, "wb") as fh:
        w = Writer(fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        w.start(profile="", library="tiltswarm")
        if metadata:
            w.add_metadata("tiltswarm", {k: str(v) for k, v in metadata.items()})
        channels, seq, last_flush = {}, {}, 0.0
        for t, topic, time_ns, rec in calls:
            clock[0] = t
            if topic not in channels:
                name, schema = VEHICLE_TOPICS[topic]
                sid = w.register_schema(name, SCHEMA_ENCODING, json.dumps(schema).encode())
                channels[topic] = w.register_channel(topic, MESSAGE_ENCODING, sid)
                seq[topic] = 0
            w.add_message(
                channels[topic],
                log_time=time_ns,
                publish_time=time_ns,
                sequence=seq[topic],
                data=orjson.dumps(rec),
            )
            seq[topic] += 1
            if t - last_flush >= flush_interval:
                w.flush()
                last_flush = t
        w.finish()


def _ours(path, calls, metadata, chunk_size) -> None:
    clock = [0.0]
    with FlightLogWriter(
        path, VEHICLE_TOPICS, metadata=metadata, chunk_size=chunk_size, flush_clock=lambda: clock[0]
    ) as w:
        for t, topic, time_ns, rec in calls:
            clock[0] = t
            w.write(topic, time_ns, rec)


@pytest.mark.parametrize("chunk_size", [256 * 1024, 1000])
@pytest.mark.parametrize("seed", range(6))
def test_the_same_bytes_as_mcaps_writer(tmp_path, seed, chunk_size):
    calls = _calls(seed)
    metadata = {"sysid": 3, "clock": "lockstep"} if seed % 2 else None
    _with_mcap(tmp_path / "ref.mcap", calls, metadata, chunk_size)
    _ours(tmp_path / "ours.mcap", calls, metadata, chunk_size)
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "ref.mcap").read_bytes()
    log = read_flight_log(tmp_path / "ours.mcap")
    assert log.complete and len(log.messages) == len(calls)
    assert [m.topic for m in log.messages] == [c[1] for c in calls]


def test_an_empty_log_and_a_torn_one(tmp_path):
    _with_mcap(tmp_path / "ref.mcap", [], {"a": 1}, 1000)
    _ours(tmp_path / "ours.mcap", [], {"a": 1}, 1000)
    assert (tmp_path / "ours.mcap").read_bytes() == (tmp_path / "ref.mcap").read_bytes()
    w = FlightLogWriter(tmp_path / "torn.mcap", VEHICLE_TOPICS, flush_clock=lambda: 0.0)
    for i in range(10):
        w.write("/vehicle/output", i, {"x_m": i})
    w.flush()
    w.write("/vehicle/output", 11, {"x_m": 11})  # in a chunk never written: lost
    log = read_flight_log(tmp_path / "torn.mcap")
    assert not log.complete and len(log.messages) == 10
