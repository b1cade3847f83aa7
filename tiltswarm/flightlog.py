"""MCAP flight logs: topics and schemas (defined once, with units), writer and reader.

Every vehicle writes one MCAP file (the ground station writes its own). Channels carry JSON
messages with a JSON Schema each; every numeric property states its unit in ``unit`` (and in
its description), so Foxglove shows the fields and a script knows what they mean. Message
``log_time`` and ``publish_time`` are simulation time in nanoseconds.

Messages are encoded with orjson (a non-finite float becomes ``null``); it is several times
faster than the standard library's encoder, which mattered on the vehicle's hot path. Beside
the JSON channels, the logs carry channels of Foxglove's well-known schemas (frames, the 3D
scene, positions on the globe, events: :mod:`tiltswarm.viewer`), protobuf-encoded: a topic whose
specification is a ``foxglove.messages`` class instead of ``(schema name, JSON schema)``. The
reader here returns the JSON channels; the others are for viewers (``tiltswarm replay``).

A writer can pass every message on, as encoded, to a live viewer too (``mirror``: an object
with ``write_bytes(topic, spec, time_ns, data)``, the ground station's Foxglove server).

Crash safety: the writer closes a chunk and flushes it to the file at least every
``flush_interval_s`` of wall time (of simulation time under the lockstep clock, so that the
file's bytes do not depend on machine load), so a ``kill -9`` loses at most that much. The
reader reads whatever a crash left behind and says how far it got.
"""

from __future__ import annotations

import json
import os
import struct
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import orjson

SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"


def _num(unit: str, description: str) -> dict:
    return {"type": "number", "unit": unit, "description": f"{description} [{unit}]"}


def _vec(unit: str, description: str, n: int = 3) -> dict:
    return {
        "type": "array",
        "items": {"type": "number"},
        "minItems": n,
        "maxItems": n,
        "unit": unit,
        "description": f"{description} [{unit}]",
    }


def _obj(title: str, props: dict[str, dict]) -> dict:
    return {"title": title, "type": "object", "properties": props, "required": list(props)}


#: A topic's specification: ``(schema name, JSON schema)`` for a JSON channel, or a Foxglove
#: SDK message class (``foxglove.messages.SceneUpdate``, ...) for a well-known protobuf one.
TopicSpec = Any


def topic_schema(spec: TopicSpec) -> tuple[str, str, bytes, str]:
    """``(schema name, schema encoding, schema data, message encoding)`` of a topic spec."""
    if isinstance(spec, tuple):
        name, schema = spec
        return name, SCHEMA_ENCODING, json.dumps(schema).encode(), MESSAGE_ENCODING
    sch = spec.get_schema()
    return sch.name, sch.encoding, bytes(sch.data), sch.encoding


def encode(record: Any) -> bytes:
    """A message's bytes: a dict as JSON, a Foxglove SDK message as its protobuf encoding."""
    return orjson.dumps(record) if type(record) is dict else record.encode()


#: Vehicle log topics: name -> (schema name, JSON schema). DESIGN.md contract topics:
#: the received 6-DOF setpoint, the measured 6-DOF output, rotor speeds and tilt angles,
#: mode / failsafe events; plus the full true state, battery and link statistics.
VEHICLE_TOPICS: dict[str, tuple[str, dict]] = {
    "/vehicle/setpoint": (
        "tiltswarm.Setpoint6",
        _obj(
            "6-DOF setpoint the inner loop tracks",
            {
                "x_m": _num("m", "north position setpoint"),
                "y_m": _num("m", "east position setpoint"),
                "z_m": _num("m", "down position setpoint"),
                "roll_rad": _num("rad", "roll setpoint"),
                "pitch_rad": _num("rad", "pitch setpoint"),
                "yaw_rad": _num("rad", "yaw setpoint"),
                "vel_ned_m_s": _vec("m/s", "velocity feed-forward, NED"),
                "acc_ned_m_s2": _vec("m/s^2", "acceleration feed-forward, NED"),
                "mode": {"type": "string", "description": "flight mode that produced the setpoint"},
            },
        ),
    ),
    "/vehicle/setpoint_rx": (
        "tiltswarm.SetpointReceived",
        _obj(
            "an offboard position setpoint as it arrived",
            {
                "stamp_ms": {
                    "type": "integer",
                    "unit": "ms",
                    "description": "sender's time_boot_ms (the telemetry it answers) [ms]",
                },
                "age_ms": _num("ms", "receive time minus stamp_ms"),
            },
        ),
    ),
    "/vehicle/output": (
        "tiltswarm.Output6",
        _obj(
            "measured 6-DOF output (state estimate)",
            {
                "x_m": _num("m", "north position"),
                "y_m": _num("m", "east position"),
                "z_m": _num("m", "down position"),
                "roll_rad": _num("rad", "roll"),
                "pitch_rad": _num("rad", "pitch"),
                "yaw_rad": _num("rad", "yaw"),
                "vel_ned_m_s": _vec("m/s", "velocity, NED"),
                "euler_rate_rad_s": _vec("rad/s", "Euler-angle rates"),
            },
        ),
    ),
    "/vehicle/state": (
        "tiltswarm.TrueState",
        _obj(
            "true rigid-body state (simulator)",
            {
                "position_ned_m": _vec("m", "position, NED"),
                "velocity_ned_m_s": _vec("m/s", "velocity, NED"),
                "q_wxyz": _vec("1", "attitude quaternion body to NED", 4),
                "body_rate_rad_s": _vec("rad/s", "body rates p, q, r"),
                "euler_rad": _vec("rad", "roll, pitch, yaw"),
                "on_ground": {"type": "boolean", "description": "resting on the ground plane"},
            },
        ),
    ),
    "/vehicle/actuators": (
        "tiltswarm.Actuators",
        _obj(
            "rotor speeds and tilt angles",
            {
                "rotor_speed_rad_s": _vec("rad/s", "measured rotor speeds 1..3"),
                "tilt_rad": _vec("rad", "measured tilt angles 1..3"),
                "rotor_cmd_rad_s": _vec("rad/s", "commanded rotor speeds"),
                "tilt_cmd_rad": _vec("rad", "commanded tilt angles"),
                "wrench_cmd": _vec("N|N m", "commanded body wrench Fx, Fy, Fz, Mx, My, Mz", 6),
                "saturated": {"type": "boolean", "description": "allocator gave something up"},
            },
        ),
    ),
    "/vehicle/battery": (
        "tiltswarm.Battery",
        _obj(
            "simulated battery",
            {
                "voltage_v": _num("V", "pack voltage"),
                "current_a": _num("A", "pack current"),
                "remaining_pct": _num("%", "remaining capacity"),
                "consumed_mah": _num("mAh", "charge used"),
            },
        ),
    ),
    "/vehicle/events": (
        "tiltswarm.Event",
        _obj(
            "mode, failsafe and fault events",
            {
                "kind": {
                    "type": "string",
                    "description": "mode | failsafe | fault | command | text",
                },
                "text": {"type": "string", "description": "what happened"},
                "mode": {"type": "string", "description": "flight mode after the event"},
                "severity": {"type": "integer", "description": "MAV_SEVERITY of the STATUSTEXT"},
            },
        ),
    ),
    "/vehicle/link": (
        "tiltswarm.LinkStats",
        _obj(
            "MAVLink statistics, cumulative",
            {
                "rx_messages": {"type": "integer", "description": "messages accepted"},
                "tx_messages": {"type": "integer", "description": "messages sent"},
                "bad_frames": {
                    "type": "integer",
                    "description": "frames refused (CRC, length, ...)",
                },
                "bad_signature": {"type": "integer", "description": "frames refused for signing"},
                "rejected": {"type": "integer", "description": "messages refused by the vehicle"},
                "ignored_other_target": {"type": "integer", "description": "addressed elsewhere"},
                "by_reason": {"type": "object", "description": "refusals per reason"},
            },
        ),
    ),
}


#: An MCAP Message record's head: opcode, record length, channel id, sequence, log time,
#: publish time (the MCAP specification's layout).
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_OPCODE = 0x05


def _append_message(w, channel_id: int, seq: int, time_ns: int, data: bytes) -> bool:
    """What ``mcap.writer.Writer.add_message`` does for a chunked writer (the statistics, the
    chunk's times and message index, the record), with the record's bytes built in one piece
    instead of field by field (its per-record cost was most of a log write); False when ``w``
    is not of that shape (then the caller uses ``add_message``). Held to ``add_message`` byte
    for byte by ``tests/test_flightlog_writer.py``."""
    cb = getattr(w, "_Writer__chunk_builder", None)
    st = getattr(w, "_Writer__statistics", None)
    limit = getattr(w, "_Writer__chunk_size", None)
    if cb is None or st is None or limit is None:
        return False
    if st.message_count == 0:
        st.message_start_time = time_ns
    else:
        st.message_start_time = min(time_ns, st.message_start_time)
    st.message_end_time = max(time_ns, st.message_end_time)
    st.channel_message_counts[channel_id] += 1
    st.message_count += 1
    if cb.num_messages == 0:
        cb.message_start_time = time_ns
    else:
        cb.message_start_time = min(cb.message_start_time, time_ns)
    cb.message_end_time = max(cb.message_end_time, time_ns)
    index = cb.message_indices.get(channel_id)
    if not index:
        from mcap.records import MessageIndex

        index = cb.message_indices[channel_id] = MessageIndex(channel_id=channel_id, records=[])
    buf = cb.record_writer._buffer
    index.records.append((time_ns, buf.tell()))
    cb.num_messages += 1
    head = _MESSAGE_HEAD.pack(_MESSAGE_OPCODE, 22 + len(data), channel_id, seq, time_ns, time_ns)
    buf.write(head)
    buf.write(data)
    if buf.tell() > limit:
        w._Writer__finalize_chunk()
    return True


class FlightLogWriter:
    """Writes JSON messages to an MCAP file, crash-safe to ``flush_interval_s``.

    Use as a context manager, or call :meth:`close`. Topics are registered on first use from
    ``topics`` (a mapping like :data:`VEHICLE_TOPICS`).
    """

    def __init__(
        self,
        path: Path | str,
        topics: dict[str, tuple[str, dict]],
        *,
        metadata: dict[str, str] | None = None,
        flush_interval_s: float = 0.5,
        chunk_size: int = 256 * 1024,
        flush_clock: Callable[[], float] | None = None,
        mirror: Any = None,
    ) -> None:
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._w = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._w.start(profile="", library="tiltswarm")
        self._topics = topics
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._clock = flush_clock if flush_clock is not None else time.monotonic
        self._last_flush = self._clock()
        self._seq: dict[str, int] = {}
        self.messages = 0
        self._closed = False
        self.mirror = mirror
        if metadata:
            self._w.add_metadata("tiltswarm", {k: str(v) for k, v in metadata.items()})

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            name, encoding, data, message_encoding = topic_schema(self._topics[topic])
            sid = self._w.register_schema(name, encoding, data)
            cid = self._w.register_channel(topic, message_encoding, sid)
            self._channels[topic] = cid
            self._seq[topic] = 0
        return cid

    def write(self, topic: str, time_ns: int, record: Any) -> None:
        """Append one message stamped with simulation time ``time_ns`` (log and publish time):
        a dict on a JSON topic, a Foxglove SDK message on a well-known one."""
        cid = self._channel(topic)
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        data = encode(record)
        if not _append_message(self._w, cid, seq, time_ns, data):
            t = time_ns
            self._w.add_message(cid, log_time=t, publish_time=t, sequence=seq, data=data)
        self.messages += 1
        if self.mirror is not None:
            self.mirror.write_bytes(topic, self._topics[topic], time_ns, data)
        now = self._clock()
        if now - self._last_flush >= self._flush_interval:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file."""
        if not self._closed:
            self._w.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._w.finish()
        self._fh.close()
        self._closed = True

    def abandon(self) -> None:
        """Stop where the file is, as a killed process does: what reached the file stays,
        what was still buffered in this process is dropped, no footer is written (the file
        reads as cut off, :attr:`FlightLog.complete` False)."""
        if self._closed:
            return
        self._closed = True
        null = os.open(os.devnull, os.O_WRONLY)
        try:  # the file's descriptor now writes to nowhere: closing drops the buffer
            os.dup2(null, self._fh.fileno())
        finally:
            os.close(null)
        self._fh.close()

    def __enter__(self) -> FlightLogWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class LogMessage:
    topic: str
    time_ns: int
    data: dict

    @property
    def time_s(self) -> float:
        return self.time_ns * 1e-9


@dataclass
class FlightLog:
    """What :func:`read_flight_log` found in a file."""

    path: Path
    messages: list[LogMessage] = field(default_factory=list)
    schemas: dict[str, dict] = field(default_factory=dict)
    metadata: dict[str, str] = field(default_factory=dict)
    #: the channels not read (Foxglove's well-known schemas): topic -> schema name
    viewer_topics: dict[str, str] = field(default_factory=dict)
    complete: bool = True
    problem: str = ""

    def topic(self, name: str) -> list[LogMessage]:
        return [m for m in self.messages if m.topic == name]

    @property
    def topics(self) -> set[str]:
        return {m.topic for m in self.messages}

    @property
    def last_time_s(self) -> float:
        return max((m.time_s for m in self.messages), default=0.0)


def stream_problem(exc: Exception) -> str:
    """What stopped a stream reader: a file cut short inside a record, or a corrupt one."""
    if type(exc).__name__ == "EndOfFile":
        return "truncated: the file ends inside a record (writer did not finish)"
    return f"corrupt record: {type(exc).__name__}: {exc}"


def _iter_stream(fh) -> Iterator:
    from mcap.stream_reader import StreamReader

    yield from StreamReader(fh, skip_magic=False, emit_chunks=False).records


def log_difference(a: Path | str, b: Path | str) -> str | None:
    """Where two flight logs differ: None when they hold the same bytes, else the first
    difference in their metadata, schemas or messages (topic, time, content), or - when every
    message is the same - the first byte offset at which the files differ.

    Under the lockstep clock two runs with the same seed must give None for every log."""
    a, b = Path(a), Path(b)
    ba, bb = a.read_bytes(), b.read_bytes()
    if ba == bb:
        return None
    la, lb = read_flight_log(a), read_flight_log(b)
    if la.metadata != lb.metadata:
        return f"metadata differs: {la.metadata} != {lb.metadata}"
    if la.schemas != lb.schemas:
        return "schemas differ"
    for i, (ma, mb) in enumerate(zip(la.messages, lb.messages, strict=False)):
        if (ma.topic, ma.time_ns, ma.data) != (mb.topic, mb.time_ns, mb.data):
            return (
                f"message {i} differs: {ma.topic} at {ma.time_s:.3f} s {ma.data} != "
                f"{mb.topic} at {mb.time_s:.3f} s {mb.data}"
            )
    if len(la.messages) != len(lb.messages):
        return f"{len(la.messages)} != {len(lb.messages)} messages (the same up to the shorter)"
    n = min(len(ba), len(bb))
    first = next((i for i in range(n) if ba[i] != bb[i]), n)
    return f"the same messages, but the bytes differ from offset {first} ({len(ba)} / {len(bb)})"


def read_flight_log(path: Path | str, topics: set[str] | None = None) -> FlightLog:
    """Read every JSON message of an MCAP flight log (of ``topics`` only, if given), in file
    order; the well-known Foxglove channels are named in ``viewer_topics``, not decoded.

    A file cut short by a crash (no footer, a torn last chunk) is read up to the last whole
    chunk; ``complete`` is then False and ``problem`` says what stopped the reader.
    """
    from mcap.records import Channel, DataEnd, Footer, Message, Metadata, Schema

    path = Path(path)
    log = FlightLog(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    seen_end = False
    with open(path, "rb") as fh:
        try:
            for rec in _iter_stream(fh):
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                    sch = schemas.get(rec.schema_id)
                    if sch is not None and sch.encoding == SCHEMA_ENCODING:
                        log.schemas[rec.topic] = json.loads(sch.data)
                    elif rec.message_encoding != MESSAGE_ENCODING:
                        log.viewer_topics[rec.topic] = sch.name if sch is not None else ""
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    if ch.message_encoding != MESSAGE_ENCODING:
                        continue
                    log.messages.append(LogMessage(ch.topic, rec.log_time, orjson.loads(rec.data)))
                elif isinstance(rec, Metadata):
                    log.metadata.update(rec.metadata)
                elif isinstance(rec, (DataEnd, Footer)):
                    seen_end = True
        except Exception as exc:  # truncated or corrupt tail
            log.complete = False
            log.problem = stream_problem(exc)
    if not seen_end and log.complete:
        log.complete = False
        log.problem = "file ends without an MCAP footer (writer did not finish)"
    return log
