"""MCAP flight logs: topics and schemas (defined once, with units), writer and reader.

Every vehicle writes one MCAP file (the ground station writes its own). Channels carry JSON
messages with a JSON Schema each; every numeric property states its unit in ``unit`` (and in
its description), so Foxglove shows the fields and a script knows what they mean. Message
``log_time`` and ``publish_time`` are simulation time in nanoseconds.

Messages are encoded with orjson (a non-finite float becomes ``null``); it is several times
faster than the standard library's encoder, which mattered on the vehicle's hot path.

Crash safety: the writer closes a chunk and flushes it to the file at least every
``flush_interval_s`` of wall time (of simulation time under the lockstep clock, so that the
file's bytes do not depend on machine load), so a ``kill -9`` loses at most that much. The
reader reads whatever a crash left behind and says how far it got.
"""

from __future__ import annotations

import json
import struct
import time
import zlib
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


# MCAP records (https://mcap.dev/spec), written here rather than by ``mcap.writer``: the same
# bytes as mcap's Writer with its defaults (zstd chunks, message / chunk / metadata indexes,
# statistics, summary offsets, no data-section CRC), at a fraction of its cost per message
# and without its import (about 20-50 ms of a vehicle's start-up: dataclasses, importlib.metadata).
MCAP_MAGIC = b"\x89MCAP0\r\n"
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT_INDEX = 0x06, 0x07, 0x08, 0x0A
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX = 0x0B, 0x0C, 0x0D
_OP_SUMMARY_OFFSET, _OP_DATA_END = 0x0E, 0x0F
#: opcode, record length, channel id, sequence, log time, publish time (then the data)
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_HEAD_FIELDS = 2 + 4 + 8 + 8


def _mcap_str(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _mcap_map(d: dict[str, str]) -> bytes:
    body = b"".join(_mcap_str(k) + _mcap_str(v) for k, v in d.items())
    return struct.pack("<I", len(body)) + body


def _mcap_record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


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
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = open(self.path, "wb")  # noqa: SIM115 (closed in close())
        self._pos = 0  # bytes written to the file
        self._topics = topics
        self._channels: dict[str, int] = {}
        self._flush_interval = flush_interval_s
        self._clock = flush_clock if flush_clock is not None else time.monotonic
        self._last_flush = self._clock()
        self._seq: dict[str, int] = {}
        self.messages = 0
        self._closed = False
        self._chunk_size = chunk_size
        # the chunk in progress: records, message times, message index per channel
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index: dict[int, list[int]] = {}  # channel -> [time, offset, ...]
        # the summary
        self._schema_records: list[bytes] = []
        self._channel_records: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._start_ns = self._end_ns = 0
        self._write(MCAP_MAGIC + _mcap_record(_OP_HEADER, _mcap_str("") + _mcap_str("tiltswarm")))
        if metadata:
            self._add_metadata("tiltswarm", {k: str(v) for k, v in metadata.items()})

    # ------------------------------------------------------------------ MCAP records
    def _write(self, data: bytes) -> None:
        self._fh.write(data)
        self._pos += len(data)

    def _add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = _mcap_record(_OP_METADATA, _mcap_str(name) + _mcap_map(data))
        index = struct.pack("<QQ", self._pos, len(rec)) + _mcap_str(name)
        self._metadata_indexes.append(_mcap_record(_OP_METADATA_INDEX, index))
        self._write(rec)

    def _channel(self, topic: str) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            schema_name, schema = self._topics[topic]
            sid = len(self._schema_records) + 1
            data = json.dumps(schema).encode()
            rec = _mcap_record(
                _OP_SCHEMA,
                struct.pack("<H", sid)
                + _mcap_str(schema_name)
                + _mcap_str(SCHEMA_ENCODING)
                + struct.pack("<I", len(data))
                + data,
            )
            self._schema_records.append(rec)
            self._add_to_chunk(rec)
            cid = len(self._channel_records) + 1
            rec = _mcap_record(
                _OP_CHANNEL,
                struct.pack("<HH", cid, sid)
                + _mcap_str(topic)
                + _mcap_str(MESSAGE_ENCODING)
                + _mcap_map({}),
            )
            self._channel_records.append(rec)
            self._add_to_chunk(rec)
            self._channels[topic] = cid
            self._seq[topic] = 0
        return cid

    def _add_to_chunk(self, rec: bytes) -> None:
        self._chunk += rec
        if len(self._chunk) > self._chunk_size:  # as mcap's Writer: the records may split
            self._finish_chunk()

    def _finish_chunk(self) -> None:
        if not self._chunk_messages:
            return
        import zstandard

        raw = bytes(self._chunk)
        packed = zstandard.compress(raw)
        start, end = self._chunk_start, self._chunk_end
        chunk = _mcap_record(
            _OP_CHUNK,
            struct.pack("<QQQI", start, end, len(raw), zlib.crc32(raw))
            + _mcap_str("zstd")
            + struct.pack("<Q", len(packed))
            + packed,
        )
        chunk_at = self._pos
        self._write(chunk)
        index_at = self._pos
        offsets = []
        indexes = bytearray()
        for cid, entries in self._chunk_index.items():
            offsets.append(struct.pack("<HQ", cid, index_at + len(indexes)))
            indexes += _mcap_record(
                _OP_MESSAGE_INDEX,
                struct.pack(f"<HI{len(entries)}Q", cid, len(entries) * 8, *entries),
            )
        self._write(bytes(indexes))
        self._chunk_indexes.append(
            _mcap_record(
                _OP_CHUNK_INDEX,
                struct.pack("<QQQQI", start, end, chunk_at, len(chunk), len(offsets) * 10)
                + b"".join(offsets)
                + struct.pack("<Q", len(indexes))
                + _mcap_str("zstd")
                + struct.pack("<QQ", len(packed), len(raw)),
            )
        )
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index = {}

    # ------------------------------------------------------------------ the interface
    def write(self, topic: str, time_ns: int, record: dict[str, Any]) -> None:
        """Append one message stamped with simulation time ``time_ns``."""
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._channel(topic)
        seq = self._seq[topic]
        self._seq[topic] = seq + 1
        data = orjson.dumps(record)
        chunk = self._chunk
        if self._chunk_messages:
            if time_ns < self._chunk_start:
                self._chunk_start = time_ns
        else:
            self._chunk_start = time_ns
        if time_ns > self._chunk_end:
            self._chunk_end = time_ns
        entries = self._chunk_index.get(cid)
        if entries is None:
            entries = self._chunk_index[cid] = []
        entries += (time_ns, len(chunk))
        self._chunk_messages += 1
        chunk += _MESSAGE_HEAD.pack(
            _OP_MESSAGE, _MESSAGE_HEAD_FIELDS + len(data), cid, seq, time_ns, time_ns
        )
        chunk += data
        if self.messages:
            if time_ns < self._start_ns:
                self._start_ns = time_ns
        else:
            self._start_ns = time_ns
        if time_ns > self._end_ns:
            self._end_ns = time_ns
        self._counts[cid] = self._counts.get(cid, 0) + 1
        self.messages += 1
        if len(chunk) > self._chunk_size:
            self._finish_chunk()
        now = self._clock()
        if now - self._last_flush >= self._flush_interval:
            self.flush()
            self._last_flush = now

    def flush(self) -> None:
        """Close the chunk in progress and push it to the file."""
        if not self._closed:
            self._finish_chunk()
            self._fh.flush()

    def close(self) -> None:
        if self._closed:
            return
        self._finish_chunk()
        self._write(_mcap_record(_OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._pos
        summary = bytearray()
        groups = []

        def group(opcode: int, records: list[bytes]) -> None:
            at = len(summary)
            for rec in records:
                summary.extend(rec)
            groups.append((opcode, summary_start + at, len(summary) - at))

        group(_OP_SCHEMA, self._schema_records)
        group(_OP_CHANNEL, self._channel_records)
        counts = b"".join(struct.pack("<HQ", c, n) for c, n in self._counts.items())
        stats = struct.pack(
            "<QHIIIIQQI",
            self.messages,
            len(self._schema_records),
            len(self._channel_records),
            0,
            len(self._metadata_indexes),
            len(self._chunk_indexes),
            self._start_ns,
            self._end_ns,
            len(counts),
        )
        group(_OP_STATISTICS, [_mcap_record(_OP_STATISTICS, stats + counts)])
        group(_OP_CHUNK_INDEX, self._chunk_indexes)
        group(_OP_ATTACHMENT_INDEX, [])
        group(_OP_METADATA_INDEX, self._metadata_indexes)
        offsets_start = summary_start + len(summary)
        for opcode, at, length in groups:
            summary += _mcap_record(_OP_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, at, length))
        footer_start = summary_start if summary else 0
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", _OP_FOOTER, 20, footer_start, offsets_start), crc)
        self._write(bytes(summary))
        self._write(
            _mcap_record(_OP_FOOTER, struct.pack("<QQI", footer_start, offsets_start, crc))
            + MCAP_MAGIC
        )
        self._fh.close()
        self._closed = True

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
    """Read every message of an MCAP flight log (of ``topics`` only, if given), in file order.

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
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None or (topics is not None and ch.topic not in topics):
                        continue
                    log.messages.append(LogMessage(ch.topic, rec.log_time, orjson.loads(rec.data)))
                elif isinstance(rec, Metadata):
                    log.metadata.update(rec.metadata)
                elif isinstance(rec, (DataEnd, Footer)):
                    seen_end = True
        except Exception as exc:  # truncated or corrupt tail
            log.complete = False
            if type(exc).__name__ == "EndOfFile":
                log.problem = "truncated: the file ends inside a record (writer did not finish)"
            else:
                log.problem = f"corrupt record: {type(exc).__name__}: {exc}"
    if not seen_end and log.complete:
        log.complete = False
        log.problem = "file ends without an MCAP footer (writer did not finish)"
    return log
