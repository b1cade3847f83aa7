"""A Foxglove WebSocket protocol client for the tests, written from the public protocol
(foxglove/ws-protocol): the text messages ``serverInfo`` / ``advertise`` / ``unadvertise``
from the server, ``subscribe`` from the client, and binary ``Message Data`` frames (opcode 1,
subscription id u32 LE, log time u64 LE [ns], payload). The WebSocket transport is the
``websockets`` library's; the subprotocol is the SDK's (:data:`SUBPROTOCOL`).

Payloads are decoded against the schema the server advertised: ``protobuf`` from the
FileDescriptorSet (mcap-protobuf-support builds the message class), ``json`` as JSON.
"""

from __future__ import annotations

import base64
import json
import struct
import time
from dataclasses import dataclass

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 1


@dataclass
class Received:
    topic: str
    log_time_ns: int
    schema_name: str
    message: object


class FoxgloveClient:
    """One viewer: connect, read the advertised channels, subscribe, read decoded messages."""

    def __init__(self, url: str, timeout_s: float = 10.0) -> None:
        from websockets.sync.client import connect

        # no keepalive pings: a test's stalled viewer reads nothing, its pings included
        self._conn = connect(
            url,
            subprotocols=[SUBPROTOCOL],
            open_timeout=timeout_s,
            max_size=None,
            ping_interval=None,
        )
        self.ws = self._conn.__enter__()
        self.subprotocol = self.ws.subprotocol
        self.server_info: dict | None = None
        #: topic -> the channel as advertised (id, encoding, schemaName, schema, schemaEncoding)
        self.channels: dict[str, dict] = {}
        self._subs: dict[int, dict] = {}
        self._decoders: dict[int, object] = {}
        self._next_sub = 1
        self.pending: list[Received] = []

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def _take(self, frame) -> None:
        if isinstance(frame, str):
            msg = json.loads(frame)
            op = msg.get("op")
            if op == "serverInfo":
                self.server_info = msg
            elif op == "advertise":
                for ch in msg["channels"]:
                    self.channels[ch["topic"]] = ch
            elif op == "unadvertise":
                gone = set(msg["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
            return
        if frame[0] != OP_MESSAGE_DATA:
            return
        sub, log_time = struct.unpack_from("<IQ", frame, 1)
        ch = self._subs.get(sub)
        if ch is None:
            return
        payload = frame[13:]
        self.pending.append(
            Received(ch["topic"], log_time, ch["schemaName"], self._decode(sub, ch, payload))
        )

    def _decode(self, sub: int, ch: dict, payload: bytes):
        if ch["encoding"] == "json":
            return json.loads(payload)
        if ch["encoding"] != "protobuf":
            raise AssertionError(f"{ch['topic']}: unexpected encoding {ch['encoding']}")
        dec = self._decoders.get(sub)
        if dec is None:
            from mcap.records import Schema
            from mcap_protobuf.decoder import DecoderFactory

            data = base64.b64decode(ch["schema"])
            schema = Schema(id=1, name=ch["schemaName"], encoding="protobuf", data=data)
            dec = self._decoders[sub] = DecoderFactory().decoder_for("protobuf", schema)
        return dec(payload)

    def pump(self, timeout_s: float) -> None:
        """Read what arrives within ``timeout_s``."""
        from websockets.exceptions import ConnectionClosed

        try:
            self._take(self.ws.recv(timeout=timeout_s))
        except TimeoutError:
            return
        except ConnectionClosed:
            raise
        while True:
            try:
                self._take(self.ws.recv(timeout=0))
            except TimeoutError:
                return

    def wait_channels(self, topics, deadline_s: float) -> dict[str, dict]:
        end = time.monotonic() + deadline_s
        while not set(topics) <= set(self.channels):
            left = end - time.monotonic()
            assert left > 0, f"channels {sorted(set(topics) - set(self.channels))} not advertised"
            self.pump(min(left, 0.5))
        return {t: self.channels[t] for t in topics}

    def subscribe(self, topics) -> None:
        subs = []
        for t in topics:
            ch = self.channels[t]
            self._subs[self._next_sub] = ch
            subs.append({"id": self._next_sub, "channelId": ch["id"]})
            self._next_sub += 1
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def wait_for(self, pred, deadline_s: float) -> Received:
        """The first message received (from now on, or pending) for which ``pred`` holds."""
        end = time.monotonic() + deadline_s
        while True:
            for k, r in enumerate(self.pending):
                if pred(r):
                    del self.pending[: k + 1]
                    return r
            self.pending.clear()
            left = end - time.monotonic()
            assert left > 0, "no such message before the deadline"
            self.pump(min(left, 0.5))
