"""MAVLink 2 links over UDP, chosen by pymavlink connection strings.

``udpin:HOST:PORT`` binds and answers every peer that has talked to it (several ground
stations at once); ``udpout:HOST:PORT`` sends to that address and listens on the same socket
for replies. The MAVLink 2 dialect is chosen here, in code: pymavlink's ``mavutil`` would pick
MAVLink 1 unless an environment variable says otherwise.

Each datagram is parsed on its own: bytes of a malformed or truncated frame never leak into the
next datagram. Everything refused is counted in :class:`LinkStats`. The lockstep clock's
messages (its end-of-step markers and start-up greetings, :func:`is_clock_marker`) are the
clock's plumbing, not the link's traffic: they are never counted, so that the counters of a
lockstep run do not depend on how many greetings the wall clock let through before the first
step.
"""

from __future__ import annotations

import contextlib
import operator
import socket
import struct
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import common as mavlink2

#: The MAVLink 2 ``common`` dialect module every part of tiltswarm uses.
mav = mavlink2
_NAMED_VALUE_INT = mavlink2.MAVLink_named_value_int_message

_MAX_PEERS = 16
#: Largest datagram a batch (:func:`batched`) fills before it starts the next: MAVLink frames
#: may share a UDP datagram; below an Ethernet MTU, so no IP fragmentation between hosts.
BATCH_BYTES = 1400
#: ``NAMED_VALUE_INT.name`` of the lockstep clock's end-of-step markers (tiltswarm.lockstep).
CLOCK_MARKER_NAME = "lockstep"


def is_clock_marker(msg) -> bool:
    """A lockstep end-of-step marker (or a start-up greeting, a marker of step -1): clock
    plumbing, which a simulated link cut lets through and no counter counts (the cut is a fault
    of the simulated radio, the counters are its traffic; the clock is not part of what they
    model)."""
    t = type(msg)
    return (t is _NAMED_VALUE_INT or t is _LIGHT_MARKER) and msg.name == CLOCK_MARKER_NAME


_SIGNING_EPOCH_S = 1420070400  # 2015-01-01, the MAVLink signing timestamp origin
#: A stamp this much older than the last from the same sender is a restart, not reordering.
RESTART_JUMP_MS = 10_000


def overtaken(stamp_ms: int, last_ms: int | None) -> bool:
    """A message stamped ``stamp_ms`` came after one stamped ``last_ms`` from the same sender
    and is older (overtaken on a reordering link); a jump back of more than
    :data:`RESTART_JUMP_MS` is a restart of the sender's clock, and a stamp of 0 means none."""
    return stamp_ms > 0 and last_ms is not None and 0 < last_ms - stamp_ms < RESTART_JUMP_MS


class _MAVLink(mavlink2.MAVLink):
    """pymavlink's MAVLink with one fix to signing: the stream timestamp is kept only when the
    signature is good. pymavlink records a frame's timestamp before it checks the signature,
    so a single forged frame that claims a peer's address with a later timestamp made every
    genuine frame of that peer "old" (MAVLink's signing rules update it only on a good
    signature)."""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        key = (msgbuf[-13], srcSystem, srcComponent)
        stamps = self.signing.stream_timestamps
        before = stamps.get(key)
        ok = super().check_signature(msgbuf, srcSystem, srcComponent)
        if not ok:
            if before is None:
                stamps.pop(key, None)
            else:
                stamps[key] = before
        return ok


class LinkUrlError(ValueError):
    """A connection string that is not ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``."""


def parse_url(url: str) -> tuple[str, str, int]:
    """``(mode, host, port)`` of a pymavlink UDP connection string (``udpin`` port 0: any free
    port, see :attr:`MavLink.local_port`).

    >>> parse_url("udpin:127.0.0.1:14541")
    ('udpin', '127.0.0.1', 14541)
    """
    parts = url.split(":")
    if len(parts) != 3 or parts[0] not in ("udpin", "udpout", "udp"):
        raise LinkUrlError(f"bad MAVLink URL {url!r}: expected udpin:HOST:PORT or udpout:HOST:PORT")
    mode, host, port_s = parts
    try:
        port = int(port_s)
    except ValueError:
        raise LinkUrlError(f"bad MAVLink URL {url!r}: port {port_s!r} is not a number") from None
    if not 0 <= port < 65536 or (port == 0 and mode == "udpout"):
        raise LinkUrlError(f"bad MAVLink URL {url!r}: port {port} out of range")
    return ("udpin" if mode == "udp" else mode), host, port


def signing_timestamp(now_s: float | None = None) -> int:
    """MAVLink signing timestamp (10 us units since 2015-01-01) for a wall time."""
    t = time.time() if now_s is None else now_s
    return int((t - _SIGNING_EPOCH_S) * 1e5)


@dataclass
class LinkStats:
    """Counters of one link (cumulative). ``skipped``: messages of a type the reader does not
    use (:attr:`MavLink.skip`), by type: taken and counted in ``rx_messages`` like any other,
    their CRC checked, their fields not decoded."""

    rx_datagrams: int = 0
    rx_messages: int = 0
    rx_bytes: int = 0
    tx_messages: int = 0
    tx_bytes: int = 0
    bad_frames: int = 0
    bad_signature: int = 0
    last_error: str = ""
    by_reason: dict[str, int] = field(default_factory=dict)
    skipped: dict[str, int] = field(default_factory=dict)

    def count_bad(self, reason: str) -> None:
        """Count a refused frame under its category; keep the full reason as the last error."""
        self.bad_frames += 1
        key = _category(reason)
        self.by_reason[key] = self.by_reason.get(key, 0) + 1
        self.last_error = reason
        if key == "bad signature":
            self.bad_signature += 1


_CATEGORIES = (
    ("signature", "bad signature"),
    ("crc", "bad CRC"),
    ("incompat", "bad incompat flags"),
    ("prefix", "bad prefix"),
    ("length", "bad length"),
    ("unknown message", "unknown message id"),
    ("truncated", "truncated frame"),
)


def _category(reason: str) -> str:
    low = reason.lower()
    for needle, cat in _CATEGORIES:
        if needle in low:
            return cat
    return "malformed frame"


#: ``SO_TIMESTAMPNS`` (Linux; the socket module does not name it).
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("qq")
#: What a :class:`StampedSocket`'s last ``recvfrom`` found.
EMPTY, DATA, ERROR = "empty", "data", "error"


class StampedSocket:
    """A link's UDP socket that keeps the kernel's receive stamp of the datagram it read last
    (``SO_TIMESTAMPNS``: wall-clock time, :attr:`stamp`) and what its last ``recvfrom`` found
    (:data:`DATA`, :data:`EMPTY` or :data:`ERROR`), so that a reader knows when each datagram
    arrived, not when it was read: a process that wakes late (descheduled, a long tick, a
    pause) still sees its peers' messages at their arrival. :attr:`kernel` says whether the
    platform stamps (None until the first datagram: a socket option accepted is no promise).
    Everything else is the socket's own."""

    def __init__(self, sock: socket.socket) -> None:
        self._sock = sock
        self.sendto = sock.sendto
        self.fileno = sock.fileno
        self.stamp: float | None = None
        self.got = EMPTY
        self.kernel: bool | None = None
        try:
            sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:  # without kernel stamps a message counts as arrived when it is read
            self.kernel = False

    def recvfrom(self, bufsize: int):
        try:
            data, anc, _flags, addr = self._sock.recvmsg(bufsize, 64)
        except (BlockingIOError, InterruptedError):
            self.got = EMPTY
            raise
        except OSError:
            self.got = ERROR
            raise
        self.got = DATA
        self.stamp = None
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = _TIMESPEC.unpack_from(raw)
                self.stamp = sec + nsec * 1e-9
        if self.kernel is None:
            self.kernel = self.stamp is not None
        return data, addr

    def __getattr__(self, name: str):
        return getattr(self._sock, name)


class MavLink:
    """One UDP MAVLink 2 endpoint.

    Parameters
    ----------
    url: ``udpin:HOST:PORT`` or ``udpout:HOST:PORT``.
    source_system, source_component: our MAVLink address.
    signing_key: 32-byte secret; when set, outgoing frames are signed and incoming frames
        without a valid signature are refused (counted as ``bad_signature``).
    link_id: signing link id.
    """

    def __init__(
        self,
        url: str,
        source_system: int,
        source_component: int,
        signing_key: bytes | None = None,
        link_id: int = 0,
    ) -> None:
        self.url = url
        self.mode, host, port = parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        if self.mode == "udpin":
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self.sock.bind((host, port))
            self.peers: list[tuple[str, int]] = []
        else:
            self.sock.bind(("127.0.0.1" if host.startswith("127.") else "0.0.0.0", 0))
            self.peers = [(host, port)]
        self.sock.setblocking(False)
        self.mav = _MAVLink(None, source_system, source_component)
        self.mav.robust_parsing = True
        if signing_key is not None:
            if len(signing_key) != 32:
                raise ValueError(f"signing key must be 32 bytes, got {len(signing_key)}")
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = link_id
            self.mav.signing.timestamp = signing_timestamp()
        self.stats = LinkStats()
        #: message ids this reader does not use: their frames are checked (CRC) and counted
        #: but not decoded (:class:`SkippedMessage`); see :meth:`skip_unread`
        self.skip: frozenset[int] = frozenset()
        #: message ids decoded into :class:`LightMessage` records (unsigned frames on an
        #: unsigned link) instead of pymavlink objects; see :meth:`decode_light`
        self.light: frozenset[int] = frozenset()
        self.cut = False  # link-cut fault: drop everything both ways
        #: simulated impairment (tiltswarm.impair) of what we receive / send, and its clock
        #: ``() -> (now_s, window_s)``; the lockstep clock's markers are never impaired
        self.impair_rx = None
        self.impair_tx = None
        self.impair_clock = None
        #: frames held by :func:`batched` until it ends: (frame, counted)
        self._batch: list[tuple[bytes, bool]] | None = None
        self._batch_depth = 0

    @property
    def signing(self) -> bool:
        return self.mav.signing.secret_key is not None

    def skip_unread(self, used: Iterable[str]) -> None:
        """Decode only the message types named in ``used`` (and the lockstep clock's
        markers): every other known type is taken as a :class:`SkippedMessage` - its frame
        checked and counted as before, its fields left undecoded (``stats.skipped``)."""
        keep = {*used, "NAMED_VALUE_INT"}
        self.skip = frozenset(i for i, c in mavlink2.mavlink_map.items() if c.msgname not in keep)

    def decode_light(self, types: Iterable[str]) -> None:
        """Decode the message types named in ``types`` (the lockstep clock's markers too) into
        :class:`LightMessage` records - their fields by name, the sender, the sequence number,
        read-only - instead of pymavlink message objects (a ground station's telemetry: every
        vehicle, every period). The frames refused, a signed frame or a signing link take
        pymavlink's path as before."""
        keep = {*types, "NAMED_VALUE_INT"}
        self.light = frozenset(i for i, c in mavlink2.mavlink_map.items() if c.msgname in keep)

    def fileno(self) -> int:
        return self.sock.fileno()

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def close(self) -> None:
        self.sock.close()

    # ------------------------------------------------------------------------------------
    def send(self, msg) -> None:
        """Encode and send one message to every peer (no peer yet: dropped), through the
        simulated impairment. The lockstep clock's markers and greetings always pass the
        impairment and a cut, and are not counted."""
        self._send_frame(pack(msg, self.mav), is_clock_marker(msg))

    def send_fields(self, cls, values: Sequence) -> None:
        """:meth:`send` of the message ``cls`` whose fields, in wire order
        (``cls.ordered_fieldnames``; an array as a sequence), are ``values``, without making
        the message object (a setpoint's two messages, every period, every vehicle)."""
        self._send_frame(pack_fields(cls, values, self.mav), False)

    def send_marker_fields(self, values: Sequence) -> None:
        """:meth:`send` of a lockstep clock marker (``NAMED_VALUE_INT`` named
        :data:`CLOCK_MARKER_NAME`) whose fields, in wire order, are ``values``."""
        if values[2] != CLOCK_MARKER_NAME.encode():
            raise ValueError(f"not a clock marker: {values!r}")
        self._send_frame(pack_fields(_NAMED_VALUE_INT, values, self.mav), True)

    def _send_frame(self, buf: bytes, marker: bool) -> None:
        self.mav.seq = (self.mav.seq + 1) % 256
        self.mav.total_packets_sent += 1
        self.mav.total_bytes_sent += len(buf)
        if marker:  # the clock's: never cut, impaired or counted
            self._sendto(buf, count=False)
            return
        if self.cut:
            return
        if self.impair_tx is not None:
            now, window = self.impair_clock()
            for b in self.impair_tx.offer(buf, now, window):
                self._sendto(b)
            return
        self._sendto(buf)

    def flush(self) -> None:
        """Send the impaired messages whose (simulated) latency has passed."""
        if self.impair_tx is not None and self.impair_tx.queued:
            for b in self.impair_tx.due(self.impair_clock()[0]):
                self._sendto(b)

    def _sendto(self, buf: bytes, count: bool = True) -> None:
        if self._batch is not None:
            self._batch.append((buf, count))
            return
        self._send_datagram(buf, int(count), len(buf) if count else 0)

    def _send_datagram(self, buf: bytes, messages: int, counted_bytes: int) -> None:
        for peer in self.peers:
            try:
                self.sock.sendto(buf, peer)
            except OSError:  # peer gone (ICMP unreachable) or buffer full: like a lost frame
                continue
            self.stats.tx_messages += messages
            self.stats.tx_bytes += counted_bytes

    def begin_batch(self) -> None:
        """Hold every frame sent from now on until the matching :meth:`end_batch` (batches
        nest: the outermost one sends; see :func:`batched`)."""
        self._batch_depth += 1
        if self._batch is None:
            self._batch = []

    def end_batch(self) -> None:
        """End a batch; the outermost sends the held frames, in order, in as few datagrams as
        :data:`BATCH_BYTES` allows."""
        self._batch_depth = max(0, self._batch_depth - 1)
        if self._batch_depth:
            return
        held, self._batch = self._batch, None
        if not held:
            return
        buf, n, nbytes = bytearray(), 0, 0
        for frame, count in held:
            if buf and len(buf) + len(frame) > BATCH_BYTES:
                self._send_datagram(bytes(buf), n, nbytes)
                buf, n, nbytes = bytearray(), 0, 0
            buf += frame
            if count:
                n += 1
                nbytes += len(frame)
        self._send_datagram(bytes(buf), n, nbytes)

    def send_raw(self, data: bytes) -> None:
        """Send bytes as they are (for tests that must send malformed frames)."""
        for peer in self.peers:
            self.sock.sendto(data, peer)

    def stamp_arrivals(self) -> None:
        """Read the kernel's receive stamp of every datagram from now on
        (:class:`StampedSocket`; :meth:`recv` hands them out)."""
        if not isinstance(self.sock, StampedSocket):
            self.sock = StampedSocket(self.sock)

    @property
    def kernel_stamps(self) -> bool | None:
        """Whether datagrams carry the kernel's receive stamp (None: not known yet, or not
        asked for with :meth:`stamp_arrivals`)."""
        return getattr(self.sock, "kernel", None)

    def recv(
        self,
        max_datagrams: int = 256,
        stamps: list[float] | None = None,
        until_marker: bool = False,
    ) -> list:
        """All messages that have arrived, decoded; malformed frames are counted, not returned.
        ``stamps``: gets each returned message's arrival on the monotonic clock - its
        datagram's kernel receive stamp after :meth:`stamp_arrivals` where the platform gives
        one, else the time it was read (a message the simulated impairment held: when it was
        let through). ``until_marker``: stop after a datagram that ends with a lockstep clock
        marker (the peer's step is in, and it sends nothing more until it is granted the next:
        the read that would find the socket empty is left out)."""
        out = []
        sock = self.sock
        offset = None  # wall clock - monotonic clock, read once per call
        for _ in range(max_datagrams):
            try:
                data, addr = sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # ICMP port unreachable from an earlier send
                continue
            n0 = len(out)
            if self.cut:  # only the lockstep clock's markers pass a cut link
                out.extend(m for m in self._parse(data) if is_clock_marker(m))
            else:
                self._take_datagram(data, addr, out)
            if stamps is not None and len(out) > n0:
                kernel = getattr(sock, "stamp", None)
                if kernel is None:
                    arrived = time.monotonic()
                else:
                    if offset is None:
                        offset = time.time() - time.monotonic()
                    arrived = kernel - offset
                stamps.extend([arrived] * (len(out) - n0))
            if until_marker and len(out) > n0 and is_clock_marker(out[-1]):
                break
        if self.impair_rx is not None and self.impair_rx.queued:
            n0 = len(out)
            out.extend(self.impair_rx.due(self.impair_clock()[0]))
            if stamps is not None and len(out) > n0:
                stamps.extend([time.monotonic()] * (len(out) - n0))
        return out

    def _take_datagram(self, data: bytes, addr, out: list) -> None:
        """One datagram's messages into ``out`` (through the simulated impairment)."""
        msgs = self._parse(data)
        if not msgs or not is_clock_marker(msgs[0]) or not all(map(is_clock_marker, msgs)):
            self.stats.rx_datagrams += 1
            self.stats.rx_bytes += len(data)
        # a peer is whoever sent a frame we accept (with signing: a good signature), so
        # strangers cannot crowd the ground station out of the peer list
        if msgs and self.mode == "udpin" and addr not in self.peers:
            if len(self.peers) >= _MAX_PEERS:
                self.peers.pop(0)
            self.peers.append(addr)
        if self.impair_rx is None:
            out.extend(msgs)
            return
        now, window = self.impair_clock()
        for m in msgs:
            if is_clock_marker(m):
                out.append(m)
            else:
                out.extend(self.impair_rx.offer(m, now, window))

    def _parse(self, data: bytes) -> list:
        frames = _frames(data)
        if frames is not None:
            return self._decode_frames(data, frames)
        mav = self.mav
        msgs = []
        try:
            m = mav.parse_char(data)
            while m is not None:
                if isinstance(m, mavlink2.MAVLink_bad_data):
                    self.stats.count_bad(str(m.reason))
                else:
                    self._take(m, msgs)
                m = mav.parse_char(b"")
        except Exception as exc:  # pymavlink raises on some corrupt input even when robust
            self.stats.count_bad(f"{type(exc).__name__}: {exc}")
        if mav.buf_len() > 0:  # a truncated frame: never let it prefix the next datagram
            self.stats.count_bad("truncated frame")
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False
        return msgs

    def _decode_frames(self, data: bytes, frames: list[tuple[int, int]]) -> list:
        """A datagram of whole MAVLink 2 frames: each decoded by pymavlink's ``decode`` (CRC,
        signature, fields), as its stream parser would, without its byte-at-a-time framing
        (most of the cost of a receive)."""
        mav = self.mav
        mav.total_bytes_received += len(data)
        msgs = []
        fast = mcrf4xx is not None and mav.signing.secret_key is None
        light = self.light
        for start, end in frames:
            if fast and not data[start + 2]:  # unsigned, unsigned link: the fast decode
                msgid = data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16
                if msgid in light:  # a light record straight from the frame's bytes
                    spec = _LIGHT_SPECS.get(msgid) or _light_spec(msgid)
                    lc, extra, unpacker, size, order = spec
                    crc = data[end - 2] | data[end - 1] << 8
                    if mcrf4xx(extra, mcrf4xx(data[start + 1 : end - 2], 0xFFFF)) == crc:
                        if data[start + 1] >= size:
                            t = unpacker.unpack_from(data, start + 10)
                        else:  # MAVLink 2 trims trailing zeros
                            payload = data[start + 10 : end - 2]
                            t = unpacker.unpack_from(payload + bytes(size - len(payload)))
                        src, comp, seq = data[start + 5], data[start + 6], data[start + 4]
                        if order is None:
                            m = tuple.__new__(lc, (*t, src, comp, seq))
                        elif lc is _LIGHT_MARKER:  # (time_boot_ms, value, name) on the wire
                            name = _NAMES.get(t[2]) or _name(t[2])
                            m = tuple.__new__(lc, (t[0], name, t[1], src, comp, seq))
                        else:
                            m = _light(mavlink2.mavlink_map[msgid], order, t, src, comp, seq)
                        mav.total_packets_received += 1
                        msgs.append(m)
                        if not is_clock_marker(m):  # the clock's plumbing is not counted
                            self.stats.rx_messages += 1
                        continue
                m = _decode_unsigned(data, start, end, self.skip, self.light)
                if m is not None:
                    mav.total_packets_received += 1
                    if type(m) is SkippedMessage:
                        sk = self.stats.skipped
                        sk[m._type] = sk.get(m._type, 0) + 1
                    self._take(m, msgs)
                    continue
            try:
                m = mav.decode(bytearray(data[start:end]))
            except mavlink2.MAVError as exc:
                self.stats.count_bad(str(exc.message))
                mav.total_receive_errors += 1
                continue
            except Exception as exc:  # as in the stream parser's path
                self.stats.count_bad(f"{type(exc).__name__}: {exc}")
                continue
            mav.total_packets_received += 1
            self._take(m, msgs)
        return msgs

    def _take(self, m, msgs: list) -> None:
        """A decoded message: kept and counted, or counted as refused (an unknown id)."""
        if isinstance(m, mavlink2.MAVLink_unknown):
            self.stats.count_bad(f"unknown message id {m.get_msgId()}")
            return
        msgs.append(m)
        if not is_clock_marker(m):  # the clock's plumbing is not counted
            self.stats.rx_messages += 1


_V2_MARKER = mavlink2.PROTOCOL_MARKER_V2
_V2_OVERHEAD = mavlink2.HEADER_LEN_V2 + 2  # header and CRC around the payload
_SIGNED = mavlink2.MAVLINK_IFLAG_SIGNED


def _frames(data: bytes) -> list[tuple[int, int]] | None:
    """``(start, end)`` of each frame when ``data`` is nothing but whole MAVLink 2 frames with
    valid incompat flags (what every sender here puts in a datagram), else None: then the
    stream parser takes the datagram, with its account of what is wrong."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != _V2_MARKER or i + 3 > n:
            return None
        flags = data[i + 2]
        if flags & ~_SIGNED:
            return None
        end = (
            i + data[i + 1] + _V2_OVERHEAD + (mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN if flags else 0)
        )
        if end > n:
            return None
        out.append((i, end))
        i = end
    return out or None


mcrf4xx = mavlink2.mcrf4xx  # CRC-16/MCRF4XX in C (fastcrc), None without it
_HEADER_V2 = struct.Struct("<BBBBBBBHB")


class SkippedMessage:
    """A frame of a message type its reader does not use (:meth:`MavLink.skip_unread`): its
    CRC checked, its header read, its payload not decoded. Answers what every reader asks of
    any message (type, id, sender)."""

    __slots__ = ("_comp", "_msgid", "_seq", "_src", "_type")

    def __init__(self, mtype: str, msgid: int, src: int, comp: int, seq: int) -> None:
        self._type, self._msgid, self._src, self._comp, self._seq = mtype, msgid, src, comp, seq

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:  # noqa: N802 (pymavlink's name)
        return self._msgid

    def get_srcSystem(self) -> int:  # noqa: N802 (pymavlink's name)
        return self._src

    def get_srcComponent(self) -> int:  # noqa: N802 (pymavlink's name)
        return self._comp

    def get_seq(self) -> int:
        return self._seq


def _field_plan(cls):
    """How :meth:`pymavlink MAVLink.decode` builds a ``cls`` from its unpacked payload: per
    constructor argument ``(first tuple index, count)`` (count > 1: an array); for a type of
    scalar numbers only, the one ``operator.itemgetter`` that picks its arguments."""
    lengths = cls.lengths
    plan = tuple((sum(lengths[:o]), lengths[o]) for o in cls.orders)
    if all(n == 1 for _, n in plan) and "s" not in cls.unpacker.format and len(plan) > 1:
        return operator.itemgetter(*(tip for tip, _ in plan))
    return plan


_DECODE_PLANS: dict[int, tuple] = {}


def _decode_unsigned(
    data: bytes, start: int, end: int, skip: frozenset[int], light: frozenset[int] = frozenset()
):
    """One whole unsigned MAVLink 2 frame ``data[start:end]`` decoded as pymavlink's
    ``MAVLink.decode`` decodes it (the same message object, fields and header), without its
    generic per-field work; a type in ``skip``: a :class:`SkippedMessage`; a type in ``light``:
    a :class:`LightMessage` of the same fields. None when the frame is not a known type with a
    good CRC: the caller hands it to pymavlink, which says what is wrong (the same reasons, the
    same counters)."""
    msgid = data[start + 7] | data[start + 8] << 8 | data[start + 9] << 16
    cls = mavlink2.mavlink_map.get(msgid)
    if cls is None:
        return None
    crc_rx = data[end - 2] | data[end - 1] << 8
    if mcrf4xx(_CRC_EXTRA[cls], mcrf4xx(data[start + 1 : end - 2], 0xFFFF)) != crc_rx:
        return None
    if msgid in skip:
        return SkippedMessage(cls.msgname, msgid, data[start + 5], data[start + 6], data[start + 4])
    plan = _DECODE_PLANS.get(msgid)
    if plan is None:
        plan = _DECODE_PLANS[msgid] = _field_plan(cls)
    unpacker = cls.unpacker
    payload = data[start + 10 : end - 2]
    size = unpacker.size
    if len(payload) < size:
        payload += bytes(size - len(payload))  # MAVLink 2 trims trailing zeros
    t = unpacker.unpack_from(payload)
    if msgid in light:
        return _light(cls, plan, t, data[start + 5], data[start + 6], data[start + 4])
    if type(plan) is tuple:
        args = []
        for tip, n in plan:
            f = t[tip]
            if type(f) is bytes:
                args.append(f.rstrip(b"\x00"))
            elif n == 1:
                args.append(f)
            else:
                args.append(list(t[tip : tip + n]))
        m = cls(*args)
    else:
        m = cls(*plan(t))
    msgbuf = bytearray(data[start:end])
    m._signed = False
    m._msgbuf = msgbuf
    m._payload = msgbuf[6:-2]  # (pymavlink's offset, kept alike)
    m._crc = crc_rx
    m._header = mavlink2.MAVLink_header(
        msgid,
        0,
        data[start + 3],
        data[start + 1],
        data[start + 4],
        data[start + 5],
        data[start + 6],
    )
    return m


class LightMessage(tuple):
    """A received message as a read-only record (:meth:`MavLink.decode_light`): its fields by
    name, as pymavlink's message of the same frame has them (a string field decoded, an array
    a list), and what every reader asks of any message (type, id, sender, sequence number, the
    header of an unsigned frame). One subclass per type (:func:`light_class`)."""

    __slots__ = ()
    _type = ""
    _msgid = -1

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:  # noqa: N802 (pymavlink's name)
        return self._msgid

    def get_srcSystem(self) -> int:  # noqa: N802 (pymavlink's name)
        return self[-3]

    def get_srcComponent(self) -> int:  # noqa: N802 (pymavlink's name)
        return self[-2]

    def get_seq(self) -> int:
        return self[-1]

    @property
    def _header(self) -> mavlink2.MAVLink_header:
        """The header of the (unsigned) frame, as pymavlink's message has it (its length
        not kept: 0)."""
        return mavlink2.MAVLink_header(self._msgid, 0, 0, 0, self[-1], self[-3], self[-2])

    def __repr__(self) -> str:
        fields = ", ".join(f"{n}={v!r}" for n, v in zip(self._fieldnames, self, strict=False))
        return f"{self._type} {{{fields}}}"


_LIGHT: dict[int, type] = {}


def light_class(cls) -> type:
    """The :class:`LightMessage` subclass of pymavlink message class ``cls``: a tuple of its
    fields (``cls.fieldnames``, the constructor's order) and the sender's system, component
    and sequence number."""
    lc = _LIGHT.get(cls.id)
    if lc is None:
        ns = {
            "__slots__": (),
            "_type": cls.msgname,
            "_msgid": cls.id,
            "_fieldnames": tuple(cls.fieldnames),
        }
        for i, name in enumerate(cls.fieldnames):
            ns[name] = property(operator.itemgetter(i), doc=f"{cls.msgname}.{name}")
        lc = _LIGHT[cls.id] = type(f"Light_{cls.msgname}", (LightMessage,), ns)
    return lc


#: msgid -> (light class, CRC extra byte, unpacker, payload size, plan): what the receive of
#: a light type needs of it (plan None: the unpacked payload is the fields, in order)
_LIGHT_SPECS: dict[int, tuple] = {}


def _light_spec(msgid: int) -> tuple:
    cls = mavlink2.mavlink_map[msgid]
    plan = _DECODE_PLANS.get(msgid)
    if plan is None:
        plan = _DECODE_PLANS[msgid] = _field_plan(cls)
    identity = list(cls.orders) == list(range(len(cls.orders))) and all(n == 1 for n in cls.lengths)
    scalar = "s" not in cls.unpacker.format
    spec = (
        light_class(cls),
        _CRC_EXTRA[cls],
        cls.unpacker,
        cls.unpacker.size,
        None if identity and scalar else plan,
    )
    _LIGHT_SPECS[msgid] = spec
    return spec


#: NAMED_VALUE_INT names as pymavlink decodes them, by their bytes (the clock's markers)
_NAMES: dict[bytes, str] = {}


def _name(raw: bytes) -> str:
    name = raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")
    if len(_NAMES) < 256:
        _NAMES[raw] = name
    return name


def _light(cls, plan, t: tuple, src: int, comp: int, seq: int) -> LightMessage:
    """The :class:`LightMessage` of ``cls`` from its unpacked payload ``t``."""
    lc = _LIGHT.get(cls.id) or light_class(cls)
    if type(plan) is not tuple:
        return tuple.__new__(lc, (*plan(t), src, comp, seq))
    args = []
    for tip, n in plan:
        f = t[tip]
        if type(f) is bytes:  # as pymavlink's constructor decodes a char field
            args.append(f.rstrip(b"\x00").split(b"\x00", 1)[0].decode("ascii", errors="replace"))
        elif n == 1:
            args.append(f)
        else:
            args.append(list(t[tip : tip + n]))
    return tuple.__new__(lc, (*args, src, comp, seq))


def _pack_plan(cls) -> tuple | None:
    """The attributes a ``cls`` packs, in wire order, as its generated ``pack`` reads them:
    ``(attribute, count)`` (count 0: a scalar; a char array packs its raw bytes); None when
    the class is not of that shape."""
    out = []
    for name, n in zip(cls.ordered_fieldnames, cls.array_lengths, strict=True):
        ftype = cls.fieldtypes[cls.fieldnames.index(name)]
        if ftype == "char":
            out.append((f"_{name}_raw", 0))
        else:
            out.append((name, n))
    return tuple(out)


_PACK_PLANS: dict[type, tuple] = {}


def pack(msg, mav_: mavlink2.MAVLink) -> bytes:
    """``msg.pack(mav_)``, byte for byte, with pymavlink's generic framing done in one pass
    (its ``_pack`` took 14 us a message here; a signing link keeps pymavlink's own)."""
    if mav_.signing.sign_outgoing or mcrf4xx is None:
        return msg.pack(mav_)
    cls = type(msg)
    plan = _PACK_PLANS.get(cls)
    if plan is None:
        plan = _PACK_PLANS[cls] = _pack_plan(cls)
    values = []
    for name, n in plan:
        v = getattr(msg, name)
        if n:
            values.extend(v[:n])
        else:
            values.append(v)
    return _frame(cls, values, mav_)


def pack_fields(cls, values: Sequence, mav_: mavlink2.MAVLink) -> bytes:
    """The frame :func:`pack` gives of ``cls(...)`` whose fields, in wire order
    (``cls.ordered_fieldnames``, an array as a sequence, a string as bytes), are ``values``."""
    if mav_.signing.sign_outgoing or mcrf4xx is None:
        return cls(**dict(zip(cls.ordered_fieldnames, values, strict=True))).pack(mav_)
    flat = []
    for v, n in zip(values, cls.array_lengths, strict=True):
        if n and not isinstance(v, bytes):
            flat.extend(v[:n])
        else:
            flat.append(v)
    return _frame(cls, flat, mav_)


def _frame(cls, flat: list, mav_: mavlink2.MAVLink) -> bytes:
    """An unsigned MAVLink 2 frame of ``cls`` from its payload values (``cls.unpacker``'s
    order): the trailing zeros of the payload trimmed, the CRC with the type's extra byte."""
    payload = cls.unpacker.pack(*flat)
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:
        plen -= 1
    msgid = cls.id
    head = _HEADER_V2.pack(
        253, plen, 0, 0, mav_.seq, mav_.srcSystem, mav_.srcComponent, msgid & 0xFFFF, msgid >> 16
    )
    body = head + payload[:plen]
    crc = mcrf4xx(_CRC_EXTRA[cls], mcrf4xx(body[1:], 0xFFFF))
    return body + crc.to_bytes(2, "little")


#: each message type's CRC extra byte, as bytes
_CRC_EXTRA = {c: bytes((c.crc_extra,)) for c in mavlink2.mavlink_map.values()}
#: the lockstep clock marker's light record type (:func:`is_clock_marker`)
_LIGHT_MARKER = light_class(_NAMED_VALUE_INT)


@contextlib.contextmanager
def batched(links: Iterable[MavLink]) -> Iterator[None]:
    """Every frame sent on ``links`` inside the block leaves at its end, the frames of one
    link packed into one UDP datagram (several if they pass :data:`BATCH_BYTES`), in the order
    they were sent: one system call per link instead of one per message. Counters count
    messages as before; the simulated impairment still decides per message."""
    links = list(links)
    for lk in links:
        lk.begin_batch()
    try:
        yield
    finally:
        for lk in links:
            lk.end_batch()
