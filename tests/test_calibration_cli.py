"""`rdcr calibrate ground/suggest/align` through the real CLI entry point (in process)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers.calibration import PAPER_POINTS_M, synthetic

from coordinator.calibration.measurements import load_measurements, save_measurements
from coordinator.cli.main import run
from coordinator.model.robot import load_robot

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ROBOT = EXAMPLES / "paper-triangle-poles.toml"
MEASUREMENTS = EXAMPLES / "measurements-paper.toml"
# The example's true pole-top offsets from the plan (see its header).
TRUE_OFFSETS_M = np.array([[0.08, -0.05, 0.012], [-0.06, 0.04, -0.008], [0.03, 0.07, 0.005]])


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict]:
    code = run([*argv, "--json"])
    return code, json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_ground_writes_robot_and_reports(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    output = tmp_path / "calibrated.toml"
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT), str(MEASUREMENTS), "-o", str(output))
    assert code == 0 and payload["method"] == "least-squares"
    calibrated, planned = load_robot(output), load_robot(ROBOT)
    error = calibrated.pulleys_m.mean(axis=1) - (planned.pulleys_m.mean(axis=1) + TRUE_OFFSETS_M)
    sigma = np.array([pole["sigma_mm"] for pole in payload["poles"]]) * 1e-3
    assert np.all(np.abs(error) < 4 * sigma)  # within 4 reported sigma on every axis
    assert output.read_text().startswith("# Calibrated by `rdcr calibrate ground`")
    report = json.loads((tmp_path / "calibrated.report.json").read_text())
    assert report["model_hash"] == calibrated.model_hash()
    assert "pole tops" in (tmp_path / "calibrated.report.txt").read_text()
    # Never overwrite: neither an existing output nor the input.
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT), str(MEASUREMENTS), "-o", str(output))
    assert code == 2 and "refusing to overwrite" in payload["error"]["message"]
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT), str(MEASUREMENTS), "-o", str(ROBOT))
    assert code == 2 and "never overwrites its input" in payload["error"]["message"]


def test_ground_refuses_an_outlier_until_dropped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    paper = load_robot(EXAMPLES / "paper-triangle.toml")
    measurements = synthetic(paper, PAPER_POINTS_M, rng=np.random.default_rng(2))
    points = list(measurements.points)
    points[4] = dataclasses.replace(points[4], lengths_m={**points[4].lengths_m,
                                                          "t3/w1": points[4].lengths_m["t3/w1"] - 0.04})
    path = save_measurements(dataclasses.replace(measurements, points=tuple(points)), tmp_path / "m.toml")
    output = tmp_path / "out.toml"
    code, payload = _run(capsys, "calibrate", "ground", str(EXAMPLES / "paper-triangle.toml"), str(path), "-o",
                         str(output))
    assert code == 3 and "point 'g5' fails the outlier test" in payload["error"]["message"]
    assert not output.exists()
    code, payload = _run(capsys, "calibrate", "ground", str(EXAMPLES / "paper-triangle.toml"), str(path), "-o",
                         str(output), "--drop", "g5")
    assert code == 0 and [p["name"] for p in payload["points"]] == ["g1", "g2", "g3", "g4", "g6"]


def test_ground_bad_inputs(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, payload = _run(capsys, "calibrate", "ground", str(EXAMPLES / "square-4pair.toml"), str(MEASUREMENTS),
                         "-o", str(tmp_path / "o.toml"))
    assert code == 2 and "taken with robot 'paper-triangle'" in payload["error"]["message"]
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT), str(tmp_path / "none.toml"), "-o",
                         str(tmp_path / "o.toml"))
    assert code == 2 and "cannot read measurement file" in payload["error"]["message"]
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT))
    assert code == 2 and "required" in payload["error"]["message"]


def test_suggest_with_and_without_measurements(capsys: pytest.CaptureFixture[str]) -> None:
    code, payload = _run(capsys, "calibrate", "suggest", str(ROBOT), str(MEASUREMENTS), "--count", "2")
    assert code == 0 and len(payload["points"]) == 2
    assert payload["points"][0]["worst_sigma_after_mm"] < payload["current_worst_sigma_mm"]
    code, payload = _run(capsys, "calibrate", "suggest", str(EXAMPLES / "paper-triangle.toml"), "--site",
                         str(EXAMPLES / "site-paper.toml"), "--count", "3")
    assert code == 0 and payload["points"][-1]["worst_sigma_after_mm"] < 100
    assert load_measurements(MEASUREMENTS).robot_name == "paper-triangle"


def test_align(capsys: pytest.CaptureFixture[str]) -> None:
    code, payload = _run(capsys, "calibrate", "align", str(ROBOT), "--heading", "t3/w1=87.5")
    assert code == 0
    assert payload["crossbars"][0]["rotate_deg"] == pytest.approx(2.5)
    assert payload["platform_rotation_now"]["rotation_deg"] > 1.0
    code, payload = _run(capsys, "calibrate", "align", str(ROBOT))  # headings from the pole priors: aligned
    assert code == 0 and payload["platform_rotation_now"]["rotation_deg"] < 1e-3
    code, payload = _run(capsys, "calibrate", "align", str(ROBOT), "--heading", "t3/w1")
    assert code == 2 and "TRUCK/WINCH=DEGREES" in payload["error"]["message"]


def test_ground_fits_length_offsets_on_request(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code, payload = _run(capsys, "calibrate", "ground", str(ROBOT), str(MEASUREMENTS), "-o", str(tmp_path / "o.toml"),
                         "--fit-length-offsets")
    assert code == 0 and set(payload["length_offsets_mm"]) == {"t1/w1", "t2/w1", "t3/w1"}
    # The example has no offsets: each fitted one is within 4 of its sigmas of zero.
    assert all(abs(v["offset"]) < 4 * v["sigma"] for v in payload["length_offsets_mm"].values())
