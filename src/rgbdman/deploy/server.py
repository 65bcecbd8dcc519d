"""Running the HTTP service (``rgbdman serve``): uvicorn with limits on every connection.

The app (:mod:`rgbdman.deploy.service`) bounds what a request may hold; this module bounds what
a connection may cost:

* **headers in time**: a connection must deliver a complete request head within
  ``header_timeout_s`` of opening (or of the previous answer); a socket that sends nothing, or a
  byte every few seconds (slowloris), is closed. uvicorn's own keep-alive timer is reset by every
  byte received, so it does not do this;
* **idle keep-alive** connections close after ``keep_alive_timeout_s``;
* **at most ``max_connections``** connections are served at once; beyond, a request gets 503;
* **malformed framing** (what h11 refuses: bad request line, bad chunk sizes, headers over
  16 KiB, two different Content-Lengths) gets a 400 with the service's ``{"detail": ...}`` body,
  not uvicorn's plain text; Content-Length together with Transfer-Encoding is refused by the
  app (:class:`rgbdman.deploy.service.FramingCheck`);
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
from dataclasses import dataclass
from typing import Any

from rgbdman.errors import ConfigError

#: the longest request head (request line and headers) a client may take, seconds
DEFAULT_HEADER_TIMEOUT_S = 10.0
DEFAULT_KEEP_ALIVE_TIMEOUT_S = 5.0
DEFAULT_MAX_CONNECTIONS = 64
#: the service's answer to framing h11 refuses
MALFORMED_DETAIL = "request: malformed HTTP (request line, headers or chunked framing); nothing was read"

log = logging.getLogger("rgbdman.serve")


@dataclass(frozen=True)
class ServerLimits:
    """What one connection may cost (flags of ``rgbdman serve``)."""

    header_timeout_s: float = DEFAULT_HEADER_TIMEOUT_S
    keep_alive_timeout_s: float = DEFAULT_KEEP_ALIVE_TIMEOUT_S
    max_connections: int = DEFAULT_MAX_CONNECTIONS

    def __post_init__(self) -> None:
        if not (self.header_timeout_s > 0 and self.keep_alive_timeout_s > 0 and self.max_connections >= 1):
            raise ConfigError(
                f"header and keep-alive timeouts must be > 0 s and max_connections >= 1, got {self.header_timeout_s}, "
                f"{self.keep_alive_timeout_s}, {self.max_connections}"
            )


def guarded_protocol(limits: ServerLimits) -> type[Any]:
    """uvicorn's h11 protocol with the request-head deadline and the JSON 400 (see the module docstring)."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        _head_timer: asyncio.TimerHandle | None = None
        _head_cycle: Any = None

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
            self._arm_head_timer()

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_head_timer()
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            if self._head_timer is not None and self.cycle is not self._head_cycle:
                self._disarm_head_timer()  # a request head arrived

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_head_timer()  # the next request's head, on a kept-alive connection

        def send_400_response(self, msg: str) -> None:
            body = json.dumps({"detail": MALFORMED_DETAIL}).encode()
            headers = [(b"content-type", b"application/json"), (b"connection", b"close")]
            for event in (h11.Response(status_code=400, headers=headers, reason=b"Bad Request"), h11.Data(data=body)):
                self.transport.write(self.conn.send(event))
            self.transport.write(self.conn.send(h11.EndOfMessage()))
            self.transport.close()

    return GuardedH11Protocol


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


def run_server(app: Any, *, host: str, port: int, limits: ServerLimits | None = None) -> None:
    """Serve ``app`` with uvicorn under ``limits`` (default: :class:`ServerLimits`' defaults) until interrupted."""
    import uvicorn

    limits = limits or ServerLimits()
    raise_open_file_limit()
    config = uvicorn.Config(
        app,
        host=host,
        port=port,
        http=guarded_protocol(limits),
        timeout_keep_alive=max(1, round(limits.keep_alive_timeout_s)),
        limit_concurrency=limits.max_connections,
        log_level="info",
    )
    server = uvicorn.Server(config)

    async def main() -> None:
        asyncio.get_running_loop().set_exception_handler(AcceptErrorHandler(limits))
        await server.serve()

    asyncio.run(main())
