"""The truck file's winch role: "pair" by default, "tether" for the end-effector's tether winch."""

from __future__ import annotations

from pathlib import Path

import pytest
from helpers.truck import ROOT, make_config

from firmware_host.config import TruckConfigError, load_truck_config


def test_tether_example_loads() -> None:
    config = load_truck_config(ROOT / "examples" / "tether-ee.toml")
    assert config.truck_id == "ee"
    assert [winch.role for winch in config.winches.values()] == ["tether"]
    assert config.winches["tether"].limits.min_tension_n == 0.0


def test_role_defaults_to_pair(tmp_path: Path) -> None:
    assert make_config(tmp_path).winches["w1"].role == "pair"


def _with(**fields: object):
    def mutate(data: dict) -> None:
        for key, value in fields.items():
            table = data["winches"]["w1"]
            *parents, last = key.split("__")
            for name in parents:
                table = table[name]
            table[last] = value
    return mutate


@pytest.mark.parametrize(("fields", "message"), [
    ({"role": "winch"}, "winches.w1.role: must be one of pair, tether, got 'winch'"),
    ({"role": 3}, "winches.w1.role: must be a non-empty string"),
    ({"role": ""}, "winches.w1.role: must be a non-empty string"),
    ({"role": "tether"}, "winches.w1.limits: min_tension_n must be 0 for a tether winch"),
])
def test_bad_roles_name_the_field(tmp_path: Path, fields: dict, message: str) -> None:
    with pytest.raises(TruckConfigError, match="truck.toml: " + message.replace("(", r"\(")):
        make_config(tmp_path, mutate=_with(**fields))


def test_tether_role_with_zero_minimum_tension(tmp_path: Path) -> None:
    config = make_config(tmp_path, mutate=_with(role="tether", limits__min_tension_n=0.0))
    assert config.winches["w1"].role == "tether"
