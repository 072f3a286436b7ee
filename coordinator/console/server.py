"""The console's web server (aiohttp): the page, its assets, and one WebSocket per page.

``CoordinatorLink`` is the console's client of the coordinator, the same requests and subscription as the CLI
(``coordinator.client.CoordinatorClient``): a status request every ``STATUS_PERIOD_S`` and the estimate
subscription, on threads of its own; stop and e-stop requests go out on a pool of their own, so a slow
status reply never delays an e-stop. ``Console`` serves ``static/`` and ``/ws``: on connect a page gets the
``hello`` (the scene, the workspace at the current height, the site map); when it sends ``watch``, the workspace
and the map again (they may have changed meanwhile), then a ``state`` at every new estimate or status reply (at
least every ``PUSH_PERIOD_S``, at most every ``MIN_PUSH_INTERVAL_S``), ``workspace`` when the platform enters
another height band, ``map`` when the site map changes. Of what a page sends only ``watch``, ``stop`` and
``estop`` are accepted (``requests``); every refusal is a ``refused`` message to that page and a log line, and
the server keeps serving.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import logging
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
from aiohttp import WSMsgType, web

from coordinator.client import CoordinatorClient, NoCoordinator
from coordinator.console.requests import RateLimit, Refused, parse_request
from coordinator.console.view import Estimate, WorkspaceBands, live_state, map_view, scene
from coordinator.errors import InputError, RdcrError
from coordinator.model.robot import Robot
from coordinator.model.site import Site
from firmware_host import wire as p

log = logging.getLogger("rdcr.console")

STATIC_DIR = Path(__file__).resolve().parent / "static"
STATUS_PERIOD_S = 0.1
PUSH_PERIOD_S = 0.1  # a state at least this often (10 Hz), fresh or not
MIN_PUSH_INTERVAL_S = 0.03  # and at most this often (33 Hz: the estimate comes at 25 Hz)
MAP_PERIOD_S = 2.0  # the site map is read again this often
REQUEST_TIMEOUT_S = 2.0  # a stop or e-stop not answered within this is reported as not confirmed
RECONNECT_PERIOD_S = 1.0
REFUSAL_REPORT_PERIOD_S = 1.0  # a flooding page is told (and the log says) at most this often
_REQUESTS = {"stop": p.StopRequest, "estop": p.EStopRequest}


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` with a literal IP address (not a wildcard) and a port in 1..65535; ValueError otherwise."""
    host, separator, port_text = text.rpartition(":")
    host = host.strip("[]")
    try:
        address = ipaddress.ip_address(host)
        port = int(port_text)
    except ValueError:
        raise ValueError(f"expected HOST:PORT with a literal IP address, got {text!r}") from None
    if not separator or address.is_unspecified or not 0 < port < 65536:
        raise ValueError(f"expected an explicit address and a port in 1..65535 (no wildcard), got {text!r}")
    return str(address), port


def _encode(message: dict[str, Any]) -> str:
    return msgspec.json.encode(message).decode()


class CoordinatorLink:
    """Status polling and the estimate subscription on threads; stop and e-stop requests."""

    def __init__(self, connect: str, site: str, on_status: Callable[[dict[str, Any] | None, str], None],
                 on_estimate: Callable[[p.Estimate, float], None]) -> None:
        """``on_status(status or None, problem)`` after every poll; ``on_estimate`` for each estimate."""
        self.connect, self.site = connect, site
        self._on_status, self._on_estimate = on_status, on_estimate
        self._client: CoordinatorClient | None = None
        self._stopping = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-status", daemon=True)
        self._requests = ThreadPoolExecutor(max_workers=4, thread_name_prefix="console-request")

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        """Stop polling and close the session."""
        self._stopping.set()
        self._thread.join(timeout=REQUEST_TIMEOUT_S + 1.0)
        self._requests.shutdown(wait=True)
        if self._client is not None:
            self._client.close()

    def _run(self) -> None:
        while not self._stopping.is_set():
            began = time.monotonic()
            try:
                if self._client is None:
                    client = CoordinatorClient(self.connect, self.site, timeout_s=REQUEST_TIMEOUT_S)
                    client.subscribe_estimate(self._on_estimate)
                    self._client = client
                reply = self._client.request(p.StatusRequest())
                self._on_status(reply.data if reply.ok else None, "" if reply.ok else reply.message)
            except RdcrError as error:
                self._on_status(None, str(error))
                if self._client is None:
                    self._stopping.wait(RECONNECT_PERIOD_S)
            self._stopping.wait(max(0.0, STATUS_PERIOD_S - (time.monotonic() - began)))

    async def request(self, kind: str, reason: str) -> p.OperatorReply:
        """Send a stop or e-stop request; NoCoordinator when none answers."""
        if self._client is None:
            raise NoCoordinator(f"no session to the coordinator at {self.connect} yet")
        client = self._client
        return await asyncio.get_running_loop().run_in_executor(self._requests, client.request,
                                                                _REQUESTS[kind](reason=reason))


@dataclass(eq=False)
class _Page:
    """One connected page."""

    ws: web.WebSocketResponse
    peer: str
    limit: RateLimit = field(default_factory=RateLimit)
    watching: bool = False
    lock: asyncio.Lock = field(default_factory=asyncio.Lock)
    last_refusal_s: float = -1e9
    sending: int = 0  # sends queued or under way

    async def send(self, text: str) -> None:
        self.sending += 1
        try:
            await self._send(text)
        finally:
            self.sending -= 1

    async def _send(self, text: str) -> None:
        async with self.lock:
            if not self.ws.closed:
                with contextlib.suppress(ConnectionError, RuntimeError):
                    await self.ws.send_str(text)


class Console:
    """The console server of one site: ``await start()``, ``await stop()``; ``url`` once started."""

    def __init__(self, robot: Robot, site: Site, map_path: Path, connect: str, listen: tuple[str, int]) -> None:
        self.robot, self.site, self.map_path, self.listen = robot, site, map_path, listen
        self.scene = {"type": "scene", **scene(robot, site)}
        self.workspace = WorkspaceBands(robot)
        self.link = CoordinatorLink(connect, site.name, self._status_arrived, self._estimate_arrived)
        self._pages: set[_Page] = set()
        self._status: dict[str, Any] | None = None
        self._status_received_s: float | None = None
        self._problem = "not connected yet"
        self._estimate: Estimate | None = None
        self._workspace_message: dict[str, Any] | None = None
        self._band_pending: float | None = None
        self._map_message: dict[str, Any] = {"type": "map", "markers": [], "coverage": [], "frames": 0, "note": ""}
        self._changed = asyncio.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._tasks: list[asyncio.Task] = []
        self._sends: set[asyncio.Task] = set()
        self._compute = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-compute")

    @property
    def url(self) -> str:
        host, port = self.listen
        return f"http://{f'[{host}]' if ':' in host else host}:{port}/"

    def app(self) -> web.Application:
        app = web.Application()
        app.router.add_get("/", self._index)
        app.router.add_get("/ws", self._websocket)
        app.router.add_static("/static/", STATIC_DIR)
        return app

    async def start(self) -> None:
        """Bind the listen address (InputError when it is taken), start the link and the pushes."""
        self._loop = asyncio.get_running_loop()
        self._runner = web.AppRunner(self.app(), access_log=None)
        await self._runner.setup()
        try:
            await web.TCPSite(self._runner, *self.listen).start()
        except OSError as error:
            await self._runner.cleanup()
            raise InputError(f"console: cannot listen on {self.listen[0]}:{self.listen[1]}: {error.strerror}") from None
        self.link.start()
        self._tasks = [asyncio.create_task(self._push()), asyncio.create_task(self._watch_map())]
        log.info("serving %s for site %s (coordinator %s)", self.url, self.site.name, self.link.connect)

    async def stop(self) -> None:
        """Close every page, the link and the server."""
        for task in self._tasks:
            task.cancel()
        for page in list(self._pages):
            await page.ws.close(code=1001, message=b"console stopping")
        await asyncio.get_running_loop().run_in_executor(None, self.link.close)
        self._compute.shutdown(wait=False, cancel_futures=True)
        if self._runner is not None:
            await self._runner.cleanup()

    # --- data from the coordinator (on the link's threads) ----------------------------------------
    def _status_arrived(self, status: dict[str, Any] | None, problem: str) -> None:
        received_s = time.monotonic()
        self._call(self._set_status, status, problem, received_s)

    def _estimate_arrived(self, estimate: p.Estimate, sent_s: float) -> None:
        self._call(self._set_estimate, Estimate.of(estimate, sent_s, time.monotonic()))

    def _call(self, function: Callable[..., None], *args: Any) -> None:
        if self._loop is not None:
            with contextlib.suppress(RuntimeError):  # the loop closed while the console stops
                self._loop.call_soon_threadsafe(function, *args)

    def _set_status(self, status: dict[str, Any] | None, problem: str, received_s: float) -> None:
        if status is not None:
            self._status, self._status_received_s = status, received_s
            if self._estimate is None and status.get("estimate"):
                self._follow_height(status["estimate"]["position_m"][2])
        self._problem = problem
        self._changed.set()

    def _set_estimate(self, estimate: Estimate) -> None:
        self._estimate = estimate
        self._follow_height(estimate.position_m[2])
        self._changed.set()

    def _follow_height(self, z_m: float) -> None:
        """Compute the workspace of the platform's height band (off the loop) when it enters another one."""
        band = self.workspace.band_m(z_m)
        current = None if self._workspace_message is None else self._workspace_message["z_m"]
        if band in (current, self._band_pending):
            return
        self._band_pending = band
        future = self._loop.run_in_executor(self._compute, self.workspace.boundary, band)
        future.add_done_callback(lambda done: self._workspace_done(band, done))

    def _workspace_done(self, band: float, done: asyncio.Future) -> None:
        if self._band_pending == band:
            self._band_pending = None
        if done.cancelled() or done.exception() is not None:
            log.warning("workspace at z = %g m not computed: %s", band, None if done.cancelled() else done.exception())
            return
        self._workspace_message = done.result()
        self._broadcast(_encode(self._workspace_message))

    # --- pushes ------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """The state a page gets now."""
        return live_state(self._status, self._status_received_s, self._estimate, self._problem)

    def _broadcast(self, text: str, *, latest_only: bool = False) -> None:
        """Send ``text`` to every watching page; ``latest_only`` (a state): not to a page still receiving the
        previous one, which gets the next one instead."""
        for page in list(self._pages):
            if page.watching and not (latest_only and page.sending):
                task = asyncio.create_task(page.send(text))
                self._sends.add(task)
                task.add_done_callback(self._sends.discard)

    async def _push(self) -> None:
        while True:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._changed.wait(), PUSH_PERIOD_S)
            self._changed.clear()
            self._broadcast(_encode(self.state()), latest_only=True)
            await asyncio.sleep(MIN_PUSH_INTERVAL_S)

    async def _watch_map(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            try:
                message = await loop.run_in_executor(self._compute, map_view, self.map_path, self.site)
            except RdcrError as error:
                message = {**self._map_message, "note": f"site map {self.map_path}: {error}"}
            if message != self._map_message:
                self._map_message = message
                self._broadcast(_encode(message))
            await asyncio.sleep(MAP_PERIOD_S)

    # --- HTTP and WebSocket --------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.FileResponse:
        return web.FileResponse(STATIC_DIR / "index.html", headers={"Cache-Control": "no-store"})

    async def _websocket(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=64 * 1024)
        await ws.prepare(request)
        page = _Page(ws, request.remote or "?")
        self._pages.add(page)
        log.info("page connected from %s", page.peer)
        try:
            await page.send(_encode({"type": "hello", "scene": self.scene, "workspace": self._workspace_message,
                                     "map": self._map_message, "accepts": ["watch", "stop", "estop"]}))
            async for message in ws:
                if message.type in (WSMsgType.TEXT, WSMsgType.BINARY):
                    await self._received(page, message.data)
                if page.limit.flooding:
                    log.warning("page %s closed: it kept flooding the console with messages", page.peer)
                    await ws.close(code=1008, message=b"too many messages")
        finally:
            self._pages.discard(page)
            log.info("page %s disconnected", page.peer)
        return ws

    async def _received(self, page: _Page, data: str | bytes) -> None:
        if not page.limit.allow():
            now = time.monotonic()
            if now - page.last_refusal_s >= REFUSAL_REPORT_PERIOD_S:
                page.last_refusal_s = now
                await self._refuse(page, f"too many messages: at most {page.limit.per_s:g} a second "
                                         f"({page.limit.refused_in_row} refused)")
            return
        try:
            kind = parse_request(data)
        except Refused as refusal:
            await self._refuse(page, str(refusal))
            return
        if kind == "watch":  # what changed since the hello comes first: pushes reach only watching pages
            page.watching = True
            for message in (self._workspace_message, self._map_message, self.state()):
                if message is not None:
                    await page.send(_encode(message))
            return
        log.info("%s from the page at %s", kind, page.peer)
        try:
            reply = await self.link.request(kind, f"console, page at {page.peer}")
            answer = {"ok": reply.ok, "message": reply.message or reply.code}
        except RdcrError as error:
            answer = {"ok": False, "message": f"{kind} NOT confirmed: {error}"}
        log.info("%s from %s: %s", kind, page.peer, answer["message"])
        await page.send(_encode({"type": "reply", "request": kind, **answer}))
        self._changed.set()

    async def _refuse(self, page: _Page, why: str) -> None:
        log.warning("refused from the page at %s: %s", page.peer, why)
        await page.send(_encode({"type": "refused", "message": why}))


def serve(console: Console, on_ready: Callable[[str], None] = lambda url: None) -> None:
    """Run the console until Ctrl-C or SIGTERM (then it closes every page and the link)."""

    async def main() -> None:
        stopping = asyncio.Event()
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGTERM, stopping.set)
        await console.start()
        try:
            on_ready(console.url)
            await stopping.wait()
        finally:
            await console.stop()

    with contextlib.suppress(KeyboardInterrupt):
        asyncio.run(main())


class ConsoleThread:
    """A console on a thread of its own (``rdcr demo --console``, tests, benchmarks): ``with ConsoleThread(c):``."""

    def __init__(self, console: Console) -> None:
        self.console = console
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, name="console", daemon=True)

    def __enter__(self) -> Console:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self.console.start(), self._loop).result(timeout=30.0)
        return self.console

    def __exit__(self, *exc: object) -> None:
        asyncio.run_coroutine_threadsafe(self.console.stop(), self._loop).result(timeout=30.0)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(timeout=10.0)
        self._loop.close()
