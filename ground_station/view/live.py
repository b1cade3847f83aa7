"""The live view: a Foxglove WebSocket server (the Foxglove SDK's) that serves a run's topics as
they are written (``tiltswarm up --foxglove``, ``tiltswarm gs --foxglove``) or as they were
recorded (``tiltswarm replay``).

Consumes: messages as encoded for the log (``write_bytes(topic, spec, time_ns, data)``: the
``mirror`` of :class:`tiltswarm.flightlog.FlightLogWriter`), or channels described by their
schema records (:meth:`LiveServer.channel`, for a replay).
Publishes: every topic on one server bound to 127.0.0.1, with the schema it has in the log
(JSON channels and Foxglove's well-known protobuf ones alike), each message at its log time.

A viewer never slows the mission: :meth:`LiveServer.write_bytes` hands the bytes to the SDK,
which queues at most :data:`BACKLOG` messages for each client and drops the oldest when a
client cannot keep up (late, stalled, gone); nothing here waits for a client.
"""

from __future__ import annotations

import contextlib
import errno
import socket

from tiltswarm.flightlog import encode, topic_schema

#: Foxglove's default WebSocket port (what the app offers first).
DEFAULT_PORT = 8765
#: Messages queued per client before the SDK drops the oldest.
BACKLOG = 2048
HOST = "127.0.0.1"


class LiveError(ValueError):
    """The live server cannot start (the port is taken, ...)."""


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind((HOST, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                return False
            raise
    return True


class _Listener:
    """Counts the viewers' subscriptions (a replay waits for the first)."""

    def __init__(self) -> None:
        self.subscriptions = 0

    def on_subscribe(self, client, channel) -> None:
        self.subscriptions += 1

    def on_unsubscribe(self, client, channel) -> None:
        self.subscriptions = max(0, self.subscriptions - 1)


class LiveServer:
    """A Foxglove WebSocket server on ``127.0.0.1:port`` (0: a free port, :attr:`port` says
    which). ``name``: what the viewer shows as the data source."""

    def __init__(self, port: int = DEFAULT_PORT, name: str = "tiltswarm") -> None:
        import foxglove

        if not 0 <= port <= 65535:
            raise LiveError(f"--foxglove {port}: not a TCP port (0..65535; 0 picks a free one)")
        if port and not _port_free(port):
            raise LiveError(
                f"--foxglove {port}: port {port} on {HOST} is in use "
                "(another viewer server? --foxglove 0 picks a free port)"
            )
        self._ctx = foxglove.Context()
        self._listener = _Listener()
        try:
            self._server = foxglove.start_server(
                name=name,
                host=HOST,
                port=port,
                context=self._ctx,
                server_listener=self._listener,
                message_backlog_size=BACKLOG,
            )
        except RuntimeError as exc:  # the SDK's FoxgloveError: bind failed
            raise LiveError(f"--foxglove {port}: {exc}") from None
        self.port: int = self._server.port
        self._channels: dict[str, object] = {}
        self.messages = 0

    @property
    def subscribed(self) -> bool:
        """A viewer is subscribed to a channel now."""
        return self._listener.subscriptions > 0

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    @property
    def hint(self) -> str:
        """Where a viewer connects, and how."""
        return f"{self.url} (Foxglove: Open connection -> Foxglove WebSocket)"

    @property
    def app_url(self) -> str:
        """The Foxglove app's link that opens this server."""
        return self._server.app_url() or ""

    def channel(
        self,
        topic: str,
        schema_name: str,
        schema_encoding: str,
        schema_data: bytes,
        message_encoding: str,
    ):
        """The server's channel for ``topic`` (made on first use) with this schema."""
        ch = self._channels.get(topic)
        if ch is None:
            import foxglove

            schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_data)
            ch = self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding=message_encoding, context=self._ctx
            )
        return ch

    def write_bytes(self, topic: str, spec, time_ns: int, data: bytes) -> None:
        """One message of ``topic`` (a :mod:`tiltswarm.flightlog` topic spec) as encoded."""
        ch = self._channels.get(topic) or self.channel(topic, *topic_schema(spec))
        ch.log(data, log_time=time_ns)
        self.messages += 1

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self._server.stop()


class LiveLog:
    """A writer with no file: the topics go to the live server only (``tiltswarm gs
    --foxglove`` without ``--log``); the interface of :class:`FlightLogWriter` it is used by."""

    def __init__(self, live: LiveServer, topics: dict) -> None:
        self.live, self._topics = live, topics

    def write(self, topic: str, time_ns: int, record) -> None:
        self.live.write_bytes(topic, self._topics[topic], time_ns, encode(record))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        pass
