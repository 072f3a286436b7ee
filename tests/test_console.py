"""The console server without a browser: what a page may send, and what it is sent, against an in-process
coordinator with test trucks (tests/helpers/coordinator.py) or none at all."""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import aiohttp
import numpy as np
import pytest
from helpers.coordinator import ROBOT_FILE, SITE_FILE, TruckPeer
from helpers.waiting import wait_for

from coordinator.cli.fleet import format_status
from coordinator.client import clock_health
from coordinator.console.requests import FLOOD_CLOSE_MESSAGES, RateLimit, Refused, parse_request
from coordinator.console.server import Console, ConsoleThread, parse_listen
from coordinator.console.view import WorkspaceBands, map_view
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from coordinator.model.workspace import workspace_slices, wrench_condition
from coordinator.service.coordinator import Coordinator
from coordinator.sitemap.store import SiteMap
from coordinator.zenoh_session import free_tcp_endpoint, open_session
from firmware_host import wire as p
from firmware_host.wire.key_file import generate_key_file

POSITION_M = (0.0, 0.0, 3.0)


def free_port() -> int:
    return int(free_tcp_endpoint().rsplit(":", 1)[1])


@pytest.mark.parametrize("text", ['{"type": "watch"}', '{"type": "stop"}', '{"type":"estop"}'])
def test_watch_stop_and_estop_are_accepted(text: str) -> None:
    assert parse_request(text) == json.loads(text)["type"]


@pytest.mark.parametrize(("message", "why"), [
    (b'{"type": "estop"}', "binary messages are not accepted"),
    ("{", "not JSON"),
    ('"estop"', "expected a JSON object"),
    ('{"type": 3}', "expected a JSON object"),
    ('{"type": "move", "target_m": [1, 2, 3]}', "unknown request 'move' refused"),
    ('{"type": "reset_request"}', "accepts only watch, stop, estop"),
    ('{"type": "estop", "reason": "x"}', "unexpected field(s) 'reason'"),
    ('{"type": "estop", "pad": "' + "x" * 300 + '"}', "at most 256"),
])
def test_anything_else_is_refused_saying_why(message: str | bytes, why: str) -> None:
    with pytest.raises(Refused, match=None) as refused:
        parse_request(message)
    assert why in str(refused.value)


def test_the_rate_limit_allows_a_burst_then_the_sustained_rate() -> None:
    now = [0.0]
    limit = RateLimit(burst=3, per_s=2.0, clock=lambda: now[0])
    assert [limit.allow() for _ in range(4)] == [True, True, True, False]
    now[0] += 0.5  # one message's worth
    assert limit.allow() and not limit.allow()
    for _ in range(FLOOD_CLOSE_MESSAGES):
        limit.allow()
    assert limit.flooding


@pytest.mark.parametrize(("text", "expected"), [("127.0.0.1:8447", ("127.0.0.1", 8447)),
                                                ("[::1]:9000", ("::1", 9000)), ("10.1.2.3:80", ("10.1.2.3", 80))])
def test_listen_addresses(text: str, expected: tuple[str, int]) -> None:
    assert parse_listen(text) == expected


@pytest.mark.parametrize("text", ["0.0.0.0:8447", "localhost:8447", "127.0.0.1", "127.0.0.1:0", "127.0.0.1:70000"])
def test_listen_addresses_refused(text: str) -> None:
    with pytest.raises(ValueError, match="expected"):
        parse_listen(text)


def test_clock_health_in_words() -> None:
    assert clock_health(None) == "not synchronised"
    assert clock_health(0.00021) == "synchronised within 0.3 ms"
    assert clock_health(0.0003) == "synchronised within 0.3 ms"
    assert clock_health(0.0124) == "synchronised within 12.4 ms"


def test_the_workspace_is_the_slice_of_the_height_band() -> None:
    robot = load_robot(ROBOT_FILE)
    bands = WorkspaceBands(robot)
    assert bands.band_m(3.12) == 3.0 and bands.band_m(3.13) == 3.25
    boundary = bands.boundary(3.0)
    (expected,) = workspace_slices(robot, wrench_condition(robot), [3.0], step_m=0.5)
    assert boundary["z_m"] == 3.0 and boundary["polygons"] == [polygon.to_dict() for polygon in expected.polygons]
    assert bands.boundary(3.0) is boundary  # computed once per band


def test_the_map_view_shows_active_markers_and_the_seen_ground(tmp_path: Path) -> None:
    site = load_site(SITE_FILE)
    path = tmp_path / "map.sqlite"
    assert map_view(path, site)["note"].startswith("no site map")
    assert not path.exists()  # the console never creates a map
    with SiteMap(path, site) as site_map:
        site_map.add_marker("survivor", (1.0, 2.0, 0.0), operator="tester", note="voice")
        site_map.retire_marker(site_map.add_marker("hazard", (3.0, 2.0, 0.0), operator="tester").name,
                               operator="tester")
        for x in (0.0, 1.5):
            site_map.record_coverage(np.array([[x, 0.0], [x + 2, 0.0], [x + 2, 2], [x, 2]]), 0.01, camera="visible")
    view = map_view(path, site)
    assert [(m["name"], m["kind"], m["position_m"]) for m in view["markers"]] == [("M1", "survivor", [1.0, 2.0])]
    assert view["frames"] == 2 and len(view["coverage"]) == 1  # the two overlapping footprints as one region
    ring = np.array(view["coverage"][0]["exterior_m"])
    assert ring[:, 0].min() == pytest.approx(0.0) and ring[:, 0].max() == pytest.approx(3.5)


@pytest.fixture
def coordinator(tmp_path: Path) -> Iterator[tuple[Coordinator, str, list[TruckPeer]]]:
    keyring = generate_key_file(tmp_path / "keys.toml", "k1")
    endpoint = free_tcp_endpoint()
    session = open_session(listen=[endpoint])
    robot = load_robot(ROBOT_FILE)
    coordinator = Coordinator(session, load_site(SITE_FILE), robot, keyring, state_dir=tmp_path / "state")
    coordinator.start()
    peers = [TruckPeer(endpoint, truck, robot, POSITION_M, keyring) for truck in ("t1", "t2", "t3")]
    try:
        yield coordinator, endpoint, peers
    finally:
        for peer in peers:
            peer.close()
        coordinator.close()
        session.close()


def console_for(endpoint: str, tmp_path: Path) -> Console:
    return Console(load_robot(ROBOT_FILE), load_site(SITE_FILE), tmp_path / "map.sqlite", endpoint,
                   ("127.0.0.1", free_port()))


async def _messages(ws: aiohttp.ClientWebSocketResponse, until: Any, timeout_s: float = 10.0) -> list[dict[str, Any]]:
    """Messages of ``ws`` up to the first for which ``until(message)`` holds."""
    received = []
    while True:
        received.append(await ws.receive_json(timeout=timeout_s))
        if until(received[-1]):
            return received


@pytest.mark.timeout(60)
def test_a_page_gets_the_scene_and_the_live_state_and_its_estop_latches_the_trucks(coordinator, tmp_path) -> None:
    service, endpoint, peers = coordinator
    wait_for(lambda: all(t["present"] and t["clock_uncertainty_s"] for t in service.status()["trucks"]), 15.0,
             "three synchronised trucks")

    async def scenario(url: str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
        async with aiohttp.ClientSession() as session, session.ws_connect(url) as ws:
            hello = await ws.receive_json(timeout=10.0)
            await ws.send_str('{"type": "watch"}')
            states = await _messages(ws, lambda m: m["type"] == "state" and m["estimate"] is not None
                                     and len(m["trucks"]) == 3)
            if not any(m["type"] == "workspace" for m in states):  # computed after the watch: pushed
                states += await _messages(ws, lambda m: m["type"] == "workspace")
            await ws.send_str('{"type": "estop"}')
            return [hello, *states], await _messages(ws, lambda m: m["type"] == "reply")

    console = console_for(endpoint, tmp_path)
    with ConsoleThread(console):
        received, replies = asyncio.run(scenario(console.url.replace("http", "ws") + "ws"))
    hello, state = received[0], [m for m in received if m["type"] == "state"][-1]
    workspace = [m for m in received if m["type"] == "workspace"][-1]
    assert [truck["name"] for truck in hello["scene"]["trucks"]] == ["t1", "t2", "t3"]
    assert hello["map"]["note"].startswith("no site map")
    assert np.allclose(state["estimate"]["position_m"], POSITION_M, atol=1e-3)
    assert all(truck["clock"].startswith("synchronised within ") for truck in state["trucks"])
    assert all(w["tension_state"] == "ok" for truck in state["trucks"] for w in truck["winches"])
    assert workspace["z_m"] == 3.0 and workspace["polygons"]
    assert replies[-1]["request"] == "estop" and replies[-1]["ok"], replies[-1]
    assert service.estop.latched and "console, page at 127.0.0.1" in service.estop.reason
    wait_for(lambda: all(any(isinstance(r.body, p.EStop) for r in peer.received) for peer in peers), 5.0,
             "every truck's e-stop command")


@pytest.mark.timeout(60)
def test_refused_messages_and_a_flood_leave_the_server_serving(tmp_path: Path, caplog) -> None:
    """No coordinator answers here: the page is told, stop and e-stop are reported as not confirmed."""

    async def scenario(url: str) -> dict[str, list[dict[str, Any]]]:
        async with aiohttp.ClientSession() as session:
            async with session.ws_connect(url) as ws:
                await ws.receive_json(timeout=10.0)
                await ws.send_str('{"type": "move", "target_m": [1, 1, 1]}')
                refused = await _messages(ws, lambda m: m["type"] == "refused")
                await ws.send_str('{"type": "estop"}')
                estop = await _messages(ws, lambda m: m["type"] == "reply", timeout_s=20.0)
            async with session.ws_connect(url) as flood:
                await flood.receive_json(timeout=10.0)
                for _ in range(FLOOD_CLOSE_MESSAGES + 50):
                    await flood.send_str('{"type": "stop"}')
                flooded = []
                async for message in flood:
                    if message.type == aiohttp.WSMsgType.TEXT:
                        flooded.append(json.loads(message.data))
                closed = flood.close_code
            async with session.ws_connect(url) as ws:  # still serving
                await ws.receive_json(timeout=10.0)
                await ws.send_str('{"type": "watch"}')
                watched = await _messages(ws, lambda m: m["type"] == "state")
        return {"refused": refused, "estop": estop, "flooded": flooded, "closed": [{"code": closed}],
                "watched": watched}

    console = console_for(free_tcp_endpoint(), tmp_path)
    with caplog.at_level("INFO", logger="rdcr.console"), ConsoleThread(console):
        result = asyncio.run(scenario(console.url.replace("http", "ws") + "ws"))
    assert "unknown request 'move' refused" in result["refused"][-1]["message"]
    assert not result["estop"][-1]["ok"] and "estop NOT confirmed" in result["estop"][-1]["message"]
    assert any("too many messages" in m.get("message", "") for m in result["flooded"])
    assert result["closed"][0]["code"] == 1008
    assert result["watched"][-1]["alarms"][0].startswith("coordinator not answering")
    log = caplog.text
    assert "refused from the page at 127.0.0.1: unknown request 'move'" in log and "kept flooding" in log


def test_rdcr_status_says_clock_health_in_words_and_not_the_running_move_as_not_ready(coordinator) -> None:
    service, _, _ = coordinator
    wait_for(lambda: all(t["clock_uncertainty_s"] for t in service.status()["trucks"]), 15.0, "synchronised trucks")
    status = service.status()
    status["move"] = {"move_id": "m1-x", "state": "running", "progress": 0.5, "duration_s": 4.0, "reason": ""}
    status["not_ready"] = ["move m1-x is still running; stop it first", "jog of t1/w1 running"]
    table = format_status(status)
    assert table.count("synchronised within") == 3 and "offset" not in table
    assert "move m1-x running 50 % of 4.0 s" in table
    assert "not ready to move: jog of t1/w1 running" in table and "still running" not in table
