"""Running the HTTP service (``rgbdman serve``): uvicorn with limits on every connection.

The app (:mod:`rgbdman.deploy.service`) bounds what a request may hold; this module bounds what
a connection may cost. A connection is *waiting* from when it opens, or from its previous
answer, until a complete request head (request line and headers) has arrived; then it is *busy*
until its answer is sent.

* **headers in time**: a connection must deliver a complete request head within
  ``header_timeout_s`` of opening (or of the previous answer); a socket that sends nothing, or a
  byte every few seconds (slowloris), is closed. uvicorn's own keep-alive timer is reset by every
  byte received, so it does not do this;
* **waiting connections make room**: at most ``max_connections`` connections are open at once,
  and at most ``max_connections_per_client`` from one remote address; a new connection beyond
  either closes the longest *waiting* connection (of that address, or of all): first those that
  never sent a request, then kept-alive ones, none younger than ``EVICTION_GRACE_S`` (1 s: its
  head may be on its way). Idle and slow sockets therefore cannot hold the slots a client
  with a request needs, even when they come from the client's own address
  (:class:`ConnectionTable`);
* **requests in flight**: at most ``max_connections`` requests are served at once, and at most
  ``max_connections_per_client`` of one address; beyond, the request gets a JSON 503 with
  ``Retry-After: 1`` and ``Connection: close`` (uvicorn's own ``limit_concurrency`` counted
  idle connections too, so 70 idle sockets turned every request into a 503);
* **idle keep-alive** connections close after ``keep_alive_timeout_s``;
* **malformed framing** (what h11 refuses: bad request line, bad chunk sizes, headers over
  16 KiB, two different Content-Lengths) gets a 400 with the service's ``{"detail": ...}`` body,
  not uvicorn's plain text; Content-Length together with Transfer-Encoding is refused by the
  app (:class:`rgbdman.deploy.service.FramingCheck`);
* **log floods**: access-log lines of error answers (status >= 400) and h11's "Invalid HTTP
  request" warnings are written at most ``access_log_lines_per_s`` a second for each status,
  then one "suppressed K similar lines" line per second (:class:`LogFloodFilter`); 2xx lines are
  all written;
* **out of file descriptors**: the soft ``RLIMIT_NOFILE`` is raised to the hard one at start, and
  when ``accept()`` still fails asyncio's traceback per refused socket is replaced by one log
  line every 10 s saying what happened and what to change.
"""

from __future__ import annotations

import asyncio
import json
import logging
import resource
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rgbdman.errors import ConfigError

if TYPE_CHECKING:
    import uvicorn

#: the longest request head (request line and headers) a client may take, seconds
DEFAULT_HEADER_TIMEOUT_S = 10.0
DEFAULT_KEEP_ALIVE_TIMEOUT_S = 5.0
DEFAULT_MAX_CONNECTIONS = 64
#: without ``max_connections_per_client``, one remote address may hold this fraction of ``max_connections``
DEFAULT_CLIENT_SHARE = 0.25
#: access-log lines written per second for each error status; the rest are counted in one summary line
DEFAULT_LOG_LINES_PER_S = 5
#: a connection waiting for its request head is not closed to make room before it is this old, seconds
EVICTION_GRACE_S = 1.0
#: the service's answer to framing h11 refuses
MALFORMED_DETAIL = "request: malformed HTTP (request line, headers or chunked framing); nothing was read"

log = logging.getLogger("rgbdman.serve")


@dataclass(frozen=True)
class ServerLimits:
    """What one connection may cost (flags of ``rgbdman serve``; the module docstring says what each bounds).

    ``max_connections_per_client`` None means a quarter of ``max_connections`` (at least 1);
    :attr:`per_client` is the number in force. ``access_log_lines_per_s``: see :class:`LogFloodFilter`.
    """

    header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S
    keep_alive_timeout_s: float = DEFAULT_KEEP_ALIVE_TIMEOUT_S
    max_connections: int = DEFAULT_MAX_CONNECTIONS
    max_connections_per_client: int | None = None
    access_log_lines_per_s: int = DEFAULT_LOG_LINES_PER_S

    def __post_init__(self) -> None:
        if not (self.header_timeout_s > 0 and self.keep_alive_timeout_s > 0 and self.max_connections >= 1):
            raise ConfigError(
                f"header and keep-alive timeouts must be > 0 s and max_connections >= 1, got {self.header_timeout_s}, "
                f"{self.keep_alive_timeout_s}, {self.max_connections}"
            )
        per = self.max_connections_per_client
        if per is not None and not 1 <= per <= self.max_connections:
            raise ConfigError(
                f"--max-connections-per-client must be within 1..--max-connections ({self.max_connections}), got {per}"
            )
        if self.access_log_lines_per_s < 1:
            raise ConfigError(f"access_log_lines_per_s must be >= 1, got {self.access_log_lines_per_s}")

    @property
    def per_client(self) -> int:
        """The most connections (and requests in flight) one remote address may hold."""
        if self.max_connections_per_client is not None:
            return self.max_connections_per_client
        return max(1, int(self.max_connections * DEFAULT_CLIENT_SHARE))


class ConnectionTable:
    """The open connections of one server, by remote address: which to close to make room, what to admit.

    A connection is anything with ``address`` (the remote IP, ``""`` when unknown),
    ``waiting_since`` (monotonic seconds), ``served`` (it has had a request) and ``waiting()``
    (no request head pending an answer). The table keeps ``max_connections`` open and
    ``per_client`` of one address by choosing *waiting* connections to close
    (:meth:`opened`); requests in flight are counted by :meth:`admit` / :meth:`done`.

    Only a connection that has been waiting for ``grace_s`` or longer is closed: one that has
    just opened may be a client whose request head is on its way (it arrives in milliseconds),
    and it should get an answer (a 503 when over the limits), not a reset. So for a moment
    the counts may pass the limits by the connections opened within the last ``grace_s``; the
    next connection to open closes them as soon as they are old enough. Choosing is a scan of
    the connections concerned (a few hundred at most).
    """

    def __init__(self, limits: ServerLimits, *, grace_s: float = EVICTION_GRACE_S) -> None:
        self.max_connections = limits.max_connections
        self.per_client = limits.per_client
        self.grace_s = grace_s
        self._open: dict[Any, None] = {}
        self._by_address: dict[str, dict[Any, None]] = {}
        self.in_flight = 0
        self._in_flight_by_address: Counter[str] = Counter()
        #: connections closed to make room, since the start (for the log line and the tests)
        self.evicted = 0

    def __len__(self) -> int:
        return len(self._open)

    def opened(self, conn: Any) -> list[Any]:
        """Record a new connection; return the waiting connections to close so that it fits (they are dropped)."""
        self._open[conn] = None
        mine = self._by_address.setdefault(conn.address, {})
        mine[conn] = None
        victims = []
        for group, limit in ((mine, self.per_client), (self._open, self.max_connections)):
            if len(group) > limit:
                for victim in self._longest_waiting(group, len(group) - limit, conn.waiting_since - self.grace_s, conn):
                    self.closed(victim)
                    victims.append(victim)
        self.evicted += len(victims)
        return victims

    def closed(self, conn: Any) -> None:
        """Forget a connection (idempotent)."""
        self._open.pop(conn, None)
        mine = self._by_address.get(conn.address)
        if mine is not None:
            mine.pop(conn, None)
            if not mine:
                del self._by_address[conn.address]

    @staticmethod
    def _longest_waiting(conns: Iterable[Any], n: int, since: float, newcomer: Any) -> list[Any]:
        """Up to ``n`` connections waiting since ``since`` or before: those that never sent a request first, oldest
        first, then kept-alive ones, longest idle first."""
        waiting = [c for c in conns if c is not newcomer and c.waiting_since <= since and c.waiting()]
        return sorted(waiting, key=lambda c: (c.served, c.waiting_since))[:n]

    def admit(self, address: str) -> str | None:
        """Count a request in flight from ``address``; or, over a limit, the 503's detail (nothing counted)."""
        if self.in_flight >= self.max_connections:
            return (
                f"request: {self.in_flight} requests in flight, the most this service serves at once "
                "(--max-connections); retry later"
            )
        if self._in_flight_by_address[address] >= self.per_client:
            return (
                f"request: {self.per_client} requests in flight from this address, the most one client may have "
                "(--max-connections-per-client); retry later"
            )
        self.in_flight += 1
        self._in_flight_by_address[address] += 1
        return None

    def done(self, address: str) -> None:
        """A request counted by :meth:`admit` has been answered."""
        self.in_flight -= 1
        self._in_flight_by_address[address] -= 1
        if self._in_flight_by_address[address] <= 0:
            del self._in_flight_by_address[address]


async def _unavailable(send: Callable[[dict[str, Any]], Any], detail: str) -> None:
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
               (b"retry-after", b"1"), (b"connection", b"close")]  # fmt: skip
    await send({"type": "http.response.start", "status": 503, "headers": headers})
    await send({"type": "http.response.body", "body": body, "more_body": False})


def guarded_protocol(limits: ServerLimits, table: ConnectionTable | None = None) -> type[Any]:
    """uvicorn's h11 protocol with the limits of the module docstring; ``table`` is shared by its connections.

    One table per server (a new one when not given): its connections are what the limits count.
    """
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    conns = table if table is not None else ConnectionTable(limits)
    evictions = _EvictionLog(limits)

    class GuardedH11Protocol(H11Protocol):
        _head_timer: asyncio.TimerHandle | None = None
        _head_cycle: Any = None
        address = ""
        waiting_since = 0.0

        def __init__(self, *args: Any, **kwargs: Any) -> None:
            super().__init__(*args, **kwargs)
            self._app = self.app
            self.app = self._admit  # every request passes the in-flight limits first

        @property
        def served(self) -> bool:
            return self.cycle is not None

        def waiting(self) -> bool:
            """No request of this connection is being answered (it waits for a request head)."""
            return (self.cycle is None or self.cycle.response_complete) and not self.transport.is_closing()

        async def _admit(self, scope: Any, receive: Any, send: Any) -> None:
            refusal = conns.admit(self.address)
            if refusal is not None:
                await _unavailable(send, refusal)
                return
            try:
                await self._app(scope, receive, send)
            finally:
                conns.done(self.address)

        def _arm_head_timer(self) -> None:
            self._disarm_head_timer()
            self._head_cycle = self.cycle
            self._head_timer = self.loop.call_later(limits.header_timeout_s, self._head_timeout)

        def _disarm_head_timer(self) -> None:
            if self._head_timer is not None:
                self._head_timer.cancel()
                self._head_timer = None

        def _head_timeout(self) -> None:
            self._head_timer = None
            if self.cycle is self._head_cycle and not self.transport.is_closing():
                self.transport.close()  # no complete request head in time

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self.address = self.client[0] if self.client else ""
            self.waiting_since = time.monotonic()
            for victim in conns.opened(self):
                victim.transport.close()  # a waiting connection makes room for this one
                evictions.note()
            self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_head_timer()
            conns.closed(self)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._head_timer is not None and self.cycle is not self._head_cycle:
                self._disarm_head_timer()  # a request head arrived

        def on_response_complete(self) -> None:
            super().on_response_complete()  # may start a pipelined request's cycle
            if not self.transport.is_closing() and self.cycle.response_complete:
                self.waiting_since = time.monotonic()
                self._arm_head_timer()  # the next request's head, on a kept-alive connection

        def send_400_response(self, msg: str) -> None:
            body = json.dumps({"detail": MALFORMED_DETAIL}).encode()
            headers = [(b"content-type", b"application/json"), (b"connection", b"close")]
            for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body)):
                self.transport.write(self.conn.send(event))
            self.transport.write(self.conn.send(h11.EndOfMessage()))
            self.transport.close()

    return GuardedH11Protocol


class _EvictionLog:
    """One log line at most every ``every_s`` saying how many waiting connections were closed to make room."""

    def __init__(self, limits: ServerLimits, *, every_s: float = 10.0) -> None:
        self.limits, self.every_s = limits, every_s
        self.last = -float("inf")
        self.count = 0

    def note(self) -> None:
        self.count += 1
        now = time.monotonic()
        if now - self.last < self.every_s:
            return
        log.warning(
            "rgbdman serve: closed %d waiting connection(s) (no complete request head, or idle kept-alive) to make "
            "room for new ones (--max-connections %d, --max-connections-per-client %d)",
            self.count, self.limits.max_connections, self.limits.per_client,
        )  # fmt: skip
        self.last, self.count = now, 0


def _flood_key(record: logging.LogRecord) -> str | None:
    """What a log line repeats, when it is one a flood can repeat: an error status of the access log, or h11's 400."""
    args = record.args
    if record.name == "uvicorn.access" and isinstance(args, tuple) and len(args) == 5 and isinstance(args[4], int):
        return f"status {args[4]}" if args[4] >= 400 else None
    if record.name == "uvicorn.error" and record.msg == "Invalid HTTP request received.":
        return "malformed requests"
    return None


@dataclass
class _Window:
    start: float
    written: int = 0
    suppressed: int = 0


class LogFloodFilter(logging.Filter):
    """A logging filter: at most ``lines_per_s`` lines a second of each repeated kind, then a summary line.

    Put on the ``uvicorn.access`` and ``uvicorn.error`` loggers: lines of an error status
    (>= 400, each status counted apart) and h11's "Invalid HTTP request received." beyond
    ``lines_per_s`` in a one-second window are dropped and counted; when the window is over
    (at the next line of that kind, or from a timer on the running event loop) one line
    ``suppressed K similar lines (status 401) in the last 1.0 s ...`` goes to the
    ``rgbdman.serve`` logger. Every other line passes. ``clock`` is for the tests.
    """

    def __init__(self, lines_per_s: int = DEFAULT_LOG_LINES_PER_S, *, clock: Callable[[], float] = time.monotonic):
        super().__init__()
        self.lines_per_s = lines_per_s
        self.clock = clock
        self.windows: dict[str, _Window] = {}
        self._timer: asyncio.TimerHandle | None = None

    def filter(self, record: logging.LogRecord) -> bool:
        key = _flood_key(record)
        if key is None:
            return True
        now = self.clock()
        window = self._roll(key, now)
        if window.written < self.lines_per_s:
            window.written += 1
            return True
        window.suppressed += 1
        self._schedule_flush(window.start + 1.0 - now)
        return False

    def _roll(self, key: str, now: float) -> _Window:
        """The current window of ``key``; a window over is summarised and replaced."""
        window = self.windows.get(key)
        if window is not None and now - window.start >= 1.0:
            if window.suppressed:
                log.warning(
                    "rgbdman serve: suppressed %d similar lines (%s) in the last %.1f s; at most %d a second are "
                    "written", window.suppressed, key, now - window.start, self.lines_per_s,
                )  # fmt: skip
            window = None
        if window is None:
            window = self.windows[key] = _Window(now)
        return window

    def _schedule_flush(self, delay_s: float) -> None:
        if self._timer is not None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # not on an event loop: the summary comes with the next line of the kind
            return
        self._timer = loop.call_later(max(delay_s, 0.0) + 0.01, self.flush)

    def flush(self, *, force: bool = False) -> None:
        """Write the summary of every window that is over (all of them with ``force``)."""
        self._timer = None
        now = self.clock()
        for key, window in list(self.windows.items()):
            if window.suppressed and (force or now - window.start >= 1.0):
                self._roll(key, max(now, window.start + 1.0))
            elif window.suppressed:
                self._schedule_flush(window.start + 1.0 - now)


def raise_open_file_limit() -> tuple[int, int]:
    """Raise the soft ``RLIMIT_NOFILE`` to the hard limit; return the ``(soft, hard)`` now in force."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    if hard == resource.RLIM_INFINITY or soft < hard:
        target = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return soft, hard


class AcceptErrorHandler:
    """An asyncio exception handler: accept() failures (out of descriptors) as one line every ``every_s``."""

    def __init__(self, limits: ServerLimits, *, every_s: float = 10.0) -> None:
        self.limits = limits
        self.every_s = every_s
        self.last = -float("inf")
        self.suppressed = 0

    def __call__(self, loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        if "socket.accept() out of system resource" not in str(context.get("message", "")):
            loop.default_exception_handler(context)
            return
        now = time.monotonic()
        if now - self.last < self.every_s:
            self.suppressed += 1
            return
        soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
        exc = context.get("exception")
        why = getattr(exc, "strerror", None) or type(exc).__name__
        more = f" ({self.suppressed} more since the last line)" if self.suppressed else ""
        log.error(
            "rgbdman serve: cannot accept new connections (%s) with %d file descriptors allowed%s; they wait "
            "until others close. Raise `ulimit -n` or lower --max-connections (now %d).",
            why, soft, more, self.limits.max_connections,
        )  # fmt: skip
        self.last, self.suppressed = now, 0


def make_server(app: Any, *, host: str, port: int, limits: ServerLimits | None = None) -> uvicorn.Server:
    """A uvicorn server for ``app`` under ``limits`` (default: :class:`ServerLimits`' defaults); ``.run()`` serves.

    ``.run()`` blocks until interrupted (or ``should_exit`` is set, from another thread); while it
    runs, the event loop has :class:`AcceptErrorHandler` and the ``uvicorn.access`` /
    ``uvicorn.error`` loggers carry a :class:`LogFloodFilter`.
    """
    import uvicorn

    bounds = limits or ServerLimits()
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        http=guarded_protocol(bounds),
        timeout_keep_alive=max(1, round(bounds.keep_alive_timeout_s)),
        limit_concurrency=None,  # counted by the protocol: requests in flight, not idle sockets
        log_level="info",
    )

    class GuardedServer(uvicorn.Server):
        async def serve(self, sockets: Any = None) -> None:
            asyncio.get_running_loop().set_exception_handler(AcceptErrorHandler(bounds))
            flood = LogFloodFilter(bounds.access_log_lines_per_s)
            log.disabled = False  # a logging.config.fileConfig elsewhere in the process may have disabled it
            loggers = [logging.getLogger(name) for name in ("uvicorn.access", "uvicorn.error")]
            for logger in loggers:
                logger.addFilter(flood)
            try:
                await super().serve(sockets)
            finally:
                for logger in loggers:
                    logger.removeFilter(flood)
                flood.flush(force=True)

    return GuardedServer(config)


def run_server(app: Any, *, host: str, port: int, limits: ServerLimits | None = None) -> None:
    """Serve ``app`` (:func:`make_server`) until interrupted, the open-file limit raised first."""
    raise_open_file_limit()
    make_server(app, host=host, port=port, limits=limits).run()
