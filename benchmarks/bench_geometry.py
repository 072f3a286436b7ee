"""Geometry speed: inverse and forward kinematics and the equilibrium check, each against a naive baseline.

    python -m benchmarks.bench_geometry [--poses 500000] [--loop-poses 20000] [--repeats 5]

Every rate is poses per second, the best of ``--repeats`` runs, measured in this process with its
baseline runs interleaved (same machine load). IK and FK run on poses inside the static-equilibrium
workspace; the equilibrium check on poses spread over the pulleys' footprint (inside and outside).
Python-loop baselines run on ``--loop-poses`` poses and are scaled to a rate (a loop's cost is
linear in its length). Each row also checks that the method and its baseline agree.
Goals: equilibrium check >= 5x the batched ``np.linalg.solve`` of the 6x6 balances built with
``structure_matrix``; 3-pair FK >= 50x a Python loop of the closed form (in plain floats, the
fastest per-pose loop; a loop calling ``trilaterate`` per pose is shown too).
"""

from __future__ import annotations

import argparse
import math
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from benchmarks.common import Row, format_table, interleaved_best_s, write_results
from coordinator.model.kinematics import forward_kinematics, inverse_kinematics, trilaterate
from coordinator.model.robot import GRAVITY_MPS2, Robot, load_robot
from coordinator.model.statics import equilibrium_feasible, structure_matrix

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _poses(robot: Robot, count: int, seed: int) -> np.ndarray:
    """Random control points over the pulleys' footprint, 0 to 9 m high (inside and outside the SEW)."""
    rng = np.random.default_rng(seed)
    corners = robot.virtual_pulleys_m[:, :2]
    return np.column_stack([
        rng.uniform(corners[:, 0].min(), corners[:, 0].max(), count),
        rng.uniform(corners[:, 1].min(), corners[:, 1].max(), count),
        rng.uniform(0.0, 9.0, count),
    ])


def _sew_poses(robot: Robot, count: int, seed: int) -> np.ndarray:
    """``count`` random control points inside the static-equilibrium workspace (rejection sampling)."""
    found, total, round_ = [], 0, 0
    while total < count:
        candidates = _poses(robot, 2 * count, seed + 1000 * round_)
        found.append(candidates[equilibrium_feasible(robot, candidates)])
        total += len(found[-1])
        round_ += 1
    return np.concatenate(found)[:count]


def _loop(function: Callable[[int], object], count: int) -> Callable[[], None]:
    """A baseline run: ``function(index)`` called once per pose for ``count`` poses."""
    return lambda: [function(index) for index in range(count)]


def _scalar_trilaterate(centres: list[list[float]], radii: list[float]) -> tuple[float, float, float]:
    """The three-sphere closed form in plain Python floats: the strongest per-pose loop baseline."""
    (x1, y1, z1), (x2, y2, z2), (x3, y3, z3) = centres
    r1, r2, r3 = radii
    ex = (x2 - x1, y2 - y1, z2 - z1)
    d = math.sqrt(ex[0] ** 2 + ex[1] ** 2 + ex[2] ** 2)
    ex = (ex[0] / d, ex[1] / d, ex[2] / d)
    d13 = (x3 - x1, y3 - y1, z3 - z1)
    i = ex[0] * d13[0] + ex[1] * d13[1] + ex[2] * d13[2]
    ey = (d13[0] - i * ex[0], d13[1] - i * ex[1], d13[2] - i * ex[2])
    j = math.sqrt(ey[0] ** 2 + ey[1] ** 2 + ey[2] ** 2)
    ey = (ey[0] / j, ey[1] / j, ey[2] / j)
    ez = (ex[1] * ey[2] - ex[2] * ey[1], ex[2] * ey[0] - ex[0] * ey[2], ex[0] * ey[1] - ex[1] * ey[0])
    x = (r1 * r1 - r2 * r2 + d * d) / (2 * d)
    y = (r1 * r1 - r3 * r3 + i * i + j * j) / (2 * j) - i * x / j
    z = -math.copysign(math.sqrt(max(r1 * r1 - x * x - y * y, 0.0)), ez[2])  # the lower root
    return tuple(c + x * a + y * b + z * e for c, a, b, e in zip((x1, y1, z1), ex, ey, ez, strict=True))


def bench_inverse(robot: Robot, poses: np.ndarray, loop_count: int, repeats: int) -> Row:
    times = interleaved_best_s({
        "batched": lambda: inverse_kinematics(robot, poses),
        "loop": _loop(lambda k: inverse_kinematics(robot, poses[k]), loop_count),
    }, repeats)
    rate, base = len(poses) / times["batched"], loop_count / times["loop"]
    looped = np.array([inverse_kinematics(robot, poses[k])[0] for k in range(100)])
    assert np.allclose(looped, inverse_kinematics(robot, poses[:100]), atol=1e-12)
    return Row("inverse kinematics (3 pairs)", "batched", rate, "per-pose call loop", base,
               note=f"loop on {loop_count:,} poses, scaled")


def bench_forward(robot: Robot, inside: np.ndarray, loop_count: int, repeats: int) -> list[Row]:
    lengths = inverse_kinematics(robot, inside)
    error_m = float(np.max(np.abs(forward_kinematics(robot, lengths).position_m - inside)))
    centres = robot.virtual_pulleys_m
    centres_list, lengths_list = centres.tolist(), lengths[:loop_count].tolist()
    times = interleaved_best_s({
        "batched": lambda: forward_kinematics(robot, lengths),
        "scalar": _loop(lambda k: _scalar_trilaterate(centres_list, lengths_list[k]), loop_count),
        "trilaterate": _loop(lambda k: trilaterate(centres, lengths[k]), loop_count),
    }, repeats)
    rate = len(lengths) / times["batched"]
    scalar, base = loop_count / times["scalar"], loop_count / times["trilaterate"]
    scalar_error_m = max(
        float(np.max(np.abs(np.array(_scalar_trilaterate(centres_list, lengths_list[k])) - inside[k])))
        for k in range(100)
    )
    note = f"{len(lengths):,} SEW poses; round-trip error {error_m:.1e} m; loops on {loop_count:,} poses, scaled"
    return [
        Row("forward kinematics (3 pairs)", "batched", rate, "plain-float closed form loop", scalar, goal_ratio=50,
            note=note),
        Row("forward kinematics (3 pairs)", "batched", rate, "trilaterate() per pose", base,
            note=f"plain-float loop round-trip error {scalar_error_m:.1e} m; numpy per call dominates this loop"),
    ]


def bench_equilibrium(robot: Robot, poses: np.ndarray, repeats: int) -> list[Row]:
    weight = robot.platform.mass_kg * GRAVITY_MPS2
    rhs = np.concatenate([[0.0, 0.0, weight], np.cross(robot.platform.com_m, [0.0, 0.0, weight])])

    def baseline() -> np.ndarray:
        matrices = structure_matrix(robot, poses)
        tensions = np.linalg.solve(matrices, np.broadcast_to(rhs, (len(poses), 6))[:, :, None])
        return np.all(tensions[:, :, 0] >= -1e-6, axis=1)

    matrices = structure_matrix(robot, poses)
    stacked_rhs = np.broadcast_to(rhs, (len(poses), 6))[:, :, None]
    times = interleaved_best_s({
        "closed form": lambda: equilibrium_feasible(robot, poses),
        "baseline": baseline,
        "solve only": lambda: np.linalg.solve(matrices, stacked_rhs),
    }, repeats)
    rate, base, solve_only = (len(poses) / times[name] for name in ("closed form", "baseline", "solve only"))
    disagree = int(np.sum(baseline() != equilibrium_feasible(robot, poses)))
    share = float(equilibrium_feasible(robot, poses).mean())
    return [
        Row("equilibrium check (3 pairs)", "closed form", rate, "structure_matrix + batched solve", base,
            goal_ratio=5, note=f"{share:.0%} of poses feasible; {disagree} disagreements with the baseline"),
        Row("equilibrium check (3 pairs)", "closed form", rate, "batched solve only (prebuilt)", solve_only,
            note="the solve alone, matrices built outside the timing: a lower bound of any solve-based check"),
    ]


def bench_four_pairs(robot: Robot, poses: np.ndarray, loop_count: int, repeats: int) -> list[Row]:
    from scipy.optimize import linprog

    weight = robot.platform.mass_kg * GRAVITY_MPS2
    rhs = np.concatenate([[0.0, 0.0, weight], np.cross(robot.platform.com_m, [0.0, 0.0, weight])])
    matrices = structure_matrix(robot, poses[:loop_count])

    def lp_feasible(k: int) -> bool:
        return linprog(np.zeros(8), A_eq=matrices[k], b_eq=rhs, bounds=[(0, None)] * 8, method="highs").status == 0

    times = interleaved_best_s({
        "vertices": lambda: equilibrium_feasible(robot, poses),
        "linprog": _loop(lp_feasible, loop_count),
    }, 1)
    rate, base = len(poses) / times["vertices"], loop_count / times["linprog"]
    disagree = sum(lp_feasible(k) != bool(equilibrium_feasible(robot, poses[k])[0]) for k in range(loop_count))
    inside = _sew_poses(robot, len(poses), seed=3)
    lengths = inverse_kinematics(robot, inside)
    times = interleaved_best_s({
        "batched": lambda: forward_kinematics(robot, lengths),
        "loop": _loop(lambda k: forward_kinematics(robot, lengths[k]), loop_count),
    }, repeats)
    fk_rate, fk_base = len(lengths) / times["batched"], loop_count / times["loop"]
    return [
        Row("equilibrium check (4 pairs)", "QR + null-space vertices", rate, "linprog per pose", base,
            note=f"LP loop on {loop_count:,} poses, scaled; {disagree} disagreements"),
        Row("forward kinematics (4 pairs)", "batched Gauss-Newton", fk_rate, "per-pose call loop", fk_base,
            note=f"{len(lengths):,} SEW poses; loop on {loop_count:,} poses, scaled"),
    ]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--poses", type=int, default=500_000, help="poses per batched run (default 500,000)")
    parser.add_argument("--loop-poses", type=int, default=20_000, help="poses per Python-loop baseline")
    parser.add_argument("--four-pair-poses", type=int, default=100_000, help="poses for the 4-pair rows")
    parser.add_argument("--repeats", type=int, default=5, help="runs per measurement; the best counts")
    args = parser.parse_args(argv)
    paper = load_robot(EXAMPLES / "paper-triangle.toml")
    square = load_robot(EXAMPLES / "square-4pair.toml")
    started = time.perf_counter()
    inside = _sew_poses(paper, args.poses, seed=1)
    rows = [bench_inverse(paper, inside, args.loop_poses, args.repeats)]
    rows += bench_forward(paper, inside, args.loop_poses, args.repeats)
    rows += bench_equilibrium(paper, _poses(paper, args.poses, seed=2), args.repeats)
    rows += bench_four_pairs(square, _poses(square, args.four_pair_poses, seed=4), min(args.loop_poses, 2000),
                             args.repeats)
    print(format_table(rows, unit="poses/s"))
    path = write_results("geometry", rows, {"poses": args.poses, "loop_poses": args.loop_poses,
                                            "repeats": args.repeats, "wall_s": time.perf_counter() - started})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
