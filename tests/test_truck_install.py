"""A truck computer installs rdcr without the laptop extra: rdcr-agent and `rdcr winch` still run there.

The laptop extra's packages are made unimportable in the truck's processes (a stub on PYTHONPATH that
raises ImportError, as a missing package does), and the agent runs against a HIL world process over a
slcan pseudo-terminal, as on a truck with a USB-CAN adapter.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from helpers.truck import ROOT, WorldProcess, write_truck_file
from helpers.waiting import wait_for

pytestmark = pytest.mark.hil

LAPTOP_EXTRA = ("scipy", "matplotlib", "contourpy", "shapely", "tomli_w")


@pytest.fixture
def truck_env(tmp_path: Path) -> dict[str, str]:
    """The environment of a truck computer's processes: the laptop extra cannot be imported."""
    stubs = tmp_path / "no-laptop-extra"
    for name in LAPTOP_EXTRA:
        (stubs / name).mkdir(parents=True)
        (stubs / name / "__init__.py").write_text(f"raise ImportError('{name} is not installed on a truck')\n")
    path = os.pathsep.join(p for p in (str(stubs), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONPATH": path}
    for name in LAPTOP_EXTRA:
        probe = subprocess.run([sys.executable, "-c", f"import {name}"], env=env, capture_output=True, text=True)
        assert probe.returncode != 0 and "not installed on a truck" in probe.stderr, probe
    return env


@pytest.mark.timeout(90)
def test_rdcr_agent_and_rdcr_winch_run_without_the_laptop_extra(tmp_path: Path, truck_env: dict[str, str]) -> None:
    world = WorldProcess([write_truck_file(tmp_path, "slcan", "/dev/null", "world.toml")])
    agent = None
    out_path, err_path = tmp_path / "agent.out", tmp_path / "agent.err"
    try:
        truck_file = write_truck_file(tmp_path, "slcan", world.buses["t1"]["channel"], "agent.toml")
        with out_path.open("w") as out, err_path.open("w") as err:
            agent = subprocess.Popen([sys.executable, "-m", "firmware_host.service", "--config", str(truck_file),
                                      "--report-period", "0.1"], cwd=ROOT, env=truck_env, stdout=out, stderr=err)

        def holding() -> bool:
            assert agent.poll() is None, f"agent exited with {agent.returncode}: {err_path.read_text()[-2000:]}"
            return '"mode": "running"' in out_path.read_text()

        wait_for(holding, 30.0, "the agent enabled and holding its winch")
        agent.send_signal(signal.SIGTERM)
        assert agent.wait(timeout=15) == 0, err_path.read_text()[-2000:]
        status = subprocess.run([sys.executable, "-c", "from coordinator.cli.main import main; main()", "winch",
                                 "status", "--config", str(truck_file), "--json"], cwd=ROOT, env=truck_env,
                                capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr[-2000:]
        assert json.loads(status.stdout)["winches"][0]["winch"] == "w1"
    finally:
        if agent is not None and agent.poll() is None:
            agent.kill()
            agent.wait(timeout=5)
        world.close()
