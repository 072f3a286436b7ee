"""`rdcr plan-deployment` end to end: robot file, report, figure, exit codes; no-park zone files; bad input."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from helpers.geometry import example_site_text

from coordinator.cli.main import run
from coordinator.deployment.inputs import load_no_park_zones
from coordinator.deployment.report import plan_text
from coordinator.errors import InputError
from coordinator.model.kinematics import inverse_kinematics
from coordinator.model.polygons import polygon_contains
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from coordinator.model.statics import cable_tensions

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
PAPER_SITE = EXAMPLES / "site-paper.toml"
TEMPLATE = EXAMPLES / "paper-triangle.toml"
FAST = ["--samples", "250"]


def _plan_json(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, dict]:
    code = run(["plan-deployment", *args, *FAST, "--json"])
    out = capsys.readouterr().out
    return code, json.loads(out)


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_plan_writes_robot_file_report_and_figure(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    output, png = tmp_path / "planned.toml", tmp_path / "plan.png"
    code, payload = _plan_json(capsys, str(PAPER_SITE), str(TEMPLATE), "-o", str(output), "--png", str(png))
    assert code == 0 and payload["status"] == "covered"
    assert payload["coverage"]["fraction"] == 1.0 and payload["coverage"]["covered_with_margin"]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    robot = load_robot(output)
    assert robot.model_hash() == payload["model_hash"]
    for pair, truck in zip(robot.pairs, payload["trucks"], strict=True):
        assert pair.truck == truck["truck"]
        np.testing.assert_allclose(pair.pulleys_m, truck["pulleys_m"])
        assert pair.pole is not None and pair.pole.heading_deg == pytest.approx(truck["crossbar_bearing_deg"] % 360)
    site = load_site(PAPER_SITE)
    tops = np.array([truck["pole_base_m"][:2] for truck in payload["trucks"]])
    assert not polygon_contains(site.search_area_m, tops).any()
    assert payload["rule_of_thumb"]["perimeter_m"] > payload["truck_polygon"]["perimeter_m"]
    assert {case["case"] for case in payload["sensitivity"]} >= {"t1 parked 2 m off", "all poles 1 m low"}
    # The file is never replaced silently.
    before = output.read_text()
    code = run(["plan-deployment", str(PAPER_SITE), str(TEMPLATE), "-o", str(output), *FAST])
    assert code == 2 and "exists" in capsys.readouterr().err
    assert output.read_text() == before


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_site_that_cannot_be_covered_exits_3_and_says_what_is_left_out(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    output = tmp_path / "best.toml"
    code, payload = _plan_json(capsys, str(EXAMPLES / "site-too-large.toml"), str(TEMPLATE), "-o", str(output))
    assert code == 3 and payload["status"] == "partial"
    coverage = payload["coverage"]
    assert 0.1 < coverage["fraction"] < 0.6 and coverage["uncovered_area_m2"] > 0.4 * payload["search_area_m2"]
    assert "not covered" in payload["left_out"] and any(name in payload["left_out"] for name in coverage["limits"])
    assert "LEFT OUT" in plan_text(payload)
    # The best placement is written, and its coverage is what the statics say about that robot file.
    robot = load_robot(output)
    assert robot.name == "too-large-square-planned"
    site = load_site(EXAMPLES / "site-too-large.toml")
    rng = np.random.default_rng(3)
    ground = rng.uniform(site.search_area_m.min(axis=0), site.search_area_m.max(axis=0), size=(3000, 2))
    ground = ground[polygon_contains(site.search_area_m, ground)]
    points = np.column_stack([ground, np.full(len(ground), payload["working_height_m"])])
    held = cable_tensions(robot, points).feasible
    lengths = inverse_kinematics(robot, points)
    held &= np.all((lengths >= [pair.min_length_m for pair in robot.pairs])
                   & (lengths <= [pair.max_length_m for pair in robot.pairs]), axis=1)
    assert np.mean(held) == pytest.approx(coverage["fraction"], abs=0.05)


def _zone_geojson(site_path: Path, polygon_m: np.ndarray, path: Path) -> Path:
    frame = load_site(site_path).frame
    latitude, longitude, _ = frame.to_geodetic(np.column_stack([polygon_m, np.zeros(len(polygon_m))]))
    ring = np.column_stack([longitude, latitude]).tolist()
    feature = {"type": "Feature", "properties": {"name": "crater"},
               "geometry": {"type": "Polygon", "coordinates": [[*ring, ring[0]]]}}
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))
    return path


def test_geojson_no_park_zone_is_converted_to_the_site_frame(tmp_path: Path) -> None:
    polygon = np.array([[-6.0, 26.0], [6.0, 26.0], [6.0, 38.0], [-6.0, 38.0]])
    path = _zone_geojson(PAPER_SITE, polygon, tmp_path / "zones.geojson")
    (zone,) = load_no_park_zones(path, load_site(PAPER_SITE).frame)
    assert zone.name == "crater"
    np.testing.assert_allclose(zone.polygon_m, polygon, atol=2e-3)


def test_toml_no_park_zones_load(tmp_path: Path) -> None:
    path = tmp_path / "zones.toml"
    path.write_text('[[zone]]\nname = "wall"\npolygon_m = [[0, 40], [10, 40], [10, 50]]\n'
                    '[[zone]]\npolygon_m = [[40, 0], [50, 0], [50, 10]]\n')
    zones = load_no_park_zones(path, load_site(PAPER_SITE).frame)
    assert [zone.name for zone in zones] == ["wall", "zone-2"]


@pytest.mark.slow
@pytest.mark.timeout(60)
def test_plan_keeps_trucks_out_of_a_geojson_no_park_zone(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    zone = np.array([[-8.0, 45.0], [8.0, 45.0], [8.0, 75.0], [-8.0, 75.0]])  # where t3 parks without it
    path = _zone_geojson(PAPER_SITE, zone, tmp_path / "zones.geojson")
    code, payload = _plan_json(capsys, str(PAPER_SITE), str(TEMPLATE), "-o", str(tmp_path / "zoned.toml"),
                               "--no-park", str(path))
    assert code in (0, 3)
    assert payload["no_park_zones"] == ["crater"]
    tops = np.array([truck["pole_base_m"][:2] for truck in payload["trucks"]])
    assert not polygon_contains(zone, tops).any()


# ----------------------------------------------------------------------------------------- bad input


def _site_with_trucks(tmp_path: Path, names: list[str]) -> Path:
    text = example_site_text().split("[[truck]]")[0]
    text += "".join(f'[[truck]]\nname = "{name}"\n' for name in names)
    path = tmp_path / "site.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--trucks", "4"], "the template has 3 pairs but 4 trucks"),
        (["--height", "11"], "working_height_m must be in"),
        (["--height", "inf"], "not a finite number"),
        (["--crossbar-length", "3"], "does not match pair t1/w1"),
        (["--margin", "-1"], "argument --margin: -1 is outside [0, 4000] m"),
        (["--wind", "-5"], "argument --wind: -5 is outside [0, 100000] N"),
        (["--samples", "5"], "sample counts must be >= 10"),
        (["--no-park", "zones.txt"], "cannot read no-park file"),
        (["--tension-max", "-3"], "argument --tension-max: -3 is outside [0, 1e+06] N"),
        (["--equilibrium", "--wind", "20"], "takes no wrenches"),
    ],
)
def test_bad_command_line_is_refused_with_a_clear_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    code = run(["plan-deployment", str(PAPER_SITE), str(TEMPLATE), "-o", str(tmp_path / "r.toml"), *extra, "--json"])
    captured = capsys.readouterr()
    assert code == 2
    assert message in json.loads(captured.out)["error"]["message"]
    assert not (tmp_path / "r.toml").exists()


def test_template_truck_missing_from_the_site_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    site = _site_with_trucks(tmp_path, ["t1", "t2", "t9"])
    code = run(["plan-deployment", str(site), str(TEMPLATE), "-o", str(tmp_path / "r.toml")])
    assert code == 2 and "truck 't3' is not at site" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("name", "content", "message"),
    [
        ("z.geojson", "{not json", "not valid JSON"),
        ("z.geojson", '{"type": "Point", "coordinates": [7.4, 46.9]}', "expected a Polygon"),
        ("z.geojson", '{"type": "Polygon", "coordinates": [[[7.4, 46.9], [7.5, 95.0], [7.4, 47.0]]]}',
         "latitude: 95 is outside [-90, 90] deg"),
        ("z.toml", '[[zone]]\nname = "x"\npolygon_m = [[0, 0], [10, 10], [10, 0], [0, 10]]\n', "crosses itself"),
        ("z.toml", "[[zone]]\nname = \"x\"\n", "missing field 'polygon_m'"),
        ("z.shp", "", "must be .toml"),
    ],
)
def test_bad_no_park_file_names_the_problem(tmp_path: Path, name: str, content: str, message: str) -> None:
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(InputError, match=re.escape(message)):
        load_no_park_zones(path, load_site(PAPER_SITE).frame)
