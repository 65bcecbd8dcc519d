"""The service under idle sockets, log floods and wrong tokens (issue 37, item 5): ``rgbdman.deploy.server``.

The server is the one ``rgbdman serve`` runs (:func:`rgbdman.deploy.server.make_server`), on a
free loopback port in a thread; the predictor is a stub that finds one part at a known box
(no model), so what is measured is the connection handling. All traffic is to 127.0.0.1,
every loop is bounded in count and in time.
"""

from __future__ import annotations

import io
import logging
import os
import select
import socket
import threading
import time
from collections import Counter
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from rgbdman import cli
from rgbdman.capture import Calibration
from rgbdman.deploy.predictor import Predictor
from rgbdman.deploy.server import ConnectionTable, LogFloodFilter, ServerLimits, make_server
from rgbdman.deploy.service import MAX_DETAIL_CHARS, TokenBackoff, TokenFailures, create_app
from rgbdman.depth_encoding import DepthEncoding
from rgbdman.errors import ConfigError
from rgbdman.projection import Camera

TOKEN = "hardening-token-0123456789abcdef"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
WRONG = {"Authorization": "Bearer not-the-token-at-all"}


def stub_predictor(inference_s: float = 0.0) -> Predictor:
    """A Predictor on a 64x48 pinhole camera whose detector finds one part at [10, 10, 30, 30] after ``inference_s``."""
    cam = Camera("pinhole", 64, 48, np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]]))

    def backend(image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        time.sleep(inference_s)
        return np.array([[10, 10, 30, 30]], np.float32), np.array([1]), np.array([0.9], np.float32)

    return Predictor(backend, "rgbd", ["part"], Calibration(cam, np.eye(4)), DepthEncoding.from_range_m(0.3, 1.5))


def frame_files() -> dict[str, tuple[str, bytes, str]]:
    png = cv2.imencode(".png", np.full((48, 64, 3), 120, np.uint8))[1].tobytes()
    buf = io.BytesIO()
    np.save(buf, np.array([[0.0, 0.0, 0.8], [0.01, 0.01, 0.8]], np.float32))
    return {"image": ("f.png", png, "image/png"), "cloud": ("f.npy", buf.getvalue(), "application/octet-stream")}


@contextmanager
def serving(app, limits: ServerLimits | None = None) -> Iterator[tuple[str, int]]:
    """``app`` under :func:`make_server` on a free loopback port, in a thread; yields ``(host, port)``."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    server = make_server(app, host="127.0.0.1", port=port, limits=limits)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    try:
        yield "127.0.0.1", port
    finally:
        server.should_exit = True
        thread.join(timeout=15)
        assert not thread.is_alive(), "the server did not stop"


# ---------------------------------------------------------------- which connection makes room
@dataclass(eq=False)
class FakeConn:
    address: str
    waiting_since: float
    served: bool = False
    busy: bool = False

    def waiting(self) -> bool:
        return not self.busy


def test_a_new_connection_closes_the_oldest_waiting_one_of_its_address_then_of_all() -> None:
    table = ConnectionTable(ServerLimits(max_connections=5, max_connections_per_client=3))
    a_busy = FakeConn("a", 0.0, served=True, busy=True)
    a_kept = FakeConn("a", 1.0, served=True)  # kept alive after an answer: closed after those that never asked
    a_fresh = FakeConn("a", 2.0)
    for conn in (a_busy, a_kept, a_fresh):
        assert table.opened(conn) == []
    a_new = FakeConn("a", 3.0)
    assert table.opened(a_new) == [a_fresh]  # a's 4th: a's oldest that never sent a request
    a_newer = FakeConn("a", 4.0)
    assert table.opened(a_newer) == [a_new]
    b1, b2 = FakeConn("b", 5.0), FakeConn("b", 6.0)
    assert table.opened(b1) == [] and table.opened(b2) == [] and len(table) == 5
    a_newest = FakeConn("a", 7.0)
    assert table.opened(a_newest) == [a_newer]  # a's 4th again; 5 open in all, so nothing else
    c = FakeConn("c", 8.0)
    assert table.opened(c) == [b1]  # the 6th of all: the oldest that never sent a request, whoever's, not a_kept
    d, e, f1, f2 = FakeConn("d", 9.0), FakeConn("e", 10.0), FakeConn("f", 11.0), FakeConn("f", 12.0)
    assert table.opened(d) == [b2]
    assert table.opened(e) == [a_newest]
    assert table.opened(f1) == [c]
    assert table.opened(f2) == [d]
    assert table.evicted == 8 and len(table) == 5  # a_busy, a_kept, e, f1, f2
    # only busy connections to choose from: nothing is closed, the newcomer waits (its request would get 503)
    for conn in (a_kept, e, f1, f2):
        conn.busy = True
    g = FakeConn("g", 13.0)
    assert table.opened(g) == [] and len(table) == 6
    table.closed(g)
    table.closed(g)  # idempotent
    assert len(table) == 5


def test_a_connection_just_opened_is_not_closed_to_make_room() -> None:
    """Its request head may be on its way: it gets an answer (503 over the limits), not a reset."""
    table = ConnectionTable(ServerLimits(max_connections=10, max_connections_per_client=2), grace_s=1.0)
    young = [FakeConn("a", 0.1 * i) for i in range(5)]
    for conn in young:
        assert table.opened(conn) == []  # 5 of a, over its 2 for a moment: none is 1 s old yet
    assert table.opened(FakeConn("a", 1.35)) == young[:4]  # back to 2: all those 1 s old, the oldest first
    assert len(table) == 2


def test_requests_in_flight_are_limited_per_address_and_in_all() -> None:
    table = ConnectionTable(ServerLimits(max_connections=3, max_connections_per_client=2))
    assert table.admit("a") is None and table.admit("a") is None
    refusal = table.admit("a")
    assert refusal is not None and "2 requests in flight from this address" in refusal
    assert "--max-connections-per-client" in refusal
    assert table.admit("b") is None
    refusal = table.admit("c")
    assert refusal is not None and "3 requests in flight" in refusal and "(--max-connections)" in refusal
    table.done("a")
    assert table.admit("c") is None and table.in_flight == 3


def test_server_limits_per_client_default_and_bounds() -> None:
    assert ServerLimits().per_client == 16 and ServerLimits(max_connections=3).per_client == 1
    assert ServerLimits(max_connections=10, max_connections_per_client=10).per_client == 10
    for bad in (0, 65):
        with pytest.raises(ConfigError, match=r"--max-connections-per-client must be within 1\.\.--max-connections"):
            ServerLimits(max_connections_per_client=bad)


# ---------------------------------------------------------------- idle sockets
HEAD = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nUser-Agent: slow\r\nX-Slow: " + b"a" * 4000


@dataclass
class SlowLoris:
    """``n`` sockets to ``port`` kept open: half send nothing, half one byte of an endless head every ``period_s``.

    A socket the server closes is counted and replaced at the next round. Runs until ``stop``
    is set or ``max_s`` has passed.
    """

    port: int
    n: int
    period_s: float = 0.25
    max_s: float = 30.0
    closed_by_server: int = 0
    stop: threading.Event = field(default_factory=threading.Event)
    socks: list[list[Any]] = field(default_factory=list)  # [socket, sends something, bytes sent]

    def fill(self) -> None:
        while len(self.socks) < self.n and not self.stop.is_set():
            s = socket.create_connection(("127.0.0.1", self.port), timeout=2)
            s.setblocking(False)
            self.socks.append([s, len(self.socks) % 2 == 1, 0])

    def run(self) -> None:
        end = time.monotonic() + self.max_s
        while not self.stop.is_set() and time.monotonic() < end:
            readable, _, _ = select.select([entry[0] for entry in self.socks], [], [], 0)
            keep = []
            for entry in self.socks:
                s, talks, sent = entry
                alive = True
                try:
                    if s in readable:
                        alive = s.recv(4096) != b""  # the server answers nothing to a head it has not got: EOF
                    elif talks and sent < len(HEAD):
                        entry[2] += s.send(HEAD[sent : sent + 1])
                except OSError:
                    alive = False
                if alive:
                    keep.append(entry)
                else:
                    self.closed_by_server += 1
                    s.close()
            self.socks = keep
            try:
                self.fill()
            except OSError:
                pass
            self.stop.wait(self.period_s)
        for entry in self.socks:
            entry[0].close()


def _measure(port: int, window_s: float) -> tuple[Counter[str], Counter[str], Counter[str]]:
    """Outcomes of /detect over ``window_s`` from a kept-alive client and a connection-per-request client, and of
    /health polled every 0.2 s on a new connection each time."""
    url = f"http://127.0.0.1:{port}"
    files = frame_files()
    kept, fresh, health = Counter[str](), Counter[str](), Counter[str]()
    end = time.monotonic() + window_s

    def outcome(fn) -> str:
        try:
            return str(fn().status_code)
        except httpx.HTTPError as e:
            return type(e).__name__

    def kept_client() -> None:
        with httpx.Client(timeout=10) as client:
            while time.monotonic() < end:
                kept[outcome(lambda: client.post(f"{url}/detect", files=files))] += 1

    def fresh_client() -> None:
        with httpx.Client(timeout=10, limits=httpx.Limits(max_keepalive_connections=0)) as client:
            while time.monotonic() < end:
                fresh[outcome(lambda: client.post(f"{url}/detect", files=files))] += 1

    def health_poller() -> None:
        with httpx.Client(timeout=10, limits=httpx.Limits(max_keepalive_connections=0)) as client:
            while time.monotonic() < end:
                health[outcome(lambda: client.get(f"{url}/health"))] += 1
                time.sleep(0.2)

    with ThreadPoolExecutor(3) as pool:
        for f in [pool.submit(kept_client), pool.submit(fresh_client), pool.submit(health_poller)]:
            f.result()
    return kept, fresh, health


#: the measuring window; the issue's 20 s check: ``RGBDMAN_SLOWLORIS_WINDOW_S=20 pytest -k seventy -s``
WINDOW_S = float(os.environ.get("RGBDMAN_SLOWLORIS_WINDOW_S", "8"))


def test_seventy_idle_sockets_do_not_lock_valid_clients_out() -> None:
    """70 idle / slowloris sockets from 127.0.0.1 (the valid clients' own address), limit 64 (the defaults).

    Before (uvicorn's ``limit_concurrency`` counting idle sockets), valid clients got 44 x 200 and
    12 031 x 503 in 20 s and /health failed 30 of 40 times. Window: ``WINDOW_S``, /detect ratio per client.
    """
    limits = ServerLimits()  # 64 connections, 16 per address, the 10 s head deadline
    app = create_app(stub_predictor(inference_s=0.005), model_name="stub", max_request_bytes=1 << 20)
    with serving(app, limits) as (_, port):
        loris = SlowLoris(port, n=70)
        loris.fill()
        attacker = threading.Thread(target=loris.run, daemon=True)
        attacker.start()
        try:
            time.sleep(0.5)
            kept, fresh, health = _measure(port, WINDOW_S)
        finally:
            loris.stop.set()
            attacker.join(timeout=10)
    assert not attacker.is_alive()
    # the sockets were there: beyond 16 of one address, each new one closed an older idle one
    assert loris.closed_by_server >= 70 - limits.per_client, loris.closed_by_server
    seen = f"kept-alive {dict(kept)}, new connection each {dict(fresh)}, /health {dict(health)}"
    for counts in (kept, fresh):
        total = sum(counts.values())
        assert total >= 10 and counts["200"] / total >= 0.9, seen
    assert set(health) == {"200"} and health["200"] >= 10, seen
    print(seen, f"{loris.closed_by_server} idle sockets closed by the server")


def test_requests_beyond_the_per_client_limit_get_a_json_503() -> None:
    """4 requests at once from one address with 2 allowed in flight: 2 served, 2 refused with Retry-After."""
    limits = ServerLimits(max_connections=8, max_connections_per_client=2)
    app = create_app(stub_predictor(inference_s=1.0), model_name="stub", max_request_bytes=1 << 20)
    files = frame_files()
    with serving(app, limits) as (_, port):
        barrier = threading.Barrier(4, timeout=10)

        def post(_: int) -> httpx.Response:
            with httpx.Client(timeout=20) as client:  # made before the barrier: it takes a while on a busy machine
                barrier.wait()
                return client.post(f"http://127.0.0.1:{port}/detect", files=files)

        with ThreadPoolExecutor(4) as pool:
            answers = list(pool.map(post, range(4)))
        assert httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).status_code == 200
    assert sorted(r.status_code for r in answers) == [200, 200, 503, 503]
    for r in answers:
        if r.status_code == 503:
            assert r.headers["retry-after"] == "1" and r.headers["connection"] == "close"
            assert r.json() == {
                "detail": "request: 2 requests in flight from this address, the most one client may have "
                "(--max-connections-per-client); retry later"
            }


# ---------------------------------------------------------------- log floods
def _record(status: int) -> logging.LogRecord:
    args = ("127.0.0.1:5000", "POST", "/detect", "1.1", status)
    return logging.LogRecord("uvicorn.access", logging.INFO, __file__, 1, '%s - "%s %s HTTP/%s" %d', args, None)


def test_flood_filter_writes_five_lines_a_second_per_status_then_a_summary(caplog) -> None:
    now = [0.0]
    flood = LogFloodFilter(5, clock=lambda: now[0])
    with caplog.at_level(logging.WARNING, logger="rgbdman.serve"):
        passed = []
        for i in range(100):
            now[0] = i * 0.005  # 100 lines of 401 in 0.5 s
            passed.append(flood.filter(_record(401)))
        assert all(flood.filter(_record(200)) for _ in range(50))  # every 2xx is written
        assert flood.filter(_record(503)) and caplog.records == []
        now[0] = 1.2
        assert flood.filter(_record(401))  # a new window: the summary of the last one first
        flood.flush(force=True)
    assert passed == [True] * 5 + [False] * 95
    summaries = [r.getMessage() for r in caplog.records]
    assert summaries == ["rgbdman serve: suppressed 95 similar lines (status 401) in the last 1.2 s; at most 5 a "
                         "second are written"]  # fmt: skip
    assert flood.filter(logging.LogRecord("uvicorn.error", logging.INFO, __file__, 1, "Started", (), None))


class _Lines(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_burst_of_wrong_tokens_is_answered_but_logged_in_a_few_lines() -> None:
    """600 requests with a wrong token in ~1-3 s: every one answered (401, then 429), the access log keeps
    <= 5 lines a second per status and the summaries account for every other one."""
    app = create_app(stub_predictor(), model_name="stub", max_request_bytes=1 << 20, token=TOKEN)
    access, ours = _Lines(), _Lines()
    n = 600
    with serving(app) as (_, port):
        logging.getLogger("uvicorn.access").addHandler(access)  # after make_server's logging setup
        logging.getLogger("rgbdman.serve").addHandler(ours)
        logging.getLogger("rgbdman.serve").setLevel(logging.WARNING)  # whatever level the root logger was left at
        try:
            t = time.monotonic()

            def burst(k: int) -> Counter[int]:
                seen = Counter[int]()
                with httpx.Client(timeout=10) as client:
                    for _ in range(n // 4):
                        seen[client.get(f"http://127.0.0.1:{port}/openapi.json", headers=WRONG).status_code] += 1
                return seen

            with ThreadPoolExecutor(4) as pool:
                answers = sum(pool.map(burst, range(4)), Counter[int]())
            elapsed_s = time.monotonic() - t
            assert httpx.get(f"http://127.0.0.1:{port}/openapi.json", headers=AUTH, timeout=5).status_code == 200
        finally:
            time.sleep(0.1)
    logging.getLogger("uvicorn.access").removeHandler(access)
    logging.getLogger("rgbdman.serve").removeHandler(ours)
    logging.getLogger("rgbdman.serve").setLevel(logging.NOTSET)
    assert answers == Counter({401: 30, 429: n - 30}), answers
    written = Counter(r.args[4] for r in access.records if isinstance(r.args, tuple) and len(r.args) == 5)
    suppressed = Counter[int]()
    for r in ours.records:
        if "suppressed" in r.getMessage():
            suppressed[int(str(r.args[1]).removeprefix("status "))] += r.args[0]
    windows = int(elapsed_s) + 2
    assert written[401] <= 5 * windows and written[429] <= 5 * windows, (written, elapsed_s)
    assert written[200] == 1
    # nothing lost: each refusal is a written line or counted in a summary
    assert written[401] + suppressed[401] == 30 and written[429] + suppressed[429] == n - 30, (written, suppressed)
    print(f"{n} refused in {elapsed_s:.1f} s: access-log lines {dict(written)}, suppressed {dict(suppressed)}")


# ---------------------------------------------------------------- wrong tokens
def test_token_failures_back_off_doubling_and_are_forgotten() -> None:
    failures = TokenFailures(TokenBackoff(allowed_failures=3, first_delay_s=1, max_delay_s=8, forget_after_s=60))
    waits = [failures.refused("a", 0.0) for _ in range(3)]
    assert waits == [0.0, 0.0, 0.0]  # 401s
    assert [failures.refused("a", 0.0) for _ in range(5)] == [1.0, 2.0, 4.0, 8.0, 8.0]  # 429s, capped
    assert failures.refused("b", 0.0) == 0.0  # another address has its own count
    assert failures.refused("a", 30.0) == 8.0  # waited, tried again: still beyond the allowance
    assert failures.refused("a", 100.0) == 0.0  # quiet for over 60 s and its wait over: forgotten
    small = TokenFailures(TokenBackoff(max_addresses=2))
    for address in ("x", "y", "z"):
        small.refused(address, 0.0)
    assert len(small) == 2
    with pytest.raises(ConfigError, match="token back-off"):
        TokenBackoff(first_delay_s=0)


def test_wrong_tokens_get_429_with_retry_after_and_the_right_token_still_passes() -> None:
    backoff = TokenBackoff(allowed_failures=5, first_delay_s=1, max_delay_s=4)
    app = create_app(stub_predictor(), model_name="stub", max_request_bytes=1 << 20, token=TOKEN, token_backoff=backoff)
    with serving(app) as (_, port), httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=10) as client:
        first = [client.post("/detect", headers=WRONG) for _ in range(5)]
        assert [r.status_code for r in first] == [401] * 5
        later = [client.post("/detect", headers=WRONG if i % 2 else {}) for i in range(4)]
        assert [r.status_code for r in later] == [429] * 4
        assert [r.headers["retry-after"] for r in later] == ["1", "2", "4", "4"]
        for r in later:
            assert r.headers["connection"] == "close" and len(r.json()["detail"]) <= MAX_DETAIL_CHARS
            assert r.json()["detail"].startswith("authorization: too many requests without the right token")
        # same address, the right token: served (an attacker beside the controller cannot lock it out)
        r = client.post("/detect", headers=AUTH, files=frame_files())
        assert r.status_code == 200 and r.json()["images"][0]["detections"][0]["box_px"] == [10, 10, 30, 30]
        assert client.get("/health").status_code == 200  # open, never backed off


# ---------------------------------------------------------------- the CLI
def test_serve_help_states_the_bind_address_and_the_new_flag(capsys) -> None:
    parser = cli._parser()[0]
    with pytest.raises(SystemExit):
        parser.parse_args(["serve", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "It listens on 127.0.0.1 (this machine only) unless --host says otherwise" in text
    assert "--host 0.0.0.0" in text and "default 127.0.0.1" in text
    assert "--max-connections-per-client N" in text
    args = parser.parse_args(["serve", "--model", "m.onnx", "--max-connections-per-client", "8"])
    assert args.max_connections_per_client == 8 and args.host == "127.0.0.1"
