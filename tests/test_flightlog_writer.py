"""tiltswarm.flightlog's writer (mcap's Writer underneath): what it writes reads back, and a
log torn after its last flushed chunk reads to that chunk."""

import math
import random

import pytest

from tiltswarm.flightlog import VEHICLE_TOPICS, FlightLogWriter, read_flight_log


@pytest.mark.parametrize("seed", range(3))
def test_random_records_read_back_as_written(tmp_path, seed):
    rnd = random.Random(seed)
    topics = list(VEHICLE_TOPICS)
    written = []
    with FlightLogWriter(tmp_path / "log.mcap", VEHICLE_TOPICS, metadata={"seed": seed}) as w:
        for i in range(rnd.randint(1, 2000)):
            rec = {"a": rnd.random(), "b": [1, 2, 3.5], "s": "x" * rnd.randint(0, 50)}
            topic, t_ns = rnd.choice(topics), i * 2_500_000
            w.write(topic, t_ns, rec)
            written.append((topic, t_ns, rec))
    log = read_flight_log(tmp_path / "log.mcap")
    assert log.complete and log.metadata["seed"] == str(seed)
    got = [(m.topic, round(m.time_s * 1e9), m.data) for m in log.messages]
    assert sorted(got, key=lambda x: (x[1], x[0])) == sorted(written, key=lambda x: (x[1], x[0]))
    assert all(math.isfinite(m.data["a"]) for m in log.messages)


def test_a_torn_log_reads_to_its_last_flushed_chunk(tmp_path):
    w = FlightLogWriter(tmp_path / "torn.mcap", VEHICLE_TOPICS, flush_clock=lambda: 0.0)
    for i in range(10):
        w.write("/vehicle/output", i, {"x_m": i})
    w.flush()
    w.write("/vehicle/output", 11, {"x_m": 11})  # in a chunk never written: lost
    log = read_flight_log(tmp_path / "torn.mcap")
    assert not log.complete and len(log.messages) == 10


@pytest.mark.parametrize("chunk_size", [256 * 1024, 700])
def test_the_writers_own_records_are_mcaps_byte_for_byte(tmp_path, monkeypatch, chunk_size):
    """FlightLogWriter builds each Message record in one piece (flightlog._append_message);
    the file is the one mcap's Writer.add_message writes, to the byte (small chunks: the
    chunk closes mid-way as mcap closes it)."""
    from tiltswarm import flightlog

    def write(path):
        rnd = random.Random(5)
        w = FlightLogWriter(path, VEHICLE_TOPICS, flush_clock=lambda: 0.0, chunk_size=chunk_size)
        with w:
            for i in range(500):
                t = i * 2_500_000 - rnd.randint(0, 3_000_000)  # not always in order
                w.write(rnd.choice(list(VEHICLE_TOPICS)), max(t, 0), {"i": i, "v": rnd.random()})
                if i % 97 == 0:
                    w.flush()
        return path.read_bytes()

    ours = write(tmp_path / "ours.mcap")
    monkeypatch.setattr(flightlog, "_append_message", lambda *a: False)
    assert ours == write(tmp_path / "mcap.mcap")
