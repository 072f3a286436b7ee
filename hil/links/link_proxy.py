"""A loopback TCP proxy that can cut, delay or freeze a link while both ends stay alive.

Stands between the coordinator and a truck's Zenoh session to play a radio drop: ``cut`` closes
every connection and refuses new ones (the peers see the link go away), ``freeze`` keeps the
sockets open but stops forwarding bytes (the peers only notice when their lease expires), ``delay``
holds every chunk for a fixed time before forwarding it. ``restore`` returns to normal.
Binds 127.0.0.1 only.

``python -m hil.links.link_proxy --target PORT --link NAME ...`` runs one proxy per link in a process of its
own (forwarding must not wait for the GIL of a busy test process: that staggered the coordinator's
messages to the trucks by 10-15 ms each), SCHED_FIFO like the world, just below it (``--realtime-priority``),
and takes ``{"link": NAME, "mode": "cut"}`` requests on stdin; ``RemoteLink`` drives one of them like a
``LinkProxy``.
"""

from __future__ import annotations

import argparse
import contextlib
import enum
import json
import select
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.hardware_process import add_realtime_argument, enter_world_process
from hil.json_lines import serve_requests

_CHUNK_BYTES = 65536
LINK_REALTIME_PRIORITY = 25  # the radio: hardware like the world's drives (30), above the agents' cycles
_POLL_S = 0.02


class LinkMode(enum.Enum):
    """What the proxy does with traffic."""

    PASS = "pass"
    DELAY = "delay"
    FREEZE = "freeze"
    CUT = "cut"


class LinkProxy:
    """Forwards ``127.0.0.1:listen_port`` to ``127.0.0.1:target_port`` under a switchable mode."""

    def __init__(self, target_port: int, listen_port: int = 0, host: str = "127.0.0.1") -> None:
        self._target = (host, target_port)
        self._server = socket.create_server((host, listen_port))
        self._server.settimeout(_POLL_S)
        self.port: int = self._server.getsockname()[1]
        self._mode = LinkMode.PASS
        self._delay_s = 0.0
        self._lock = threading.Lock()
        self._connections: list[tuple[socket.socket, socket.socket]] = []
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._accept_loop, name="link-proxy", daemon=True)
        self._thread.start()

    @property
    def endpoint(self) -> str:
        """The Zenoh endpoint that reaches the target through this proxy."""
        return f"tcp/127.0.0.1:{self.port}"

    @property
    def mode(self) -> LinkMode:
        """The current mode."""
        return self._mode

    def cut(self) -> None:
        """Close every connection and refuse new ones."""
        with self._lock:
            self._mode = LinkMode.CUT
            connections, self._connections = self._connections, []
        for pair in connections:
            for sock in pair:
                _close(sock)

    def freeze(self) -> None:
        """Stop forwarding bytes but keep the connections open."""
        self._mode = LinkMode.FREEZE

    def delay(self, delay_s: float) -> None:
        """Forward every chunk ``delay_s`` late."""
        self._delay_s = delay_s
        self._mode = LinkMode.DELAY

    def restore(self) -> None:
        """Forward normally again."""
        self._mode = LinkMode.PASS

    def close(self) -> None:
        """Stop the proxy and close everything."""
        self._stopping.set()
        self.cut()
        self._thread.join(timeout=2.0)
        _close(self._server)

    def __enter__(self) -> LinkProxy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                client, _ = self._server.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            if self._mode is LinkMode.CUT:
                _close(client)
                continue
            try:
                upstream = socket.create_connection(self._target, timeout=1.0)
            except OSError:
                _close(client)
                continue
            # No Nagle, as on Zenoh's own links: it held a small message sent right after another (an EStop
            # right after its pull-in) until the peer's delayed ACK, 20-46 ms.
            for sock in (client, upstream):
                sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self._connections.append((client, upstream))
            for source, sink in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(source, sink), daemon=True).start()

    def _pump(self, source: socket.socket, sink: socket.socket) -> None:
        held = bytearray()  # read but not yet forwarded (kept across a freeze)
        while not self._stopping.is_set():
            if self._mode is LinkMode.FREEZE:
                time.sleep(_POLL_S)
                continue
            try:
                if held:
                    sink.sendall(held)
                    held.clear()
                readable, _, _ = select.select([source], [], [], _POLL_S)
                if not readable:
                    continue
                data = source.recv(_CHUNK_BYTES)
            except (OSError, ValueError):
                break
            if not data:
                break
            held += data
            if self._mode is LinkMode.DELAY:
                time.sleep(self._delay_s)
        _close(source)
        _close(sink)


def _close(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):
        sock.shutdown(socket.SHUT_RDWR)
    with contextlib.suppress(OSError):
        sock.close()


def handle_request(proxies: dict[str, LinkProxy], request: dict[str, Any]) -> dict[str, Any]:
    """Set one link's mode: ``{"link": NAME, "mode": "pass" | "cut" | "freeze" | "delay", "delay_s": S}``."""
    proxy, mode = proxies[request["link"]], LinkMode(request["mode"])
    if mode is LinkMode.CUT:
        proxy.cut()
    elif mode is LinkMode.FREEZE:
        proxy.freeze()
    elif mode is LinkMode.DELAY:
        proxy.delay(float(request["delay_s"]))
    else:
        proxy.restore()
    return {"ok": True, "mode": proxy.mode.value}


@dataclass(frozen=True)
class RemoteLink:
    """One link of a ``python -m hil.links.link_proxy`` process, driven like a ``LinkProxy``."""

    name: str
    endpoint: str
    request: Callable[[dict[str, Any]], dict[str, Any]]  # one JSON request to that process

    def cut(self) -> None:
        """Close every connection of the link and refuse new ones."""
        self._set(LinkMode.CUT)

    def freeze(self) -> None:
        """Stop forwarding bytes but keep the connections open."""
        self._set(LinkMode.FREEZE)

    def delay(self, delay_s: float) -> None:
        """Forward every chunk ``delay_s`` late."""
        self._set(LinkMode.DELAY, delay_s=delay_s)

    def restore(self) -> None:
        """Forward normally again."""
        self._set(LinkMode.PASS)

    def _set(self, mode: LinkMode, **params: float) -> None:
        reply = self.request({"link": self.name, "mode": mode.value, **params})
        if not reply.get("ok"):
            raise RuntimeError(f"link proxy {self.name}: {reply.get('error')}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m hil.links.link_proxy", description="HIL link proxies")
    parser.add_argument("--target", type=int, required=True, help="the port every link forwards to (127.0.0.1)")
    parser.add_argument("--link", action="append", required=True, help="a link's name (repeatable)")
    add_realtime_argument(parser, default=LINK_REALTIME_PRIORITY)
    args = parser.parse_args(argv)
    enter_world_process(args.realtime_priority)  # it stands for the radio, hardware like the drives: a pump
    # thread preempted or waiting for the GIL delays every byte it forwards
    proxies = {name: LinkProxy(args.target) for name in args.link}
    print(json.dumps({"endpoints": {name: proxy.endpoint for name, proxy in proxies.items()}}), flush=True)
    try:
        serve_requests(lambda request: handle_request(proxies, request))
    finally:
        for proxy in proxies.values():
            proxy.close()


if __name__ == "__main__":
    main()
