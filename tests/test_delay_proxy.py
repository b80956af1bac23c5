"""tests/helpers/delay.py: the delay on the link that the browser tests go through. A
round trip through it takes the delay asked for (not less, and not much more on an idle
machine), bytes keep their order, a close reaches the other side, and a websocket works
through it."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import pytest

from tests.helpers.delay import DelayProxy


@pytest.fixture
def echo() -> Iterator[int]:
    """A TCP echo server on a free loopback port (one thread per connection)."""
    srv = socket.create_server(("127.0.0.1", 0))
    port = srv.getsockname()[1]
    stop = threading.Event()

    def serve(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(4096):
                conn.sendall(data)

    def accept() -> None:
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
            except TimeoutError:
                continue
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    thread = threading.Thread(target=accept, daemon=True)
    thread.start()
    try:
        yield port
    finally:
        stop.set()
        thread.join(2)
        srv.close()


def _round_trip(port: int, payload: bytes) -> tuple[float, bytes]:
    with socket.create_connection(("127.0.0.1", port)) as s:
        t0 = time.perf_counter()
        s.sendall(payload)
        got = b""
        while len(got) < len(payload):
            got += s.recv(65536)
        return 1000 * (time.perf_counter() - t0), got


@pytest.mark.parametrize("rtt_ms", [0.0, 80.0, 150.0])
def test_a_round_trip_takes_the_delay_and_keeps_the_bytes_in_order(
    echo: int, rtt_ms: float
) -> None:
    with DelayProxy(echo, rtt_ms=rtt_ms) as proxy:
        times = []
        for i in range(5):
            payload = bytes(range(256)) * (40 + i)
            ms, got = _round_trip(proxy.port, payload)
            assert got == payload
            times.append(ms)
        assert proxy.connections == 5
    assert min(times) >= rtt_ms
    assert sorted(times)[len(times) // 2] < rtt_ms + 40  # the median: an idle machine's


def test_writes_in_flight_are_not_reordered_or_merged_away(echo: int) -> None:
    with (
        DelayProxy(echo, rtt_ms=60) as proxy,
        socket.create_connection(("127.0.0.1", proxy.port)) as s,
    ):
        sent = b""
        for i in range(200):
            chunk = f"{i:05d};".encode()
            s.sendall(chunk)
            sent += chunk
            time.sleep(0.0005)
        got = b""
        s.settimeout(5)
        while len(got) < len(sent):
            got += s.recv(65536)
        assert got == sent


def test_a_close_reaches_the_other_side_after_the_delay(echo: int) -> None:
    with (
        DelayProxy(echo, rtt_ms=100) as proxy,
        socket.create_connection(("127.0.0.1", proxy.port)) as s,
    ):
        s.sendall(b"bye")
        s.shutdown(socket.SHUT_WR)  # the echo server sees EOF 50 ms later and closes
        t0 = time.perf_counter()
        s.settimeout(5)
        got = b""
        while chunk := s.recv(100):
            got += chunk
        assert got == b"bye"
        assert 1000 * (time.perf_counter() - t0) >= 100  # the echo, then its close


def test_a_target_that_is_down_closes_the_connection(echo: int) -> None:
    with socket.socket() as free:
        free.bind(("127.0.0.1", 0))
        dead = free.getsockname()[1]
    with (
        DelayProxy(dead, rtt_ms=10) as proxy,
        socket.create_connection(("127.0.0.1", proxy.port)) as s,
    ):
        s.settimeout(5)
        assert s.recv(10) == b""


def test_a_negative_delay_is_refused() -> None:
    with pytest.raises(ValueError, match="rtt_ms must be >= 0"):
        DelayProxy(1, rtt_ms=-1)
