"""The typed error trees: every truck-side exception is a TruckError that keeps its built-in base."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

import firmware_host
from firmware_host.errors import TruckError


def _truck_side_exceptions() -> dict[str, type[BaseException]]:
    """Every exception class defined in a module of ``firmware_host``, by qualified name."""
    found = {}
    for info in pkgutil.walk_packages(firmware_host.__path__, "firmware_host."):
        if info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        for _, value in inspect.getmembers(module, inspect.isclass):
            if issubclass(value, BaseException) and value.__module__ == info.name:
                found[f"{info.name}.{value.__qualname__}"] = value
    return found


def test_every_truck_side_exception_is_a_truck_error() -> None:
    exceptions = _truck_side_exceptions()
    assert len(exceptions) >= 13, sorted(exceptions)
    assert [name for name, kind in exceptions.items() if not issubclass(kind, TruckError)] == []


@pytest.mark.parametrize(("name", "builtin"), [
    ("firmware_host.config.TruckConfigError", ValueError),
    ("firmware_host.can.drive.DriveError", RuntimeError),
    ("firmware_host.can.bus.BusUnavailable", RuntimeError),
    ("firmware_host.gnss.NmeaError", ValueError),
    ("firmware_host.gnss.GnssError", RuntimeError),
    ("firmware_host.control.executor.MotionRefused", RuntimeError),
    ("firmware_host.control.trajectory.TrajectoryError", ValueError),
    ("firmware_host.control.playback.PlaybackError", ValueError),
    ("firmware_host.wire.errors.ProtocolError", ValueError),
    ("firmware_host.wire.transport.ZenohConfigError", ValueError),
    ("firmware_host.wire.key_file.KeyFileError", ValueError),
    ("firmware_host.agent.BusLost", RuntimeError),
])
def test_truck_errors_keep_their_builtin_base(name: str, builtin: type[Exception]) -> None:
    """An ``except ValueError`` or ``except RuntimeError`` written before the tree still catches them."""
    assert issubclass(_truck_side_exceptions()[name], builtin)
