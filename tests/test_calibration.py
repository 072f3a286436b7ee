"""Ground-point calibration: exact recovery, noisy statistics, priors, outliers, degenerate input, design."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from helpers.calibration import PAPER_POINTS_M, synthetic, true_virtual

from coordinator.calibration.design import candidate_points
from coordinator.calibration.ground import CalibrationRefusal, GroundProblem, calibrate_ground, pole_top_prior
from coordinator.calibration.workflow import calibrate_from_ground, suggest_ground_points
from coordinator.errors import InputError
from coordinator.model.robot import PolePrior, Robot, load_robot, parse_robot, robot_to_dict
from coordinator.model.statics import equilibrium_feasible

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _with_priors(robot: Robot, tops_m: np.ndarray, base_sigma_m: float = 0.05, height_sigma_m: float = 0.01) -> Robot:
    pairs = tuple(
        dataclasses.replace(pair, pole=PolePrior(base_m=(float(t[0]), float(t[1]), 0.0), base_sigma_m=base_sigma_m,
                                                 top_height_m=float(t[2]), top_height_sigma_m=height_sigma_m))
        for pair, t in zip(robot.pairs, tops_m, strict=True)
    )
    return dataclasses.replace(robot, pairs=pairs)


def _pole_tops(robot: Robot, virtual_m: np.ndarray) -> np.ndarray:
    return virtual_m + robot.attachments_m.mean(axis=1)


def test_three_points_is_the_papers_three_spheres_exact(paper_robot: Robot) -> None:
    result = calibrate_ground(paper_robot, synthetic(paper_robot, PAPER_POINTS_M[:3]))
    assert result.method == "three-sphere" and result.dof == 0
    truth = true_virtual(paper_robot)
    assert np.abs(result.robot.virtual_pulleys_m - truth).max() < 1e-6  # sub-micrometre
    # The real pulleys follow from the attachment vectors: still a parallelogram.
    pulleys = result.robot.pulleys_m
    assert np.allclose(pulleys - paper_robot.attachments_m, truth[:, None, :], atol=1e-6)
    assert all(np.all(np.isfinite(pole.bound_sigma_m)) for pole in result.poles)


@pytest.mark.parametrize("count", [3, 4, 6])
def test_least_squares_exact_with_priors_on_noise_free_data(paper_robot: Robot, count: int) -> None:
    truth = true_virtual(paper_robot)
    robot = _with_priors(paper_robot, _pole_tops(paper_robot, truth))
    result = calibrate_ground(robot, synthetic(paper_robot, PAPER_POINTS_M[:count]))
    assert result.method == "least-squares"
    assert np.abs(result.robot.virtual_pulleys_m - truth).max() < 1e-6
    assert result.chi_square < 1e-9
    assert result.robot.pairs[0].pole == robot.pairs[0].pole  # priors carried into the output
    assert not result.outliers


def test_self_calibration_four_pairs_exact_and_better(square_robot: Robot) -> None:
    rng = np.random.default_rng(4)
    poses = np.c_[rng.uniform(-10, 10, (12, 2)), rng.uniform(1.0, 6.0, 12)]
    marks = np.r_[PAPER_POINTS_M[:3], poses]
    surveyed = [True] * 3 + [False] * len(poses)
    exact = calibrate_ground(square_robot, synthetic(square_robot, marks, surveyed=surveyed))
    assert exact.method == "self-calibration"
    assert np.abs(exact.robot.virtual_pulleys_m - true_virtual(square_robot)).max() < 1e-6
    surveyed_only = calibrate_ground(square_robot, synthetic(square_robot, PAPER_POINTS_M[:3]))
    assert exact.worst.sigma_3d_m < 0.85 * surveyed_only.worst.sigma_3d_m


def test_unsurveyed_poses_ignored_with_three_pairs(paper_robot: Robot) -> None:
    marks = np.r_[PAPER_POINTS_M[:4], [[0.0, 0.0, 3.0]]]
    result = calibrate_ground(paper_robot, synthetic(paper_robot, marks, surveyed=[True] * 4 + [False]))
    assert "ignored unsurveyed pose(s) g5" in result.warnings[0]
    assert len(result.points) == 4


@pytest.mark.timeout(60)
def test_noisy_errors_match_the_bound_and_the_reported_sigma(paper_robot: Robot) -> None:
    rng = np.random.default_rng(11)
    truth = true_virtual(paper_robot)
    tops = _pole_tops(paper_robot, truth)
    squared, nees = [], []
    for _ in range(30):
        prior_tops = tops + np.c_[rng.normal(0, 0.05, (3, 2)), rng.normal(0, 0.01, 3)]
        robot = _with_priors(paper_robot, prior_tops)
        result = calibrate_ground(robot, synthetic(paper_robot, PAPER_POINTS_M, rng=rng))
        for pole, top in zip(result.poles, tops, strict=True):
            error = pole.pole_top_m - top
            squared.append(error @ error)
            nees.append(error @ np.linalg.solve(pole.covariance_m2, error) / 3)
    priors = [pole_top_prior(pair) for pair in _with_priors(paper_robot, tops).pairs]
    problem = GroundProblem(paper_robot, list(synthetic(paper_robot, PAPER_POINTS_M).points), priors)
    bound = problem.pole_top_covariance(problem.theta(truth, PAPER_POINTS_M))
    bound_rms = math.sqrt(np.mean([np.trace(c) for c in bound]))
    rms = math.sqrt(np.mean(squared))
    assert 0.75 < rms / bound_rms < 1.3, (rms, bound_rms)
    assert 0.6 < np.mean(nees) < 1.4


def test_height_prior_shrinks_the_vertical_bound(paper_robot: Robot) -> None:
    measurements = synthetic(paper_robot, PAPER_POINTS_M)
    plain = calibrate_ground(paper_robot, measurements)
    robot = dataclasses.replace(
        paper_robot,
        pairs=tuple(dataclasses.replace(p, pole=PolePrior(top_height_m=10.0, top_height_sigma_m=0.01))
                    for p in paper_robot.pairs),
    )
    fused = calibrate_ground(robot, measurements)
    for a, b in zip(plain.poles, fused.poles, strict=True):
        assert b.bound_sigma_m[2] < 0.6 * a.bound_sigma_m[2]
    assert calibrate_ground(robot, measurements, use_priors=False).method == "least-squares"


def test_outlier_is_named_and_can_be_dropped(paper_robot: Robot) -> None:
    rng = np.random.default_rng(5)
    measurements = synthetic(paper_robot, PAPER_POINTS_M, rng=rng)
    points = list(measurements.points)
    bad = points[3]
    points[3] = dataclasses.replace(bad, lengths_m={**bad.lengths_m, "t2/w1": bad.lengths_m["t2/w1"] + 0.03})
    corrupted = dataclasses.replace(measurements, points=tuple(points))
    result = calibrate_from_ground(paper_robot, corrupted)
    assert result.outliers == ["g4"]
    assert any("--drop g4" in warning for warning in result.warnings)
    assert any("stated sigmas" in warning for warning in result.warnings)
    cleaned = calibrate_from_ground(paper_robot, corrupted, drop=["g4"])
    assert not cleaned.outliers and len(cleaned.points) == 5
    assert np.abs(cleaned.robot.virtual_pulleys_m - true_virtual(paper_robot)).max() < 0.1
    with pytest.raises(InputError, match="no point named g9"):
        calibrate_from_ground(paper_robot, corrupted, drop=["g9"])


def test_badly_placed_points_warn_with_the_inflation(paper_robot: Robot) -> None:
    clustered = np.array([[0.0, -10.0, 0.0], [1.0, -9.0, 0.0], [0.5, -8.0, 0.0], [-1.0, -9.5, 0.0]])
    result = calibrate_from_ground(paper_robot, synthetic(paper_robot, clustered))
    message = next(w for w in result.warnings if "badly placed" in w)
    ratio = float(message.split(" is ")[1].split("x")[0])
    assert ratio > 3.0 and "t3/w1" in message
    assert not any("badly placed" in w for w in calibrate_from_ground(
        paper_robot, synthetic(paper_robot, PAPER_POINTS_M)).warnings)


@pytest.mark.parametrize(
    ("marks", "message"),
    [
        (PAPER_POINTS_M[:2], "2 surveyed ground point"),
        (np.array([[0.0, -10.0, 0.0], [0.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 8.0, 0.0]]), "nearly collinear"),
    ],
)
def test_degenerate_point_sets_are_refused(paper_robot: Robot, marks: np.ndarray, message: str) -> None:
    with pytest.raises(CalibrationRefusal, match=message):
        calibrate_ground(paper_robot, synthetic(paper_robot, marks))


def test_inconsistent_lengths_are_refused(paper_robot: Robot) -> None:
    measurements = synthetic(paper_robot, PAPER_POINTS_M[:3])
    point = measurements.points[0]
    broken = dataclasses.replace(point, lengths_m={**point.lengths_m, "t1/w1": point.lengths_m["t1/w1"] - 15.0})
    with pytest.raises(CalibrationRefusal, match=r"t1/w1: the spheres around g1, g2, g3 do not meet"):
        calibrate_ground(paper_robot, dataclasses.replace(measurements, points=(broken, *measurements.points[1:])))


def test_unsurveyed_only_leaves_the_frame_undetermined(square_robot: Robot) -> None:
    poses = np.array([[x, y, 3.0] for x in (-5.0, 0.0, 5.0) for y in (-5.0, 5.0)])
    with pytest.raises(CalibrationRefusal, match="at least 3"):
        calibrate_ground(square_robot, synthetic(square_robot, poses, surveyed=[False] * len(poses)))


def test_measurements_must_fit_the_robot(paper_robot: Robot, square_robot: Robot) -> None:
    with pytest.raises(InputError, match="missing t4/w1"):
        calibrate_ground(square_robot, dataclasses.replace(synthetic(paper_robot, PAPER_POINTS_M), robot_name=None))
    with pytest.raises(InputError, match="taken with robot 'paper-triangle'"):
        calibrate_ground(square_robot, synthetic(paper_robot, PAPER_POINTS_M))


def test_pole_prior_value_needs_its_sigma() -> None:
    data = robot_to_dict(load_robot(EXAMPLES / "paper-triangle.toml"))
    data["pair"][1]["pole"] = {"base_m": [25.0, -14.4, 0.0]}
    with pytest.raises(InputError, match=r"pair 2 \(t2/w1\)\.pole: 'base_m' is given without 'base_sigma_m'"):
        parse_robot(data, source="r.toml")
    data["pair"][1]["pole"] = {"heading_sigma_deg": 1.0}
    with pytest.raises(InputError, match="'heading_sigma_deg' is given without 'heading_deg'"):
        parse_robot(data, source="r.toml")
    robot = load_robot(EXAMPLES / "paper-triangle-poles.toml")
    prior = pole_top_prior(robot.pairs[2])
    assert np.allclose(prior.mean_m, [0.0, 28.868, 10.0]) and prior.sigma_m[2] == pytest.approx(math.hypot(0.05, 0.01))


def test_suggestions_are_reachable_and_shrink_the_worst_bound(paper_robot: Robot) -> None:
    first = suggest_ground_points(paper_robot, None, count=4)
    positions = np.array([p.position_m for p in first.points])
    assert equilibrium_feasible(paper_robot, positions).all()
    assert first.points[-1].worst_sigma_after_m < 0.06
    measured = synthetic(paper_robot, positions)
    more = suggest_ground_points(paper_robot, measured, count=2)
    assert more.current_worst_sigma_m == pytest.approx(first.points[-1].worst_sigma_after_m, rel=0.05)
    assert more.points[0].worst_sigma_after_m < more.current_worst_sigma_m
    assert more.points[1].worst_sigma_after_m <= more.points[0].worst_sigma_after_m
    with pytest.raises(InputError, match="count must be >= 1"):
        suggest_ground_points(paper_robot, None, count=0)
    with pytest.raises(InputError, match="no candidate"):
        suggest_ground_points(paper_robot, None, candidates_m=candidate_points(
            paper_robot, region_m=np.array([[100.0, 100.0], [110.0, 100.0], [100.0, 110.0]])))


def test_a_wrong_pole_prior_is_named(paper_robot: Robot) -> None:
    truth = true_virtual(paper_robot)
    tops = _pole_tops(paper_robot, truth)
    tops[1, 2] += 0.25  # the crew read 10.25 m off the pole's sensor for t2
    robot = _with_priors(paper_robot, tops, base_sigma_m=0.01)
    result = calibrate_ground(robot, synthetic(paper_robot, PAPER_POINTS_M))
    message = next(w for w in result.warnings if "pole prior" in w)
    assert "t2/w1" in message and "z -" in message
    assert not any("t1/w1" in w and "pole prior" in w for w in result.warnings)


def _offset(measurements, offsets_m: np.ndarray):
    return dataclasses.replace(measurements, points=tuple(
        dataclasses.replace(p, lengths_m={k: v + o for (k, v), o in zip(p.lengths_m.items(), offsets_m, strict=True)})
        for p in measurements.points))


def test_length_offsets_fitted_exactly_when_asked(paper_robot: Robot, square_robot: Robot) -> None:
    truth = true_virtual(paper_robot)
    robot = _with_priors(paper_robot, _pole_tops(paper_robot, truth))
    offsets = np.array([0.02, -0.015, 0.01])
    measurements = _offset(synthetic(paper_robot, PAPER_POINTS_M), offsets)
    fitted = calibrate_ground(robot, measurements, fit_length_offsets=True)
    assert np.allclose(list(fitted.length_offsets_m.values()), offsets, atol=1e-6)
    assert np.abs(fitted.robot.virtual_pulleys_m - truth).max() < 1e-6
    assert all(sigma > 0 for sigma in fitted.length_offset_sigma_m.values())
    # Not fitted, the offsets hide in the pole tops (by more than a centimetre here).
    plain = calibrate_ground(robot, measurements)
    assert plain.length_offsets_m is None and np.abs(plain.robot.virtual_pulleys_m - truth).max() > 0.01
    # Three points without priors cannot separate an offset from a pole top.
    with pytest.raises(CalibrationRefusal, match="length offset"):
        calibrate_ground(paper_robot, synthetic(paper_robot, PAPER_POINTS_M[:3]), fit_length_offsets=True)
