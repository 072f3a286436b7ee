"""`rdcr mark`, `rdcr marks` and `rdcr map`: markers made, listed, edited, retired and exported from the command
line, bad input refused with the exit code and the name of what was wrong, and the markers still there for the
next process."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import shapely
from matplotlib.image import imread

from coordinator.cli.main import run
from coordinator.model.site import load_site
from coordinator.sitemap.store import SiteMap

ROOT = Path(__file__).resolve().parent.parent
SITE_FILE = str(ROOT / "examples" / "site-paper.toml")
ROBOT_FILE = str(ROOT / "examples" / "paper-triangle.toml")
RDCR = str(Path(sys.executable).parent / "rdcr")


@pytest.fixture
def state_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The coordinator's state directory of this test (the default map's folder); RDCR_SITE is the paper site."""
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    monkeypatch.setenv("RDCR_SITE", SITE_FILE)
    monkeypatch.delenv("RDCR_MAP", raising=False)
    return tmp_path / "state"


def rdcr(capsys: pytest.CaptureFixture[str], *args: str) -> tuple[int, str, str]:
    """`rdcr ARGS` in this process: exit code, stdout, stderr."""
    capsys.readouterr()
    code = run(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def rdcr_json(capsys: pytest.CaptureFixture[str], *args: str) -> dict:
    code, out, err = rdcr(capsys, *args, "--json")
    assert code == 0, err
    return json.loads(out)


def _rows(path: Path) -> list[list[tuple]]:
    with sqlite3.connect(path) as db:
        return [db.execute(f"SELECT * FROM {table}").fetchall() for table in ("marker", "marker_history")]


def test_markers_are_made_listed_edited_retired_and_their_history_shown(capsys, state_dir: Path) -> None:
    made = rdcr_json(capsys, "mark", "3.2", "-4.1", "--kind", "survivor", "--note", "voice under the slab")
    assert made["map"] == str(state_dir / "sitemap-paper-example.sqlite")
    assert made["marker"]["name"] == "M1" and made["marker"]["usng"].startswith("32T LT ")
    assert rdcr_json(capsys, "mark", "-5", "6", "--z", "1.5", "--kind", "hazard")["marker"]["position_m"] == [
        -5.0, 6.0, 1.5]
    assert rdcr_json(capsys, "mark", "add", "0", "10", "--kind", "void")["marker"]["name"] == "M3"

    edited = rdcr_json(capsys, "mark", "edit", "m2", "--note", "gas, valve shut", "--x", "-4", "--y", "5")
    assert edited["marker"]["position_m"] == [-4.0, 5.0, 1.5] and edited["marker"]["note"] == "gas, valve shut"
    assert rdcr_json(capsys, "mark", "edit", "M2", "--z", "0")["marker"]["position_m"] == [-4.0, 5.0, 0.0]
    assert rdcr_json(capsys, "mark", "retire", "M3", "--note", "searched, empty")["marker"]["retired"] is True

    listed = rdcr_json(capsys, "marks")
    assert [marker["name"] for marker in listed["markers"]] == ["M1", "M2"]
    assert [marker["name"] for marker in rdcr_json(capsys, "marks", "--all")["markers"]] == ["M1", "M2", "M3"]
    code, text, _ = rdcr(capsys, "marks")
    assert code == 0 and "1 retired not shown (--all)" in text
    assert any(line.split()[:2] == ["M1", "survivor"] and "voice under the slab" in line for line in text.splitlines())

    history = rdcr_json(capsys, "mark", "history", "M2")["history"]
    assert [entry["action"] for entry in history] == ["create", "edit", "edit"]
    assert history[1]["old"]["note"] == "" and history[1]["new"]["note"] == "gas, valve shut"
    code, text, _ = rdcr(capsys, "mark", "history", "M3")
    assert "retired: searched, empty" in text and "create" in text


@pytest.mark.parametrize(
    ("args", "code", "message"),
    [
        (["mark", "60", "0", "--kind", "survivor"], 2, "marker position (60, 0) m is outside the outline of site "
                                                        "'paper-example'"),
        (["mark", "0", "0", "--kind", "victim"], 2, "argument --kind: invalid choice: 'victim'"),
        (["mark", "eddit", "M1"], 2, "unknown subcommand 'eddit' (choose from add, edit, retire, history"),
        (["mark", "edit", "M9", "--note", "x"], 2, "unknown marker 'M9' in MAP (markers: M1, M2 (retired))"),
        (["mark", "edit", "M1", "--x", "1"], 2, "give --x and --y together"),
        (["mark", "edit", "M1", "--x", "1", "--y", "40"], 2, "outside the outline"),
        (["mark", "edit", "M2", "--note", "x"], 3, "marker M2 is retired"),
        (["mark", "retire", "M2"], 3, "marker M2 was already retired"),
        (["mark", "history", "M0"], 2, "unknown marker 'M0'"),
        (["map", "export"], 2, "give --geojson FILE, --kml FILE or both"),
        (["map", "robot", "a/b"], 2, "daughter robot id: expected a non-empty printable name"),
    ],
)
def test_bad_input_is_refused_naming_it_and_the_map_is_unchanged(capsys, state_dir: Path, args: list[str],
                                                                 code: int, message: str) -> None:
    rdcr_json(capsys, "mark", "1", "1", "--kind", "survivor")
    rdcr_json(capsys, "mark", "2", "2", "--kind", "void")
    rdcr_json(capsys, "mark", "retire", "M2")
    path = state_dir / "sitemap-paper-example.sqlite"
    before = _rows(path)
    exit_code, out, err = rdcr(capsys, *args, "--json")
    assert exit_code == code, err
    assert message.replace("MAP", str(path)) in err and len(err.strip().splitlines()) == 1
    assert json.loads(out)["error"]["code"] == ("invalid_input" if code == 2 else "refused")
    assert _rows(path) == before


def test_without_a_site_file_the_commands_say_which_is_missing(capsys, tmp_path: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RDCR_SITE", raising=False)
    monkeypatch.delenv("RDCR_MAP", raising=False)
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))
    code, _, err = rdcr(capsys, "marks")
    assert code == 2 and "which site map? give --site SITE.toml or --map FILE" in err
    code, _, err = rdcr(capsys, "mark", "0", "0", "--kind", "void", "--map", str(tmp_path / "m.sqlite"))
    assert code == 2 and "rdcr mark checks the position against the site's outline: give the site file" in err
    code, _, err = rdcr(capsys, "marks", "--map", str(tmp_path / "m.sqlite"))
    assert code == 2 and "no site map at" in err
    assert not (tmp_path / "state").exists() and not (tmp_path / "m.sqlite").exists()


def test_export_writes_geojson_and_kml_and_show_draws_coverage(capsys, state_dir: Path, tmp_path: Path) -> None:
    rdcr_json(capsys, "mark", "3", "-4", "--kind", "survivor")
    rdcr_json(capsys, "map", "robot", "d1", "--note", "crawler")
    exported = rdcr_json(capsys, "map", "export", "--geojson", str(tmp_path / "m.geojson"),
                         "--kml", str(tmp_path / "m.kml"))
    assert exported["features"] == {"marker": 1, "outline": 1, "search_area": 1, "truck": 3}
    collection = json.loads((tmp_path / "m.geojson").read_text())
    assert collection["features"][0]["properties"]["name"] == "M1"
    assert (tmp_path / "m.kml").read_text().count("<Placemark>") == 6

    def cyan_pixels(png: Path) -> int:
        """Pixels where green and blue stand well above red: the coverage shade (tab:cyan, part transparent);
        nothing else on this map is drawn in such a colour (the workspace is green, the survivor red)."""
        red, green, blue = np.moveaxis(imread(png)[:, :, :3], 2, 0)
        return int(np.sum((green - red > 0.2) & (blue - red > 0.2)))

    shown = rdcr_json(capsys, "map", "show", "--png", str(tmp_path / "before.png"))
    assert shown["markers"] == 1 and cyan_pixels(tmp_path / "before.png") == 0
    with SiteMap(state_dir / "sitemap-paper-example.sqlite", load_site(SITE_FILE)) as site_map:
        site_map.record_coverage(shapely.box(-10.0, -8.0, 10.0, 0.0), 0.003, "nadir")
    shown = rdcr_json(capsys, "map", "show", "--png", str(tmp_path / "after.png"), "--robot", ROBOT_FILE)
    assert shown["scan_height_m"] == 5.0
    assert cyan_pixels(tmp_path / "after.png") > 2000  # the 20 m x 8 m footprint, shaded

    info = rdcr_json(capsys, "map", "info")
    area = shapely.Polygon(load_site(SITE_FILE).search_area_m)
    seen_of_area = shapely.intersection(area, shapely.box(-10.0, -8.0, 10.0, 0.0)).area / area.area
    assert info["coverage"] == {"records": 1, "covered_m2": 160.0, "search_area_fraction": pytest.approx(seen_of_area)}
    assert 0.05 < seen_of_area < 1.0
    assert info["robots"] == {"d1": 0} and info["markers"]["by_kind"]["survivor"] == 1


@pytest.mark.timeout(120)
def test_markers_made_by_one_process_are_listed_by_the_next(tmp_path: Path) -> None:
    """The store is the truth: `rdcr mark` in one process, the laptop restarted, `rdcr marks` in a new one."""
    env = {**{key: value for key, value in os.environ.items() if not key.startswith("RDCR_")},
           "STATE_DIRECTORY": str(tmp_path / "state"), "RDCR_SITE": SITE_FILE,
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    made = subprocess.run([RDCR, "mark", "3.2", "-4.1", "--kind", "survivor", "--note", "voice heard", "--json"],
                          capture_output=True, text=True, timeout=60, env=env)
    assert made.returncode == 0, made.stderr
    # The next process finds the map through RDCR_MAP alone (no site file): the store holds its site and frame.
    env = {key: value for key, value in env.items() if key != "RDCR_SITE"}
    env["RDCR_MAP"] = str(tmp_path / "state" / "sitemap-paper-example.sqlite")
    listed = subprocess.run([RDCR, "marks", "--json"], capture_output=True, text=True, timeout=60, env=env)
    assert listed.returncode == 0, listed.stderr
    (marker,) = json.loads(listed.stdout)["markers"]
    assert marker == json.loads(made.stdout)["marker"]
