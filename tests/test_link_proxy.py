"""The HIL link proxy: pass, delay, freeze and cut a loopback TCP link."""

from __future__ import annotations

import socket
import threading
import time

import pytest

from hil.links.link_proxy import LinkProxy


@pytest.fixture
def echo_port():
    server = socket.create_server(("127.0.0.1", 0))
    stop = threading.Event()

    def serve() -> None:
        server.settimeout(0.05)
        while not stop.is_set():
            try:
                conn, _ = server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=_echo, args=(conn,), daemon=True).start()

    def _echo(conn: socket.socket) -> None:
        with conn:
            while data := conn.recv(4096):
                conn.sendall(data)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    yield server.getsockname()[1]
    stop.set()
    server.close()
    thread.join(timeout=2)


def _round_trip(sock: socket.socket, payload: bytes, timeout_s: float) -> bytes:
    sock.settimeout(timeout_s)
    sock.sendall(payload)
    received = b""
    while len(received) < len(payload):
        chunk = sock.recv(4096)
        if not chunk:
            break
        received += chunk
    return received


@pytest.mark.timeout(20)
def test_pass_freeze_restore_and_cut(echo_port):
    with LinkProxy(echo_port) as proxy:
        client = socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
        assert _round_trip(client, b"hello", 2.0) == b"hello"
        proxy.freeze()
        with pytest.raises(TimeoutError):
            _round_trip(client, b"frozen", 0.3)
        proxy.restore()
        # What was held during the freeze comes through after restore.
        client.settimeout(2.0)
        received = b""
        deadline = time.monotonic() + 5
        while received != b"frozen" and time.monotonic() < deadline:
            received += client.recv(4096)
        assert received == b"frozen"
        proxy.cut()
        client.settimeout(2.0)
        assert client.recv(4096) == b""  # the link went away
        client.close()
        refused = socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
        refused.settimeout(2.0)
        assert refused.recv(4096) == b""  # new connections are dropped while cut
        refused.close()
        proxy.restore()
        again = socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
        assert _round_trip(again, b"back", 2.0) == b"back"
        again.close()


@pytest.mark.timeout(20)
def test_delay_holds_each_chunk(echo_port):
    with LinkProxy(echo_port) as proxy:
        client = socket.create_connection(("127.0.0.1", proxy.port), timeout=2)
        proxy.delay(0.2)
        start = time.monotonic()
        assert _round_trip(client, b"late", 5.0) == b"late"
        assert time.monotonic() - start >= 0.4  # delayed both ways
        client.close()
