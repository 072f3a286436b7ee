"""The cable model of the coordinator (#14): drum lengths corrected for stretch and sag, checked against an
independent model (a chain of elastic links at rest, by energy minimisation), and the workspace it cuts."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from helpers.calibration import PAPER_POINTS_M, true_virtual
from helpers.geometry import example_data
from scipy.optimize import fsolve
from scipy.spatial.transform import Rotation

from coordinator.calibration.ground import calibrate_ground
from coordinator.calibration.measurements import GroundPoint, Measurements
from coordinator.cli.main import run
from coordinator.errors import InputError
from coordinator.model.catenary import CableState, cable_states, drum_lengths_m, position_from_drum_lengths_m
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.robot import Robot, parse_robot, save_robot
from coordinator.model.workspace import feasible_points
from coordinator.motion.planner import MotionLimits, PathRefusal, PlannerConfig, plan_move

POSES = np.array([[0.0, 0.0, 5.0], [0.0, 0.0, 1.0], [0.0, 10.0, 3.0], [8.0, -5.0, 2.0]])


def _robot(rope: str = "steel-6x19-6.4mm", **override: float) -> Robot:
    data = example_data("paper-triangle")
    data["cable"] = {"rope": rope, **override}
    return parse_robot(data, "paper-triangle with a rope")


def _chain(bottom_m: np.ndarray, top_m: np.ndarray, unstrained_m: float, robot: Robot, links: int = 400
           ) -> tuple[np.ndarray, np.ndarray]:
    """A hanging chain of elastic links (unstrained length; the rope's EA; its weight lumped at the joints)
    between fixed ends, shot link by link from the bottom: the force it pulls its bottom end with (3,)
    and each link's tension (links,)."""
    rope = robot.cable
    assert rope is not None
    rest_m, joint_n = unstrained_m / links, rope.weight_n_per_m * unstrained_m / links
    chord = top_m - bottom_m
    span, height = float(np.linalg.norm(chord[:2])), float(chord[2])

    def tensions(force: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tension_z = force[1] + joint_n * np.arange(links)  # each joint above carries its weight
        return tension_z, np.hypot(force[0], tension_z)

    def miss(force: np.ndarray) -> np.ndarray:
        tension_z, tension = tensions(force)
        stretched = rest_m * (1.0 + tension / rope.axial_stiffness_n)
        return np.array([np.sum(stretched * force[0] / tension) - span,
                         np.sum(stretched * tension_z / tension) - height])

    guess = robot.weight_n / 3.0 * np.array([span, height]) / np.hypot(span, height)
    force = fsolve(miss, guess, xtol=1e-13)
    assert np.max(np.abs(miss(force))) < 1e-8
    return np.array([*(force[0] * chord[:2] / span), force[1]]), tensions(force)[1]


def _edge_poses(robot: Robot, inset_m: float = 1.5, height_m: float = 5.0) -> np.ndarray:
    """(3, 3) poses inset_m inside the workspace's edge along rays from the centre towards each truck's pair
    (the edge bisected with the workspace's own test), at height_m."""
    centre = robot.workspace_centre_m()
    centre[2] = height_m
    poses = []
    for pulley in robot.virtual_pulleys_m:
        direction = np.array([*(pulley[:2] - centre[:2]), 0.0])
        direction /= np.linalg.norm(direction)
        inside, outside = 0.0, 60.0
        while outside - inside > 0.01:
            middle = (inside + outside) / 2.0
            inside, outside = (middle, outside) if feasible_points(robot, centre + middle * direction)[0] else (
                inside, middle)
        poses.append(centre + (inside - inset_m) * direction)
    return np.array(poses)


@pytest.mark.parametrize("rope", ["steel-6x19-6.4mm", "dyneema-sk78-4.8mm"])
def test_each_real_cable_at_the_drum_length_balances_the_tilted_platform_by_an_independent_chain_model(
        rope: str) -> None:
    """Every real cable, at its pair's drum length between its own pulley and its attachment on the platform
    turned by the model's rotation, pulls as an energy-minimising chain of links says; the pulls balance the
    weight's force and moment about P to 0.5 % of the weight (times the attachments' radius), at the test
    poses and 1.5 m inside the workspace's edge, where a pair's two cables differ most."""
    robot = _robot(rope)
    poses = np.vstack([POSES, _edge_poses(robot)])
    state = cable_states(robot, poses)
    assert np.all(state.solved)
    radius_m = float(np.max(np.linalg.norm(robot.attachments_m, axis=2)))
    gravity = np.array([0.0, 0.0, -robot.weight_n])
    for pose, lengths, rotation_rad in zip(poses, state.unstrained_length_m, state.rotation_rad, strict=True):
        turn = Rotation.from_rotvec(rotation_rad).as_matrix()
        force, moment = gravity.copy(), np.cross(turn @ robot.platform.com_m, gravity)
        for pulleys, attachments, length in zip(robot.pulleys_m, robot.attachments_m, lengths, strict=True):
            for pulley, attachment in zip(pulleys, attachments, strict=True):
                pull = _chain(pose + turn @ attachment, pulley, length, robot)[0]
                force += pull
                moment += np.cross(turn @ attachment, pull)
        np.testing.assert_allclose(force, 0.0, atol=0.005 * robot.weight_n)
        np.testing.assert_allclose(moment, 0.0, atol=0.005 * robot.weight_n * radius_m)
    assert np.degrees(np.max(np.linalg.norm(state.rotation_rad[len(POSES):], axis=1))) > 1.0  # the tilt is real


def test_steel_sags_a_quarter_metre_at_the_centre_and_dyneema_much_less() -> None:
    """Mid-span sag of a taut cable is w L^2 cos(theta) / (8 T) to first order (T the mid-span tension)."""
    for rope, expected_m in (("steel-6x19-6.4mm", (0.2, 0.3)), ("dyneema-sk78-4.8mm", (0.015, 0.03))):
        robot = _robot(rope)
        state = cable_states(robot, POSES[:1])
        chord = robot.virtual_pulleys_m[0] - POSES[0]
        cos_theta = np.linalg.norm(chord[:2]) / np.linalg.norm(chord)
        tension = (state.tension_at_platform_n[0, 0] + state.tension_at_pulley_n[0, 0]) / 2.0
        parabolic = robot.cable.weight_n_per_m * state.chord_m[0, 0] ** 2 * cos_theta / (8.0 * tension)
        assert state.sag_m[0, 0] == pytest.approx(parabolic, rel=0.02)
        assert expected_m[0] < state.sag_m[0, 0] < expected_m[1]


def _real_chords_m(robot: Robot, state: CableState) -> np.ndarray:
    """(N, n, 2) each real cable's chord at POSES, its attachment turned with the platform."""
    turns = Rotation.from_rotvec(state.rotation_rad).as_matrix()
    attachments = POSES[:, None, None, :] + np.einsum("kab,ijb->kija", turns, robot.attachments_m)
    return np.linalg.norm(robot.pulleys_m[None] - attachments, axis=3)


def test_stretch_shortens_and_sag_lengthens_the_drum_length() -> None:
    robot = _robot()
    stiff_light = _robot(axial_stiffness_n=1e10, linear_mass_kg_per_m=1e-6)
    np.testing.assert_allclose(drum_lengths_m(stiff_light, POSES), inverse_kinematics(stiff_light, POSES),
                               atol=1e-6)
    weightless = cable_states(_robot(linear_mass_kg_per_m=1e-6), POSES)
    stretch = weightless.tension_at_platform_n / 1.55e6 * weightless.unstrained_length_m
    np.testing.assert_allclose(_real_chords_m(robot, weightless).mean(axis=2) - weightless.unstrained_length_m,
                               stretch, rtol=1e-3)
    stiff = cable_states(_robot(axial_stiffness_n=1e10), POSES)
    # sag alone needs more cable than either of the pair's chords
    assert np.all(stiff.unstrained_length_m > _real_chords_m(robot, stiff).max(axis=2))


def test_ideal_cables_have_the_chords_and_the_model_inverts() -> None:
    ideal = parse_robot(example_data("paper-triangle"), "ideal")
    np.testing.assert_array_equal(drum_lengths_m(ideal, POSES), inverse_kinematics(ideal, POSES))
    robot = _robot()
    back = position_from_drum_lengths_m(robot, drum_lengths_m(robot, POSES))
    np.testing.assert_allclose(back, POSES, atol=1e-8)


def test_the_planner_commands_drum_lengths_and_refuses_a_target_where_cables_sag_too_much() -> None:
    robot = _robot(max_sag_ratio=0.03)
    config = PlannerConfig(limits=MotionLimits(speed_mps=0.5, accel_mps2=0.4, jerk_mps3=1.5))
    plan = plan_move(robot, [0.0, 0.0, 2.0], [3.0, 2.0, 4.0], config)
    accelerations = np.gradient(plan.velocity_mps, plan.step_s, axis=0)
    # The drum lengths hold the platform under its weight and the force that accelerates it along the path.
    np.testing.assert_allclose(plan.lengths_m, cable_states(robot, plan.position_m, accelerations)
                               .unstrained_length_m, atol=1e-4)
    at_rest = np.linalg.norm(accelerations, axis=1) < 1e-9
    np.testing.assert_allclose(plan.lengths_m[at_rest], drum_lengths_m(robot, plan.position_m[at_rest]), atol=1e-9)
    static = drum_lengths_m(robot, plan.position_m)
    assert np.max(np.abs(plan.lengths_m - static)) > 10 * 1e-4  # the acceleration's share is not noise
    np.testing.assert_allclose(plan.rates_mps[1:-1], np.gradient(plan.lengths_m, plan.step_s, axis=0)[1:-1],
                               atol=2e-3)
    with pytest.raises(PathRefusal) as refusal:
        plan_move(robot, [0.0, 0.0, 2.0], [10.0, 0.0, 3.0], config)
    assert refusal.value.cause == "cable_sag" and refusal.value.pair == "t1/w1"
    assert "of the span, limit 0.03 for rope steel-6x19-6.4mm" in str(refusal.value)


def test_the_lowest_and_highest_tensions_are_the_chains_least_and_greatest() -> None:
    """Along the independent chains of a pair's two real cables at the model's length and tilt, the least link
    tension is the model's lowest, the greatest its tension at the pulley, and their pulls at the pulleys sum
    to the winch's (the window, the working load and the estimator's check are against them)."""
    robot = _robot()
    state = cable_states(robot, POSES)
    for k, pose in enumerate(POSES):
        turn = Rotation.from_rotvec(state.rotation_rad[k]).as_matrix()
        for i, (pulleys, attachments) in enumerate(zip(robot.pulleys_m, robot.attachments_m, strict=True)):
            tensions = [_chain(pose + turn @ attachment, pulley, state.unstrained_length_m[k, i], robot)[1]
                        for pulley, attachment in zip(pulleys, attachments, strict=True)]
            assert min(t.min() for t in tensions) == pytest.approx(state.lowest_tension_n[k, i], rel=2e-3)
            assert max(t.max() for t in tensions) == pytest.approx(state.tension_at_pulley_n[k, i], rel=2e-3)
            assert sum(t[-1] for t in tensions) == pytest.approx(state.pair_tension_at_pulley_n[k, i], rel=2e-3)


def test_ground_calibration_takes_the_drum_readings_of_a_sagging_rope_to_their_chords() -> None:
    """Readings made by the rope's drums (unstrained lengths of the true site) calibrate the pole tops to a
    millimetre with the rope in the model; read as chords they would be off by centimetres."""
    robot = _robot()
    true_robot = robot.with_pulleys(true_virtual(robot)[:, None, :] + robot.attachments_m)
    points = []
    for k, mark in enumerate(PAPER_POINTS_M + np.array([0.0, 0.0, 1.0])):
        lengths = drum_lengths_m(true_robot, mark)[0]
        points.append(GroundPoint(f"g{k + 1}", dict(zip(robot.keys, lengths.tolist(), strict=True)), 1e-3, mark,
                                  np.full(3, 5e-3)))
    measurements = Measurements(tuple(points), robot.name)
    error_m = calibrate_ground(robot, measurements).robot.virtual_pulleys_m - true_robot.virtual_pulleys_m
    assert np.max(np.abs(error_m)) < 1e-3
    ideal = parse_robot(example_data("paper-triangle"), "ideal")
    as_chords_m = calibrate_ground(ideal, measurements).robot.virtual_pulleys_m - true_robot.virtual_pulleys_m
    assert np.max(np.abs(as_chords_m)) > 5e-3


def _rope_points(true_robot: Robot, seed: int) -> Measurements:
    """Drum readings (0.1 mm noise) and surveys (1 mm noise) of the true site at 19 marks across the workspace,
    at three heights at its centre and one or two elsewhere."""
    rng = np.random.default_rng(seed)
    points = []
    marks = [(0.0, 0.0, z) for z in (1.0, 3.0, 6.0)] + [
        (x, y, z) for number, (x, y) in enumerate([(6, 0), (-6, 0), (0, 6), (0, -6), (4, 4), (-4, -4), (4, -4),
                                                   (-4, 4)]) for z in ((1.0, 6.0) if number % 2 else (3.0,))]
    for k, mark in enumerate(np.array(marks, dtype=float)):
        lengths = drum_lengths_m(true_robot, mark)[0] + rng.normal(0.0, 1e-4, true_robot.pair_count)
        points.append(GroundPoint(f"g{k + 1}", dict(zip(true_robot.keys, lengths.tolist(), strict=True)), 1e-4,
                                  mark + rng.normal(0.0, 1e-3, 3), np.full(3, 1e-3)))
    return Measurements(tuple(points), true_robot.name)


@pytest.mark.slow
def test_ground_calibration_fits_a_steel_ropes_linear_mass_within_its_sigma() -> None:
    """A steel rope 5 % heavier and 10 % softer than its datasheet: its sag shows its weight, which the fit finds
    to within a percent (and three reported sigmas); its stretch these readings determine to +-10 % only, so its
    stiffness is kept at the file's, with a warning. The calibrated file carries the fitted mass."""
    robot = _robot()
    assert robot.cable is not None
    true_rope = robot.cable.scaled(stiffness=0.9, linear_mass=1.05)
    measurements = _rope_points(dataclasses.replace(robot, cable=true_rope), seed=3)
    result = calibrate_ground(robot, measurements, fit_rope=True)
    assert result.rope_fit is not None and result.robot.cable is not None
    mass_kgpm, mass_sigma_kgpm = result.rope_fit["linear mass"]
    assert abs(mass_kgpm - true_rope.linear_mass_kg_per_m) < 3.0 * mass_sigma_kgpm
    assert mass_sigma_kgpm < 0.01 * true_rope.linear_mass_kg_per_m
    assert result.rope_unseen == ("axial stiffness",)
    assert any("do not show the rope's axial stiffness" in warning for warning in result.warnings)
    assert (result.robot.cable.axial_stiffness_n, result.robot.cable.linear_mass_kg_per_m) \
        == (robot.cable.axial_stiffness_n, mass_kgpm)
    # Without the fit the same readings put the pole tops further from the truth.
    fitted_error_m = np.abs(result.robot.virtual_pulleys_m - robot.virtual_pulleys_m).max()
    nominal_error_m = np.abs(calibrate_ground(robot, measurements).robot.virtual_pulleys_m
                             - robot.virtual_pulleys_m).max()
    assert fitted_error_m < nominal_error_m


@pytest.mark.slow
def test_fitting_the_rope_needs_a_rope_and_fits_only_what_the_readings_show() -> None:
    ideal = parse_robot(example_data("paper-triangle"), "ideal")
    robot = _robot("dyneema-sk78-4.8mm")
    assert robot.cable is not None
    true_rope = robot.cable.scaled(stiffness=1.1, linear_mass=0.95)
    measurements = _rope_points(dataclasses.replace(robot, cable=true_rope), seed=4)
    with pytest.raises(InputError, match=r"fitting the rope needs the robot file's \[cable\]"):
        calibrate_ground(ideal, measurements, fit_rope=True)
    # Dyneema barely sags: its linear mass is not in these readings. The fit says so and keeps the file's, rather
    # than guessing; its stiffness it fits.
    result = calibrate_ground(robot, measurements, fit_rope=True)
    assert result.rope_unseen == ("linear mass",) and list(result.rope_fit) == ["axial stiffness"]
    assert any("do not show the rope's linear mass" in warning for warning in result.warnings)
    assert result.robot.cable.linear_mass_kg_per_m == robot.cable.linear_mass_kg_per_m
    stiffness_n, sigma_n = result.rope_fit["axial stiffness"]
    assert abs(stiffness_n - true_rope.axial_stiffness_n) < 3.0 * sigma_n


def test_a_target_where_a_cable_would_pull_beyond_the_ropes_working_load_is_refused() -> None:
    robot = _robot(working_load_n=700.0, max_sag_ratio=0.5)
    with pytest.raises(PathRefusal) as refusal:
        plan_move(robot, [0.0, 0.0, 2.0], [0.0, 0.0, 8.5], PlannerConfig(tension_margin_n=10.0))
    assert refusal.value.cause == "cable_overload"
    assert "working load 700 N" in str(refusal.value)


def test_rdcr_ik_gives_drum_lengths_chords_and_sag_and_fk_takes_drum_readings(
        tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "rope.toml"
    save_robot(_robot(), path)
    assert run(["ik", str(path), "0", "0", "5", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    drum, chord = payload["length_m"]["t1/w1"], payload["chord_m"]["t1/w1"]
    assert drum == pytest.approx(chord - 0.0043, abs=2e-4)
    assert payload["sag_m"]["t1/w1"] == pytest.approx(0.264, abs=5e-3)
    assert run(["fk", str(path), *[str(payload["length_m"][key]) for key in ("t1/w1", "t2/w1", "t3/w1")],
                "--json"]) == 0
    np.testing.assert_allclose(json.loads(capsys.readouterr().out)["position_m"], [0.0, 0.0, 5.0], atol=1e-6)
