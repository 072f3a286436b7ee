"""Fleet core speed: plan latency (target in -> first signed chunk out) and chunk encode/sign/verify rates.

Each operation is timed beside a baseline in the same process (best of several runs):

* plan: ``plan_move`` + ``plan_chunks`` + signing the first chunk, against ruckig's 1-DOF calculate and
  sampling alone (the ratio shows what the workspace, tension and winch checks cost); the latency itself
  is in the note, with the goal of staying under 100 ms for a 20 m move (an operator's "immediate").
* sign: packing a signed 50-sample chunk (header, envelope, HMAC) against msgpack of its body alone.
* verify: ``CommandVerifier.verify`` against plain ``unpack`` (the MAC, window and replay checks' share).
* playback: ``HermiteTrajectory.sample`` against the 1 kHz a control cycle needs (goal >= 100x headroom).

    python -m benchmarks.bench_fleet_core [--repeats N]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import msgspec
import numpy as np

from benchmarks.common import Row, best_time_s, format_table, write_results
from coordinator.model.robot import load_robot
from coordinator.motion.planner import PlannerConfig, plan_chunks, plan_move, sample_segments
from firmware_host.control.trajectory import HermiteTrajectory
from firmware_host.wire import CommandVerifier, Outbox, truck_key, unpack
from firmware_host.wire.key_file import Keyring

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "paper-triangle.toml"
START_M = np.array([0.0, 0.0, 2.0])
MOVES_M = {"2 m": np.array([1.2, 1.0, 3.2]), "20 m": np.array([-8.0, 4.0, 2.0])}
PLAN_LATENCY_GOAL_S = 0.100
CONTROL_RATE_HZ = 1000.0


def plan_rows(repeats: int) -> tuple[list[Row], dict[str, float]]:
    robot = load_robot(EXAMPLE)
    config = PlannerConfig()
    ring = Keyring({"bench": b"\x42" * 32}, "bench")
    outbox = Outbox("coordinator", keyring=ring)
    key = truck_key("bench", "t1", "command")
    rows, latencies = [], {}
    for name, target in MOVES_M.items():
        def first_chunk_out(target=target):
            plan = plan_move(robot, START_M, target, config)
            chunk = plan_chunks(plan, "t1/w1", "m1", 0.0)[0]
            return outbox.pack(key, chunk)

        waypoints = np.vstack([START_M, target])

        def ruckig_only(waypoints=waypoints):
            return sample_segments(waypoints, 0.0, config.limits, config.step_s)

        planned_s = best_time_s(first_chunk_out, repeats)
        baseline_s = best_time_s(ruckig_only, repeats)
        latencies[name] = planned_s
        met = "met" if planned_s <= PLAN_LATENCY_GOAL_S else "NOT met"
        rows.append(Row(f"plan {name} move -> first chunk", "checked plan + sign", 1 / planned_s,
                        baseline="ruckig + sampling only", baseline_rate_per_s=1 / baseline_s,
                        note=f"latency {planned_s * 1e3:.1f} ms (goal <= {PLAN_LATENCY_GOAL_S * 1e3:.0f} ms: {met})"))
    return rows, latencies


def message_rows(repeats: int) -> list[Row]:
    robot = load_robot(EXAMPLE)
    plan = plan_move(robot, START_M, MOVES_M["20 m"], PlannerConfig())
    chunks = plan_chunks(plan, "t1/w1", "m1", 0.0, samples_per_chunk=50)
    ring = Keyring({"bench": b"\x42" * 32}, "bench")
    key = truck_key("bench", "t1", "command")
    signed = Outbox("coordinator", keyring=ring)
    count = len(chunks)
    encoder = msgspec.msgpack.Encoder()

    def pack_signed():
        return [signed.pack(key, chunk) for chunk in chunks]

    def encode_body():
        return [encoder.encode(chunk) for chunk in chunks]

    payloads = pack_signed()
    sign_s, plain_s = best_time_s(pack_signed, repeats), best_time_s(encode_body, repeats)

    def verify_all():
        verifier = CommandVerifier(ring)
        return [verifier.verify(payload, key) for payload in payloads]

    def unpack_all():
        return [unpack(payload, key) for payload in payloads]

    verdicts = verify_all()
    assert all(verdict.accepted for verdict in verdicts)
    verify_s, unpack_s = best_time_s(verify_all, repeats), best_time_s(unpack_all, repeats)

    trajectory = HermiteTrajectory("m1")
    for chunk in chunks:
        trajectory.add(chunk.t0_s, chunk.step_s, chunk.lengths_m, chunk.rates_mps, chunk.final)
    times = np.linspace(trajectory.start_s, trajectory.end_s, 20_000).tolist()

    def playback():
        return [trajectory.sample(t) for t in times]

    playback_s = best_time_s(playback, repeats)
    size = len(payloads[0])
    return [
        Row("encode 50-sample chunk", "msgpack + HMAC-SHA256", count / sign_s, baseline="msgpack of the body alone",
            baseline_rate_per_s=count / plain_s, note=f"{size} bytes on the wire"),
        Row("decode 50-sample chunk", "CommandVerifier.verify", count / verify_s, baseline="unpack (no checks)",
            baseline_rate_per_s=count / unpack_s),
        Row("Hermite sample", "bisect + cubic", len(times) / playback_s, baseline="1 kHz control cycle",
            baseline_rate_per_s=CONTROL_RATE_HZ, goal_ratio=100.0),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    plan, latencies = plan_rows(args.repeats)
    rows = plan + message_rows(args.repeats)
    print(format_table(rows))
    path = write_results("fleet_core", rows, extra={"plan_latency_s": latencies})
    print(f"\nwritten {path}")


if __name__ == "__main__":
    main()
