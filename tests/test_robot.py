"""Robot file validation: every bad input names the file, pair and field; save/load; model hash."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import tomli_w
from helpers.geometry import EXAMPLES, example_data

from coordinator.errors import InputError
from coordinator.model.robot import Robot, load_robot, parse_robot, robot_to_dict, save_robot


def _error(data: dict, source: str = "site.toml") -> str:
    with pytest.raises(InputError) as caught:
        parse_robot(data, source=source)
    return str(caught.value)


def test_examples_load(paper_robot: Robot, square_robot: Robot) -> None:
    assert paper_robot.pair_count == 3 and square_robot.pair_count == 4
    assert paper_robot.keys == ["t1/w1", "t2/w1", "t3/w1"]
    for name in ("paper-triangle", "paper-truck3-x10", "paper-truck3-x20", "square-4pair"):
        assert load_robot(EXAMPLES / f"{name}.toml").name == name


@pytest.mark.parametrize("field", ["pulleys_m", "attachments_m"])
def test_missing_pair_field_names_pair_and_field(field: str) -> None:
    data = example_data("paper-triangle")
    del data["pair"][1][field]
    message = _error(data)
    assert "site.toml" in message and "pair 2 (t2/w1)" in message and f"'{field}'" in message


@pytest.mark.parametrize("bad", ["t\n1", "t1\x00", "t\u202e1", "t\t1", ""])
def test_a_truck_name_with_control_or_bidi_characters_is_refused(bad: str) -> None:
    """#13: names with a newline, NUL, tab or right-to-left override were accepted (and reached logs, key
    expressions and the status table)."""
    data = example_data("paper-triangle")
    data["pair"][0]["truck"] = bad
    message = _error(data)
    assert "pair 1" in message and ".truck" in message and "printable name" in message and repr(bad) in message


def test_an_integer_beyond_any_float_is_refused_naming_the_field() -> None:
    """#13: mass_kg as a 400-digit integer ended in an OverflowError traceback."""
    data = example_data("paper-triangle")
    data["platform"]["mass_kg"] = 10**400
    message = _error(data)
    assert "platform.mass_kg: not a finite number (10000000000000000000... (401 digits))" in message


@pytest.mark.parametrize("field", ["truck", "winch"])
def test_missing_name_field_names_pair_index(field: str) -> None:
    data = example_data("paper-triangle")
    del data["pair"][2][field]
    message = _error(data)
    assert "pair 3" in message and f"'{field}'" in message


def test_missing_platform_and_mass() -> None:
    data = example_data("paper-triangle")
    del data["platform"]["mass_kg"]
    assert "platform" in _error(data) and "'mass_kg'" in _error(data)
    del data["platform"]
    assert "'platform'" in _error(data)


@pytest.mark.parametrize(
    ("toml_field", "literal", "expected"),
    [
        ("max_tension_n", "nan", "pair 2 (t2/w1).max_tension_n"),
        ("min_length_m", "inf", "pair 2 (t2/w1).min_length_m"),
        ("max_length_m", "-inf", "pair 2 (t2/w1).max_length_m"),
    ],
)
def test_non_finite_toml_literals_are_rejected(tmp_path: Path, toml_field: str, literal: str, expected: str) -> None:
    parts = (EXAMPLES / "paper-triangle.toml").read_text().split("[[pair]]")
    # parts[2] is the second [[pair]] table.
    parts[2] = re.sub(rf"^{toml_field} = .*$", f"{toml_field} = {literal}", parts[2], flags=re.M)
    assert f"{toml_field} = {literal}" in parts[2]
    path = tmp_path / "bad.toml"
    path.write_text("[[pair]]".join(parts))
    with pytest.raises(InputError) as caught:
        load_robot(path)
    message = str(caught.value)
    assert str(path) in message and expected in message and "finite" in message


def test_non_finite_pulley_coordinate_names_the_component(tmp_path: Path) -> None:
    text = (EXAMPLES / "paper-triangle.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("[[-1.000000, 28.867513, 10.000000]", "[[-1.000000, nan, 10.000000]"))
    with pytest.raises(InputError, match=re.escape("pair 3 (t3/w1).pulleys_m[0][1]: not a finite number")):
        load_robot(path)


def test_non_finite_mass() -> None:
    data = example_data("paper-triangle")
    data["platform"]["mass_kg"] = float("nan")
    assert "platform.mass_kg" in _error(data)


def test_wrong_type_is_named() -> None:
    data = example_data("paper-triangle")
    data["pair"][0]["max_tension_n"] = "2000"
    assert "pair 1 (t1/w1).max_tension_n: expected a number" in _error(data)


def test_duplicate_truck_winch() -> None:
    data = example_data("paper-triangle")
    data["pair"][2]["truck"] = "t1"
    assert "pair 3: duplicate truck/winch 't1/w1'" in _error(data)


@pytest.mark.parametrize("offset_mm", [2.0, 5.0, 30.0])
def test_non_parallelogram_reports_the_mismatch_in_mm(offset_mm: float) -> None:
    data = example_data("paper-triangle")
    data["pair"][1]["pulleys_m"][0][2] += offset_mm / 1000
    message = _error(data)
    assert "pair 2 (t2/w1)" in message and "not a parallelogram" in message
    assert f"by {offset_mm:.1f} mm" in message


def test_parallelogram_within_tolerance_is_accepted() -> None:
    data = example_data("paper-triangle")
    data["pair"][1]["pulleys_m"][0][2] += 0.0004
    parse_robot(data)


def test_collinear_virtual_pulleys() -> None:
    data = example_data("paper-triangle")
    # Put every crossbar on the x axis at y = 0 (pulley = attachment + a common offset along x).
    for index, pair in enumerate(data["pair"]):
        pair["pulleys_m"] = [[a[0] + 20.0 * index, a[1], a[2] + 10.0] for a in pair["attachments_m"]]
    message = _error(data)
    assert "collinear" in message


def test_coincident_virtual_pulleys() -> None:
    data = example_data("paper-triangle")
    data["pair"][2]["pulleys_m"] = [
        [p[0] - a[0] + b[0], p[1] - a[1] + b[1], p[2]]
        for p, a, b in zip(data["pair"][0]["pulleys_m"], data["pair"][0]["attachments_m"],
                           data["pair"][2]["attachments_m"], strict=True)
    ]
    assert "coincide" in _error(data)


@pytest.mark.parametrize("count", [2, 5])
def test_pair_count_must_be_three_or_four(count: int) -> None:
    data = example_data("square-4pair" if count == 5 else "paper-triangle")
    pairs = data["pair"]
    if count == 5:
        extra = dict(pairs[0], truck="t5")
        pairs.append(extra)
    else:
        del pairs[2]
    assert f"3 or 4 [[pair]] tables, found {count}" in _error(data)


@pytest.mark.parametrize(
    ("where", "expected"),
    [("top", "unknown top-level field(s) ['colour']"), ("pair", "pair 1 (t1/w1): unknown field(s) ['colour']"),
     ("platform", "platform: unknown field(s) ['colour']")],
)
def test_unknown_fields(where: str, expected: str) -> None:
    data = example_data("paper-triangle")
    target = {"top": data, "pair": data["pair"][0], "platform": data["platform"]}[where]
    target["colour"] = "red"
    assert expected in _error(data)


def test_min_tension_above_max_is_rejected() -> None:
    data = example_data("paper-triangle")
    data["pair"][2]["min_tension_n"] = 3000.0
    assert "pair 3 (t3/w1): min_tension_n (3000.0) must be < max_tension_n (2000.0)" in _error(data)


def test_save_load_round_trip(tmp_path: Path, square_robot: Robot) -> None:
    path = save_robot(square_robot, tmp_path / "copy.toml", header="copied by a test")
    loaded = load_robot(path)
    assert robot_to_dict(loaded) == robot_to_dict(square_robot)
    np.testing.assert_array_equal(loaded.virtual_pulleys_m, square_robot.virtual_pulleys_m)
    assert path.read_text().startswith("# copied by a test\n")
    with pytest.raises(InputError, match="refusing to overwrite"):
        save_robot(square_robot, path)


def test_not_toml_and_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "broken.toml"
    path.write_text("name = \n")
    with pytest.raises(InputError, match="not valid TOML"):
        load_robot(path)
    with pytest.raises(InputError, match="cannot read robot file"):
        load_robot(tmp_path / "absent.toml")


def test_model_hash_stable_and_sensitive_to_geometry(tmp_path: Path, paper_robot: Robot) -> None:
    first = paper_robot.model_hash()
    assert re.fullmatch(r"[0-9a-f]{64}", first)
    copy_path = tmp_path / "elsewhere.toml"
    copy_path.write_text(tomli_w.dumps(robot_to_dict(paper_robot)))
    assert load_robot(copy_path).model_hash() == first  # the source path is not part of the model
    moved = paper_robot.pulleys_m.copy()
    moved[2, :, 0] += 0.001
    assert paper_robot.with_pulleys(moved).model_hash() != first
    assert paper_robot.with_mass(51.0).model_hash() != first
    assert paper_robot.with_mass(50.0).model_hash() == first
