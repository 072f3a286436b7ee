"""Pole-top GNSS over the fleet link: a truck agent reads its receiver and publishes the averaged fix;
`rdcr calibrate gps --fleet` takes the fixes the trucks publish."""

from __future__ import annotations

import json
import threading
from pathlib import Path

import numpy as np
import pytest
from helpers.truck import hil_truck, make_config

from coordinator.cli.main import run
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from firmware_host import wire as p
from firmware_host.fleet_link import TruckFleetLink
from firmware_host.wire.key_file import generate_key_file
from firmware_host.wire.transport import free_tcp_endpoint, open_session
from hil.gps import GpsConfig, GpsEmulator

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
ROBOT = EXAMPLES / "paper-triangle-poles.toml"
SITE = EXAMPLES / "site-paper.toml"
TRUE_TOP_OFFSET_M = np.array([0.04, -0.06, 0.01])


@pytest.fixture
def publishing_truck(tmp_path):
    """Truck t1 with a receiver on its pole top (emulated), joined to a Zenoh network; yields (endpoint, top)."""
    robot, site = load_robot(ROBOT), load_site(SITE)
    top = robot.pairs[robot.keys.index("t1/w1")].pulleys_m.mean(axis=0) + TRUE_TOP_OFFSET_M
    lat, lon, height = site.frame.to_geodetic(top)
    endpoint = free_tcp_endpoint()
    network = open_session(listen=[endpoint])  # the coordinator's role: the hub the trucks are clients of
    emulator = GpsEmulator(GpsConfig(float(lat), float(lon), float(height), noise_m=0.003, rate_hz=20.0, seed=5))
    with emulator:
        def add_gnss(data: dict) -> None:
            data["gnss"] = {"port": emulator.port_path, "fixes": 10, "period_s": 0.5, "timeout_s": 10.0}

        config = make_config(tmp_path, mutate=add_gnss)
        with hil_truck(config) as (_, agent):
            session = open_session(connect=[endpoint], mode="client")
            link = TruckFleetLink(agent, session, site.name, generate_key_file(tmp_path / "keys.toml", "k1"))
            link.owns_session = True
            link.start()
            try:
                yield endpoint, network, site, top
            finally:
                link.close()
    network.close()


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_the_agent_publishes_its_averaged_pole_top_fix(publishing_truck):
    _, network, site, top = publishing_truck
    fixes: list[p.GnssFix] = []
    received = threading.Event()

    def on_fix(sample) -> None:
        fixes.append(p.unpack(sample.payload, str(sample.key_expr), p.GnssFix).body)
        received.set()

    subscriber = network.declare_subscriber(p.truck_key(site.name, "t1", "gnss"), on_fix)
    try:
        assert received.wait(30.0), "no GnssFix within 30 s"
    finally:
        subscriber.undeclare()
    fix = fixes[0]
    assert fix.truck == "t1" and fix.count == 10 and set(fix.qualities) == {4}
    local = site.frame.to_local(np.array(fix.latitude_deg), np.array(fix.longitude_deg),
                                np.array(fix.ellipsoidal_height_m))
    assert np.linalg.norm(local - top) < 0.02  # 3 mm noise averaged over 10 fixes
    assert 0 < fix.horizontal_sigma_m < 0.01


@pytest.mark.hil
@pytest.mark.timeout(90)
def test_calibrate_gps_fleet_takes_the_published_fixes(publishing_truck, tmp_path, capsys):
    endpoint, _, _, top = publishing_truck
    output = tmp_path / "calibrated.toml"
    code = run(["calibrate", "gps", str(ROBOT), str(SITE), "--fleet", "--connect", endpoint, "--timeout-s", "8",
                "-o", str(output), "--json"])
    payload = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert code == 0, payload
    assert payload["reader"]["trucks"] == ["t1"] and payload["reader"]["missing"] == ["t2", "t3"]
    before, after = load_robot(ROBOT), load_robot(output)
    assert np.linalg.norm(after.pairs[0].pulleys_m.mean(axis=0) - top) < 0.02
    for index in (1, 2):  # no fix from t2 and t3: their pulleys unchanged
        assert np.array_equal(after.pairs[index].pulleys_m, before.pairs[index].pulleys_m)


@pytest.mark.hil
@pytest.mark.timeout(60)
def test_calibrate_gps_fleet_without_any_fix_is_refused(tmp_path, capsys):
    endpoint = free_tcp_endpoint()
    network = open_session(listen=[endpoint])
    try:
        code = run(["calibrate", "gps", str(ROBOT), str(SITE), "--fleet", "--connect", endpoint,
                    "--timeout-s", "1", "-o", str(tmp_path / "out.toml")])
    finally:
        network.close()
    assert code == 3
    assert "no truck of site" in capsys.readouterr().err
    assert not (tmp_path / "out.toml").exists()


def test_calibrate_gps_needs_port_or_fleet(tmp_path, capsys):
    assert run(["calibrate", "gps", str(ROBOT), str(SITE), "-o", str(tmp_path / "o.toml")]) == 2
    assert "either --port" in capsys.readouterr().err
    assert run(["calibrate", "gps", str(ROBOT), str(SITE), "--port", "/dev/null", "-o", str(tmp_path / "o.toml")]) == 2
    assert "--pair" in capsys.readouterr().err


def test_truck_file_gnss_table_is_validated(tmp_path):
    from firmware_host.config import TruckConfigError

    with pytest.raises(TruckConfigError, match=r"gnss\.fixes"):
        make_config(tmp_path, mutate=lambda data: data.update(gnss={"port": "/dev/ttyUSB0", "fixes": 0}))
    with pytest.raises(TruckConfigError, match=r"gnss\.port"):
        make_config(tmp_path, mutate=lambda data: data.update(gnss={"fixes": 5}))
    with pytest.raises(TruckConfigError, match=r"gnss\.rate"):
        make_config(tmp_path, mutate=lambda data: data.update(gnss={"port": "/dev/ttyUSB0", "rate": 5}))
    config = make_config(tmp_path, mutate=lambda data: data.update(gnss={"port": "/dev/ttyUSB0"}))
    assert config.gnss.fixes == 10 and config.gnss.quality == 4
