"""Shared test fixtures: paths of the shipped example files, a vcan interface of a test's own."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from helpers.socketcan import vcan_interface

from coordinator.model.robot import Robot, load_robot

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture
def paper_robot() -> Robot:
    """The paper's symmetric three-truck example."""
    return load_robot(EXAMPLES / "paper-triangle.toml")


@pytest.fixture
def square_robot() -> Robot:
    """The four-pair example."""
    return load_robot(EXAMPLES / "square-4pair.toml")


@pytest.fixture
def vcan() -> Iterator[str]:
    """The name of a fresh vcan interface, up, deleted after the test; the test skips with the reason where
    the kernel, the ``ip`` command or the privileges for one are missing (tests/helpers/socketcan.py)."""
    with vcan_interface() as name:
        yield name


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """With pytest-xdist (``-n 2 --dist loadgroup``) the multi-process HIL tests run one at a time on one
    worker, beside the in-process tests on the other: two HIL fleets never share the machine."""
    for item in items:
        if item.get_closest_marker("hil") is not None:
            item.add_marker(pytest.mark.xdist_group("hil"))
