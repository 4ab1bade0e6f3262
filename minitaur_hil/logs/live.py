"""The live view: the episode logs' channels, as the robot runs, on a Foxglove WebSocket server.

Foxglove's "Open connection" (``ws://HOST:PORT``) then shows what an episode's MCAP shows afterwards: the same
topics, schemas and messages (``logs.channels``), so a layout made for the logs works live too. The server is
the Foxglove SDK's own (``foxglove-sdk``, the ``live`` extra).

The control loop must never wait on a viewer. It hands each step's record to :meth:`LiveView.__call__`, which
only puts it in a bounded queue (a full queue drops the record and counts it); a thread of its own encodes the
messages and gives them to the server, and only while a client is subscribed to a channel
(``Channel.has_sinks``), so an idle live view costs the loop one queue put per step.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from typing import Any, Protocol, Self

from minitaur_hil.logs import channels
from minitaur_hil.logs.codec import encode_message


class StepRecord(Protocol):
    """What the view needs of a step (``control.records.StepRecord`` is one): its messages by topic."""

    def to_messages(self) -> dict[str, dict[str, Any]]: ...


log = logging.getLogger(__name__)

__all__ = ["DEFAULT_PORT", "LiveView", "LiveViewError", "parse_address"]

DEFAULT_PORT = 8765  # Foxglove's own default
#: Records waiting for the encoder thread; past it the loop's record is dropped (counted), never waited for.
QUEUE_SIZE = 256


class LiveViewError(Exception):
    """A live view that cannot start: a bad address, a port in use, the SDK not installed."""


def parse_address(text: str) -> tuple[str, int]:
    """``PORT`` (on 127.0.0.1) or ``HOST:PORT`` (``0.0.0.0:8765`` for every interface); port 0 picks a free one.

    :raises LiveViewError: for anything else.
    """
    host, _, port = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise LiveViewError(
            f"--foxglove {text!r}: expected PORT or HOST:PORT, e.g. 8765 or 0.0.0.0:8765"
        ) from None
    if not 0 <= number <= 65535:
        raise LiveViewError(f"--foxglove {text!r}: port {number} outside 0..65535")
    return host, number


class LiveView:
    """A Foxglove WebSocket server with the logs' channels; call it with each :class:`StepRecord` (the loop's
    sink). Close it (or use it as a context manager) to stop the server; closing twice is harmless."""

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, name: str = "minitaur-hil") -> None:
        try:
            import foxglove
            from foxglove.websocket import ServerListener
        except ImportError:
            raise LiveViewError(
                "--foxglove needs the Foxglove SDK: pip install 'minitaur-hil[live]' (or foxglove-sdk)"
            ) from None
        self._context = foxglove.Context()
        self._subscribers = _subscriber_counter(ServerListener)
        try:
            self._server = foxglove.start_server(
                name=name, host=host, port=port, context=self._context, server_listener=self._subscribers
            )
        except RuntimeError as exc:  # the SDK's FoxgloveError: a port in use, a host that does not resolve
            raise LiveViewError(f"--foxglove {host}:{port}: cannot serve there: {exc}") from None
        self.host, self.port = host, int(self._server.port)
        self._channels = {
            spec.topic: foxglove.Channel(
                spec.topic,
                schema=foxglove.Schema(
                    name=spec.schema_name, encoding=channels.SCHEMA_ENCODING, data=spec.schema_bytes()
                ),
                message_encoding=channels.MESSAGE_ENCODING,
                context=self._context,
            )
            for spec in channels.CHANNELS.values()
        }
        self._queue: queue.Queue[StepRecord | dict[str, dict[str, Any]] | None] = queue.Queue(
            maxsize=QUEUE_SIZE
        )
        #: Records the loop handed over while the queue was full (a viewer or this thread fell behind).
        self.drops = 0
        #: Messages given to the server for a subscribed client.
        self.sent = 0
        self._closed = False
        self._thread = threading.Thread(target=self._pump, name="foxglove-live", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def clients(self) -> int:
        """Clients subscribed to at least one channel."""
        return int(self._subscribers.count)

    def __call__(self, record: StepRecord) -> None:
        """The control loop's side: never blocks."""
        try:
            self._queue.put_nowait(record)
        except queue.Full:
            self.drops += 1

    def publish(self, messages: dict[str, dict[str, Any]]) -> None:
        """Messages by topic that are not a loop's step (the separate emulator's own pose); never blocks."""
        try:
            self._queue.put_nowait(messages)
        except queue.Full:
            self.drops += 1

    def _pump(self) -> None:
        while True:
            record = self._queue.get()
            if record is None:
                return
            try:
                self._publish(record)
            except Exception as exc:  # noqa: BLE001 - a bad record must not end the live view
                log.warning("live view: a step was not published: %s", exc)

    def _publish(self, item: StepRecord | dict[str, dict[str, Any]]) -> None:
        t_ns = time.time_ns()  # the time it is shown, as a live client expects; the step's own is inside
        messages = item if isinstance(item, dict) else item.to_messages()
        for topic, message in messages.items():
            channel = self._channels.get(topic)
            if channel is None or not channel.has_sinks():
                continue
            channel.log(encode_message(message, t_ns), log_time=t_ns)  # the MCAP logs' own encoding
            self.sent += 1

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        try:
            self._queue.put(None, timeout=1.0)
        except queue.Full:
            pass
        self._thread.join(2.0)
        for channel in self._channels.values():
            channel.close()
        self._server.stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _Counter:
    """Counts the clients subscribed to something (for the status line and the benchmark)."""

    def __init__(self) -> None:
        self._by_client: dict[int, int] = {}
        self._lock = threading.Lock()

    @property
    def count(self) -> int:
        with self._lock:
            return sum(1 for n in self._by_client.values() if n > 0)

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._by_client[client.id] = self._by_client.get(client.id, 0) + 1

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._by_client[client.id] = max(0, self._by_client.get(client.id, 0) - 1)


def _subscriber_counter(listener_base: type) -> Any:
    """A :class:`_Counter` that is also the SDK's ``ServerListener`` (imported only with the live view)."""
    listener = type("SubscriberCounter", (_Counter, listener_base), {})
    return listener()
