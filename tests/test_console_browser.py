"""The crew's console end to end: ``rdcr console`` as its own process against the HIL fleet, the page in
headless Chromium (the system's ``/usr/bin/chromium``), what it shows checked against the plant and what it
does checked on the trucks through the coordinator's status."""

from __future__ import annotations

import asyncio
import json
import signal
from collections.abc import Iterator
from typing import Any

import aiohttp
import numpy as np
import pytest
from helpers.console import ConsoleProcess, chromium_page, console_process
from helpers.fleet import FleetRun, homed_fleet
from helpers.waiting import wait_for

from firmware_host import wire as p
from hil.fleet import wait_status

pytestmark = [pytest.mark.hil, pytest.mark.browser]

DISCONNECTED = "disconnected: e-stop unavailable here"
SHOWN_WITHIN_M = 0.02  # the page's end-effector against the plant's, at rest


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetRun]:
    with homed_fleet(tmp_path_factory.mktemp("console") / "hil") as run:
        yield run


@pytest.fixture(scope="module")
def console(run: FleetRun, tmp_path_factory: pytest.TempPathFactory) -> Iterator[ConsoleProcess]:
    with console_process(run.fleet, tmp_path_factory.mktemp("console-log") / "console.log") as console:
        yield console


def open_page(page: Any, console: ConsoleProcess) -> Any:
    page.goto(console.url)
    page.wait_for_function("document.getElementById('link').textContent === 'connected'", timeout=20_000)
    return page


def shown_position_m(page: Any) -> np.ndarray | None:
    """The end-effector where the page draws it (site metres), or None before the first estimate."""
    data = page.eval_on_selector("#ee", "e => [e.dataset.xM, e.dataset.yM, e.dataset.zM]")
    return None if None in data else np.array([float(v) for v in data])


class Latches:
    """Each truck's own e-stop latch, counted in its agent's log (a truck whose winch a stall of the loaded machine
    faulted first reports that fault, not the e-stop, in its telemetry)."""

    def __init__(self, run: FleetRun) -> None:
        self.run = run
        self.before = self.counts()

    def counts(self) -> dict[str, int]:
        return {name: entry.log_path.read_text().count("e-stop latched: console")
                for name, entry in self.run.fleet.processes.items() if name.startswith("agent-")}

    def wait(self, what: str) -> None:
        """Wait until the coordinator and every truck latched once more."""
        wait_status(self.run.client, lambda data: data["estop_latched"], 10.0, what)
        wait_for(lambda: all(count > self.before[name] for name, count in self.counts().items()), 10.0,
                 f"{what}: every truck's latch")
        self.before = self.counts()


def reset(run: FleetRun) -> None:
    assert run.client.request(p.ResetRequest()).ok
    run.wait_ready()


@pytest.mark.timeout(240)
def test_page_shows_the_trucks_and_the_end_effector_where_the_plant_has_them(run: FleetRun,
                                                                             console: ConsoleProcess) -> None:
    with chromium_page() as page:
        open_page(page, console)
        for pair in run.robot.pairs:  # each truck's pole top drawn over its pulleys
            truck = page.eval_on_selector(f"g.truck[data-truck='{pair.truck}']", "g => [g.dataset.xM, g.dataset.yM]")
            pulleys = np.vstack([q.pulleys_m for q in run.robot.pairs if q.truck == pair.truck]).mean(axis=0)
            assert np.allclose([float(v) for v in truck], pulleys[:2], atol=1e-3)
        truck_list = page.inner_text("#truck-list")
        assert truck_list.count("synchronised within") == 3 and " ms" in truck_list
        assert "offset" not in truck_list

        def at_plant() -> bool:
            shown = shown_position_m(page)
            return shown is not None and float(np.linalg.norm(shown - run.fleet.plant_position_m())) < SHOWN_WITHIN_M

        wait_for(at_plant, 10.0, "the page's end-effector at the plant's")
        move = run.move_under_way(0.2)
        page.wait_for_function("document.getElementById('move').textContent.includes('running')", timeout=10_000)
        assert "s to go" in page.inner_text("#move")
        assert "still running" not in page.inner_text("#ready")
        run.wait_end(move)
        run.wait_rest()
        wait_for(at_plant, 10.0, "the page's end-effector at the plant's after the move")
        assert page.eval_on_selector("#path", "e => e.points.numberOfItems") > 10  # the path it flew


@pytest.mark.timeout(180)
def test_the_estop_button_and_key_latch_every_truck(run: FleetRun, console: ConsoleProcess) -> None:
    with chromium_page() as page:
        open_page(page, console)
        run.wait_ready()
        latches = Latches(run)
        page.click("#estop")
        latches.wait("the page's e-stop button")
        page.wait_for_function("document.getElementById('link').textContent.includes('E-STOP LATCHED')",
                               timeout=10_000)
        page.wait_for_function("document.getElementById('reply').textContent.startsWith('estop: ')", timeout=10_000)
        assert "e-stop latched" in page.inner_text("#alarms")
        reset(run)
        page.keyboard.press("Escape")
        latches.wait("the Escape key")
        reset(run)


@pytest.mark.timeout(180)
def test_a_raw_websocket_client_can_only_watch_stop_and_estop(run: FleetRun, console: ConsoleProcess) -> None:
    run.wait_ready()
    before = run.fleet.plant_position_m()
    attempts = ["not json", "[1, 2]", json.dumps({"type": "move", "target_m": [1.0, 1.0, 4.0]}),
                json.dumps({"type": "reset"}), json.dumps({"type": "jog_request", "truck": "t1", "winch": "w1"}),
                json.dumps({"type": "estop", "reason": "extra field"}), json.dumps({"type": "x" * 300}), b"\x81\x00"]

    async def scenario() -> tuple[list[dict[str, Any]], dict[str, Any], list[dict[str, Any]], int | None]:
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(console.ws_url) as ws:
                hello = await ws.receive_json(timeout=10.0)
                assert hello["type"] == "hello" and hello["accepts"] == ["watch", "stop", "estop"]
                refusals = []
                for attempt in attempts:
                    await (ws.send_bytes(attempt) if isinstance(attempt, bytes) else ws.send_str(attempt))
                    refusals.append(await ws.receive_json(timeout=10.0))
                await ws.send_str(json.dumps({"type": "watch"}))
                state = [message async for message in _until(ws, "state")][-1]
                await ws.send_str(json.dumps({"type": "stop"}))
                replies = [message async for message in _until(ws, "reply")]
            async with session.ws_connect(console.ws_url) as flood:
                await flood.receive_json(timeout=10.0)
                for _ in range(400):
                    await flood.send_str(json.dumps({"type": "watch"}))
                flood_messages = [message async for message in _until(flood, None)]
            return refusals, state, replies + flood_messages, flood.close_code

    refusals, state, replies, flood_close = asyncio.run(scenario())
    assert [message["type"] for message in refusals] == ["refused"] * len(attempts), refusals
    assert "not JSON" in refusals[0]["message"] and "unknown request 'move'" in refusals[2]["message"]
    assert "binary" in refusals[-1]["message"] and "unexpected field" in refusals[5]["message"]
    assert state["type"] == "state" and len(state["trucks"]) == 3
    assert replies[-1]["type"] != "reply"  # the flood's messages: refusals and states, then closed
    assert any(m.get("type") == "reply" and m["request"] == "stop" for m in replies)
    assert any("too many messages" in m.get("message", "") for m in replies) and flood_close == 1008
    data = run.status()
    assert not data["estop_latched"] and (data["move"] is None or data["move"]["state"] != "running")
    assert np.linalg.norm(run.fleet.plant_position_m() - before) < 1e-3  # nothing moved
    log = console.log()
    assert "refused from the page at 127.0.0.1: unknown request 'move'" in log and "kept flooding" in log

    async def raw_estop() -> dict[str, Any]:  # the console still serves, and a raw e-stop latches
        async with aiohttp.ClientSession() as session, session.ws_connect(console.ws_url) as ws:
            await ws.receive_json(timeout=10.0)
            await ws.send_str(json.dumps({"type": "estop"}))
            return [message async for message in _until(ws, "reply")][-1]

    latches = Latches(run)
    assert asyncio.run(raw_estop())["ok"]
    latches.wait("a raw WebSocket e-stop")
    reset(run)


async def _until(ws: aiohttp.ClientWebSocketResponse, kind: str | None, timeout_s: float = 15.0):
    """Messages of ``ws`` up to and including the first of type ``kind`` (None: until it closes)."""
    while True:
        message = await ws.receive(timeout=timeout_s)
        if message.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
            return
        data = json.loads(message.data)
        yield data
        if data["type"] == kind:
            return


@pytest.mark.timeout(120)
def test_killing_the_console_shows_the_disconnected_state(run: FleetRun,
                                                          tmp_path_factory: pytest.TempPathFactory) -> None:
    log_path = tmp_path_factory.mktemp("console-killed") / "console.log"
    with console_process(run.fleet, log_path) as console, chromium_page() as page:
        open_page(page, console)
        assert page.is_enabled("#estop")
        console.process.send_signal(signal.SIGKILL)
        console.process.wait(timeout=10.0)
        page.wait_for_function(f"document.getElementById('link').textContent === {DISCONNECTED!r}", timeout=3_000)
        assert not page.is_enabled("#estop") and not page.is_enabled("#stop")
