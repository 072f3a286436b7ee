"""Shared test fixtures: paths of the shipped example files."""

from __future__ import annotations

from pathlib import Path

import pytest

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
