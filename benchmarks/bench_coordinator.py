"""Coordinator request latency: a status request through the service vs a bare Zenoh echo, and plan latency.

    python -m benchmarks.bench_coordinator

Everything in one process over loopback Zenoh (the coordinator with no trucks, a client session):
the bare echo queryable is the baseline, so the ratio is the cost of our decoding, state gathering and
encoding relative to the transport. Plan latency is the planner's share of a move request.
"""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

from benchmarks.common import Row, format_table, write_results
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from coordinator.motion.planner import plan_move
from coordinator.service.coordinator import Coordinator
from coordinator.zenoh_session import free_tcp_endpoint, open_session
from firmware_host import wire as p
from firmware_host.wire.key_file import generate_key_file

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
REQUESTS = 300


def _median_s(call, count: int) -> float:
    samples = []
    for _ in range(count):
        start = time.perf_counter()
        call()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def _warm_up(call, timeout_s: float = 10.0) -> None:
    """Call until it succeeds (the client's routes to the queryables take a moment after connecting)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            call()
            return
        except (StopIteration, IndexError):
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


def main() -> None:
    """Measure and print the table; write results/coordinator.json."""
    robot, site = load_robot(EXAMPLES / "paper-triangle.toml"), load_site(EXAMPLES / "site-paper.toml")
    endpoint = free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as directory:
        keyring = generate_key_file(Path(directory) / "keys.toml", "bench")
        server = open_session(listen=[endpoint])
        client = open_session(connect=[endpoint])
        coordinator = Coordinator(server, site, robot, keyring, state_dir=directory)
        coordinator.start()
        echo_key = f"rdcr/{site.name}/bench/echo"
        echo = server.declare_queryable(echo_key, lambda query: query.reply(echo_key, query.payload))
        outbox = p.Outbox("bench")
        request_key = p.coordinator_request_key(site.name)
        status = outbox.pack(request_key, p.StatusRequest())

        def through_coordinator() -> None:
            replies = list(client.get(request_key, payload=status, timeout=5.0))
            assert p.unpack(replies[0].ok.payload, request_key, p.OperatorReply).body.ok

        def bare_echo() -> None:
            assert next(iter(client.get(echo_key, payload=status, timeout=5.0))).ok is not None

        for call in (through_coordinator, bare_echo):
            _warm_up(call)
        service_s = _median_s(through_coordinator, REQUESTS)
        echo_s = _median_s(bare_echo, REQUESTS)
        handle_s = _median_s(lambda: coordinator.handle(status), REQUESTS)
        plan_s = _median_s(lambda: plan_move(robot, (0.0, 0.0, 3.0), (1.0, 0.5, 3.0)), 20)
        echo.undeclare()
        coordinator.close()
        client.close()
        server.close()
    rows = [
        Row("status request round trip", "rdcr-coordinator", 1 / service_s, baseline="bare zenoh echo",
            baseline_rate_per_s=1 / echo_s, note=f"median {service_s * 1e3:.2f} ms vs {echo_s * 1e3:.2f} ms"),
        Row("status request", "Coordinator.handle (no transport)", 1 / handle_s,
            note=f"median {handle_s * 1e3:.2f} ms"),
        Row("plan a 1.1 m move", "plan_move", 1 / plan_s, note=f"median {plan_s * 1e3:.1f} ms"),
    ]
    print(format_table(rows, unit="requests/s"))
    write_results("coordinator", rows, extra={"requests": REQUESTS})


if __name__ == "__main__":
    main()
