"""GNSS pole tops end to end: the hil.gps emulator in its own process, `rdcr calibrate gps` reading it."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from coordinator.cli.main import run
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from hil.gps import GpsConfig, GpsEmulator

pytestmark = pytest.mark.hil

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ROBOT = EXAMPLES / "paper-triangle-poles.toml"
SITE = EXAMPLES / "site-paper.toml"
PAIR = "t3/w1"
TRUE_TOP_OFFSET_M = np.array([0.03, 0.07, 0.005])
ANTENNA_HEIGHT_M = 0.25


def _antenna_geodetic() -> tuple[np.ndarray, tuple[float, float, float]]:
    robot = load_robot(ROBOT)
    top = robot.pairs[robot.keys.index(PAIR)].pulleys_m.mean(axis=0) + TRUE_TOP_OFFSET_M
    lat, lon, height = load_site(SITE).frame.to_geodetic(top + np.array([0.0, 0.0, ANTENNA_HEIGHT_M]))
    return top, (float(lat), float(lon), float(height))


@pytest.fixture
def receiver_process() -> Iterator[tuple[str, np.ndarray]]:
    """`python -m hil.gps` on a pty in its own process; yields (port path, true pole top)."""
    top, (lat, lon, height) = _antenna_geodetic()
    command = [sys.executable, "-m", "hil.gps", "--lat", repr(lat), "--lon", repr(lon), "--height", repr(height),
               "--noise-m", "0.004", "--rate-hz", "20", "--seed", "3", "--bad-checksum-every", "7"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               cwd=Path(__file__).resolve().parent.parent, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline = time.monotonic() + 30.0
        ready, _, _ = select.select([process.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            pytest.fail(f"hil.gps printed no port within 30 s: {process.stderr.read() if process.poll() else ''}")
        port = process.stdout.readline().strip()
        assert port.startswith("/dev/"), port
        yield port, top
    finally:
        process.terminate()
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=10)


def _run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, dict]:
    code = run([*argv, "--json"])
    out = capsys.readouterr().out.strip().splitlines()
    return code, json.loads(out[-1])


@pytest.mark.timeout(60)
def test_gps_calibration_end_to_end(receiver_process, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    port, true_top = receiver_process
    output = tmp_path / "calibrated.toml"
    code, payload = _run_json(
        capsys, "calibrate", "gps", str(ROBOT), str(SITE), "--port", port, "--pair", PAIR, "--fixes", "15",
        "--antenna-height-m", str(ANTENNA_HEIGHT_M), "--timeout-s", "20", "-o", str(output),
    )
    assert code == 0, payload
    assert np.abs(np.array(payload["pole_top_m"]) - true_top).max() < 0.01  # 15 fixes, 4 mm / 8 mm noise
    assert payload["fix"]["count"] == 15 and payload["fix"]["qualities"] == [4]
    assert payload["crossbar_misalignment_deg"] == pytest.approx(0.0, abs=1e-6)
    assert payload["reader"]["bad_checksums"] >= 1
    assert payload["moved_mm"] == pytest.approx(np.linalg.norm(TRUE_TOP_OFFSET_M) * 1e3, abs=10)
    before, after = load_robot(ROBOT), load_robot(output)
    index = before.keys.index(PAIR)
    assert np.abs(after.pulleys_m[index].mean(axis=0) - true_top).max() < 0.01
    others = [i for i in range(3) if i != index]
    assert np.array_equal(after.pulleys_m[others], before.pulleys_m[others])
    assert json.loads((tmp_path / "calibrated.report.json").read_text())["pair"] == PAIR
    # A misaligned crossbar is refused with the turn to make; nothing is written.
    code, payload = _run_json(
        capsys, "calibrate", "gps", str(ROBOT), str(SITE), "--port", port, "--pair", PAIR, "--fixes", "3",
        "--heading-deg", "95", "-o", str(tmp_path / "second.toml"),
    )
    assert code == 3 and "turn it by -5.0 deg" in payload["error"]["message"]
    assert not (tmp_path / "second.toml").exists()


@pytest.mark.timeout(60)
def test_gps_wrong_quality_and_bad_arguments(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, (lat, lon, height) = _antenna_geodetic()
    with GpsEmulator(GpsConfig(lat, lon, height, quality=5, rate_hz=20.0)) as emulator:
        code, payload = _run_json(
            capsys, "calibrate", "gps", str(ROBOT), str(SITE), "--port", emulator.port_path, "--pair", PAIR,
            "--fixes", "3", "--timeout-s", "1.5", "-o", str(tmp_path / "out.toml"),
        )
        assert code == 3 and "quality 4 (RTK fixed)" in payload["error"]["message"]
        assert "quality 5 (RTK float)" in payload["error"]["message"]
        code, payload = _run_json(
            capsys, "calibrate", "gps", str(ROBOT), str(SITE), "--port", emulator.port_path, "--pair", "t9/w1",
            "-o", str(tmp_path / "out.toml"),
        )
        assert code == 2 and "unknown pair 't9/w1'" in payload["error"]["message"]
    code, payload = _run_json(
        capsys, "calibrate", "gps", str(ROBOT), str(SITE), "--port", str(tmp_path / "no-tty"), "--pair", PAIR,
        "-o", str(tmp_path / "out.toml"),
    )
    assert code == 2 and "cannot open GNSS receiver" in payload["error"]["message"]
    assert not (tmp_path / "out.toml").exists()
