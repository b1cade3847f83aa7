"""``tiltswarm replay``: a recorded run streamed to a Foxglove WebSocket server, as it flew.

Consumes: a run's log folder (``gs.mcap`` and ``vehicle<N>.mcap``, any of them missing, cut
short or partly corrupt) or one MCAP file.
Publishes: every channel of those files, with its schema and encoding as recorded, on the live
server of :mod:`ground_station.view.live`, each message at its log time and paced by it (``speed``
times real time). A vehicle log's topics are renamed ``/vehicle<N>/...`` so that the
vehicles' channels stay apart (their frames are already ``vehicle<N>``); the ground station's
keep their names, as in ``tiltswarm up --foxglove``.

Files are read as streams, chunk by chunk, so a file with no footer or a torn tail streams what
precedes the damage; where each file stopped, and why, is in :attr:`ReplayResult.problems`.
"""

from __future__ import annotations

import heapq
import re
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from ground_station.view.live import LiveServer
from tiltswarm.flightlog import stream_problem


class ReplayError(ValueError):
    """Nothing to replay (no such folder, no MCAP file in it)."""


@dataclass
class ReplayResult:
    files: list[str] = field(default_factory=list)
    messages: int = 0
    first_s: float | None = None
    last_s: float | None = None
    #: file -> where it stopped and why (a file read to its end is not here)
    problems: dict[str, str] = field(default_factory=dict)
    stopped: bool = False


def log_files(path: Path | str) -> list[Path]:
    """The MCAP files of a run's folder (``gs.mcap`` first, vehicles by sysid), or the file."""
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise ReplayError(f"{path}: no such log folder or file")

    def order(p: Path) -> tuple:
        m = re.fullmatch(r"vehicle(\d+)(?:-\d+)?\.mcap", p.name)
        return (0, 0, p.name) if m is None else (1, int(m.group(1)), p.name)

    files = sorted(path.glob("*.mcap"), key=order)
    if not files:
        raise ReplayError(f"{path}: no MCAP file in it (a tiltswarm up / gs / sitl log folder)")
    return files


def _topic_prefix(path: Path) -> str | None:
    """``/vehicle<N>`` for a vehicle's log (its topics renamed), None for the others."""
    m = re.fullmatch(r"vehicle(\d+)(?:-\d+)?\.mcap", path.name)
    return None if m is None else f"/vehicle{m.group(1)}"


def _spec(schema, channel) -> tuple[str, str, bytes, str]:
    if schema is None:
        return "", "", b"", channel.message_encoding
    return schema.name, schema.encoding, bytes(schema.data), channel.message_encoding


def _rename(prefix: str | None, topic: str) -> str:
    if prefix is not None and topic.startswith("/vehicle/"):
        return prefix + topic[len("/vehicle") :]
    return topic


def channels_of(path: Path) -> dict[str, tuple[str, str, bytes, str]]:
    """The channels a file holds (topic as replayed -> spec), from its summary, or - a file
    cut short has none - from a pass over what is readable; advertised before streaming."""
    from mcap.reader import make_reader
    from mcap.records import Channel, Schema
    from mcap.stream_reader import StreamReader

    prefix = _topic_prefix(path)
    with open(path, "rb") as fh:
        try:
            summary = make_reader(fh).get_summary()
        except Exception:
            summary = None
        if summary is not None and summary.channels:
            return {
                _rename(prefix, ch.topic): _spec(summary.schemas.get(ch.schema_id), ch)
                for ch in summary.channels.values()
            }
        fh.seek(0)
        schemas: dict[int, Schema] = {}
        out: dict[str, tuple[str, str, bytes, str]] = {}
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    out[_rename(prefix, rec.topic)] = _spec(schemas.get(rec.schema_id), rec)
        except Exception:
            pass
    return out


def _messages(path: Path, result: ReplayResult) -> Iterator[tuple[int, int, str, tuple, bytes]]:
    """``(log time, order, topic, (schema name, schema encoding, schema data, message
    encoding), data)`` of every message the file holds, up to any damage (then the reason goes
    to ``result.problems``)."""
    from mcap.records import Channel, DataEnd, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    prefix = _topic_prefix(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, tuple[str, tuple]] = {}
    last_ns: int | None = None
    ended = False
    n = 0
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False, emit_chunks=False).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    spec = _spec(schemas.get(rec.schema_id), rec)
                    channels[rec.id] = (_rename(prefix, rec.topic), spec)
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    last_ns = rec.log_time
                    n += 1
                    yield rec.log_time, n, ch[0], ch[1], bytes(rec.data)
                elif isinstance(rec, (DataEnd, Footer)):
                    ended = True
        except Exception as exc:
            at = "" if last_ns is None else f", streamed up to {last_ns * 1e-9:.2f} s"
            what = stream_problem(exc)
            result.problems[path.name] = f"{what} (byte {fh.tell()}{at}, {n} messages)"
            return
    if not ended:
        at = "" if last_ns is None else f", streamed up to {last_ns * 1e-9:.2f} s"
        result.problems[path.name] = f"no MCAP footer: the writer did not finish{at}"


def replay(
    path: Path | str,
    server: LiveServer,
    speed: float = 1.0,
    stop: threading.Event | None = None,
    wait_for: Callable[[], bool] | None = None,
    echo=print,
) -> ReplayResult:
    """Stream the run at ``path`` (module doc) to ``server`` at ``speed`` times real time
    (``speed`` <= 0 or inf: as fast as it goes). ``wait_for``: before streaming, wait until it
    says True (a viewer subscribed) or ``stop`` is set."""
    if not speed > 0:
        raise ReplayError(f"--speed {speed}: expected a factor > 0")
    files = log_files(path)
    result = ReplayResult(files=[p.name for p in files])
    stop = stop if stop is not None else threading.Event()
    for p in files:  # every channel advertised before the first message: a viewer subscribes
        for topic, spec in channels_of(p).items():
            server.channel(topic, *spec)
    while wait_for is not None and not wait_for() and not stop.is_set():
        stop.wait(0.05)
    streams = [_messages(p, result) for p in files]
    wall0 = t0 = None
    for t_ns, _n, topic, spec, data in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
        if stop.is_set():
            result.stopped = True
            break
        if t0 is None:
            t0, wall0 = t_ns, time.monotonic()
        due = wall0 + (t_ns - t0) * 1e-9 / speed
        ahead = due - time.monotonic()
        if ahead > 0.002 and stop.wait(ahead):
            result.stopped = True
            break
        server.channel(topic, *spec).log(data, log_time=t_ns)
        result.messages += 1
        result.last_s = t_ns * 1e-9
        if result.first_s is None:
            result.first_s = result.last_s
    for name, why in result.problems.items():
        echo(f"replay: {name}: {why}")
    return result
