"""The rope from a stretch test: the platform held by an anchor, the pairs reeled in step by step, the drums'
lengths and the winches' tensions read; the truth is the HIL's dynamic plant (its own lumped-mass cables)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from helpers.geometry import example_data

from coordinator.calibration.stretch_test import StretchReading, fit_stretch_test, load_stretch_test
from coordinator.cli.main import run
from coordinator.errors import InputError, Refusal
from coordinator.model.catenary import drum_lengths_m
from coordinator.model.robot import Robot, load_robot, parse_robot, save_robot
from coordinator.model.rope import Rope
from hil.physics.dynamic_plant import DynamicPlant

HELD_M = np.array([0.0, 0.0, 0.5])
STEP_M = 0.004
STEPS = 8
NOISE_N = 2.0


def _robot(rope: str) -> Robot:
    data = example_data("paper-triangle")
    data["cable"] = {"rope": rope}
    return parse_robot(data, f"paper-triangle with {rope}")


def _readings(robot: Robot, true_rope: Rope, seed: int = 0) -> list[StretchReading]:
    """The plant's tensions (with noise) at each step, the drums reeled in from the nominal hanging lengths."""
    rng = np.random.default_rng(seed)
    plant = DynamicPlant.for_robot(robot, true_rope, HELD_M)
    plant.hold()
    readings = []
    for step in range(STEPS + 1):
        lengths_m = drum_lengths_m(robot, HELD_M)[0] - step * STEP_M
        plant.set_lengths(lengths_m)
        plant.relax()
        tensions_n = plant.state().pair_tension_n + rng.normal(0.0, NOISE_N, robot.pair_count)
        readings.append(StretchReading(dict(zip(robot.keys, lengths_m.tolist(), strict=True)),
                                       dict(zip(robot.keys, tensions_n.tolist(), strict=True))))
    return readings


@pytest.mark.slow
@pytest.mark.timeout(60)
@pytest.mark.parametrize("rope", ["steel-6x19-6.4mm", "dyneema-sk78-4.8mm"])
@pytest.mark.parametrize(("stiffness", "mass"), [(0.9, 1.05), (1.1, 0.95)])
def test_the_stretch_test_finds_the_true_ropes_stiffness_and_a_sagging_ropes_mass(rope, stiffness, mass):
    """EA off its datasheet by 10 % is found within 1.5 % (both ropes); the steel rope's linear mass, off by 5 %,
    within 1 % (its sag shows it); Dyneema's weight barely matters, fitted or kept. Each within 3 sigma."""
    robot = _robot(rope)
    assert robot.cable is not None
    true_rope = robot.cable.scaled(stiffness, mass)
    fit = fit_stretch_test(robot, HELD_M, _readings(robot, true_rope), NOISE_N)
    stiffness_error = fit.rope.axial_stiffness_n / true_rope.axial_stiffness_n - 1.0
    assert abs(stiffness_error) < 0.015 and abs(stiffness_error) * true_rope.axial_stiffness_n \
        < 3.0 * fit.stiffness_sigma_n + 0.005 * true_rope.axial_stiffness_n
    if rope.startswith("steel"):
        assert "linear mass" not in fit.kept
        assert abs(fit.rope.linear_mass_kg_per_m / true_rope.linear_mass_kg_per_m - 1.0) < 0.01
    assert fit.rms_residual_n < 3.0 * NOISE_N


@pytest.mark.timeout(60)
def test_rdcr_calibrate_stretch_writes_the_fitted_rope_and_its_report(tmp_path: Path, capsys) -> None:
    robot = _robot("steel-6x19-6.4mm")
    assert robot.cable is not None
    robot_path = save_robot(robot, tmp_path / "robot.toml")
    true_rope = robot.cable.scaled(0.92, 1.04)
    steps = [{"lengths_m": reading.lengths_m, "tensions_n": reading.tensions_n}
             for reading in _readings(robot, true_rope, seed=1)]
    readings_path = tmp_path / "stretch.toml"
    readings_path.write_text(tomli_w.dumps({"robot": robot.name, "held_at_m": HELD_M.tolist(),
                                            "tension_sigma_n": NOISE_N, "step": steps}))
    assert len(load_stretch_test(readings_path).readings) == STEPS + 1
    output = tmp_path / "calibrated.toml"
    code = run(["calibrate", "stretch", str(robot_path), str(readings_path), "-o", str(output), "--json"])
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0, payload
    fitted = load_robot(output)
    assert fitted.cable is not None and fitted.pulleys_m.tolist() == robot.pulleys_m.tolist()
    assert fitted.cable.axial_stiffness_n == pytest.approx(true_rope.axial_stiffness_n, rel=0.015)
    assert fitted.cable.linear_mass_kg_per_m == pytest.approx(true_rope.linear_mass_kg_per_m, rel=0.01)
    assert payload["axial_stiffness_n"] == fitted.cable.axial_stiffness_n
    assert all(Path(path).exists() for path in payload["report_files"])
    # Never over an existing file.
    assert run(["calibrate", "stretch", str(robot_path), str(readings_path), "-o", str(output)]) == 2
    assert "exists; refusing to overwrite" in capsys.readouterr().err


@pytest.mark.timeout(60)
def test_bad_stretch_tests_are_refused_naming_what_is_wrong(tmp_path: Path) -> None:
    robot = _robot("steel-6x19-6.4mm")
    assert robot.cable is not None
    readings = _readings(robot, robot.cable)
    ideal = parse_robot(example_data("paper-triangle"), "ideal")
    with pytest.raises(InputError, match=r"fits the robot file's \[cable\]"):
        fit_stretch_test(ideal, HELD_M, readings, NOISE_N)
    with pytest.raises(InputError, match="at least 4 steps"):
        fit_stretch_test(robot, HELD_M, readings[:3], NOISE_N)
    missing = dataclasses.replace(readings[2], tensions_n={robot.keys[0]: 700.0})
    with pytest.raises(InputError, match=r"step 3: tensions: missing t2/w1, t3/w1"):
        fit_stretch_test(robot, HELD_M, [*readings[:2], missing, *readings[3:]], NOISE_N)
    nan = dataclasses.replace(readings[1], lengths_m={**readings[1].lengths_m, robot.keys[1]: float("nan")})
    with pytest.raises(InputError, match="finite"):
        fit_stretch_test(robot, HELD_M, [readings[0], nan, *readings[2:]], NOISE_N)
    # A slipped anchor: the platform 2 m from where the file says, every pair far too long to be taut there.
    with pytest.raises(Refusal, match="cannot be explained by a taut rope"):
        fit_stretch_test(robot, HELD_M + np.array([0.0, 0.0, 2.0]), readings, NOISE_N)
    path = tmp_path / "stretch.toml"
    path.write_text('tension_sigma_n = 2.0\n[[step]]\nlengths_m = { "t1/w1" = 28.0 }\ntensions_n = { "t1/w1" = 1.0 }\n')
    with pytest.raises(InputError, match="missing held_at_m"):
        load_stretch_test(path)
    path.write_text('held_at_m = [0, 0, 0.5]\ntension_sigma_n = 0.0\n[[step]]\nlengths_m = { "t1/w1" = 28.0 }\n'
                    'tensions_n = { "t1/w1" = 1.0 }\n')
    with pytest.raises(InputError, match="tension_sigma_n: must be above 0 N"):
        load_stretch_test(path)
