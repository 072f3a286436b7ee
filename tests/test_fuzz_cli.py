"""Fuzz tests of the `rdcr` command line and its input files (hypothesis): every generated bad input ends
in exit 2 or 3 with one line on stderr, the JSON error with --json, no traceback and no output file.

- every numeric argument of every command (found by walking the parser, so a new one is covered) given a
  value outside its documented range, not finite, or not a number;
- every input file the CLI reads (robot, site, measurements, a stretch test, no-park zones in TOML and
  GeoJSON, a site's GeoJSON search area, the truck file), with one numeric field made absurd, one field of the
  wrong type, or random bytes for the whole file.

Each test prints how many examples it ran (``fuzz: <test>: N examples``):
``python -m pytest -n 0 -s -q tests/test_fuzz_cli.py | grep -o 'fuzz: .*'``.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import tomli_w
from helpers.geometry import example_site_text
from helpers.truck import EDS, ROOT
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from coordinator.cli.main import Quantity, WholeNumber, build_parser, run
from coordinator.model.validate import parse_toml

EXAMPLES = ROOT / "examples"
FUZZ = settings(max_examples=40, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
# Per numeric argument (there are some 70): fewer, to keep the fast tier fast.
FUZZ_ARGUMENT = settings(FUZZ, max_examples=25)


# ----------------------------------------------------------------------------------------- arguments


def _subcommands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> Iterator[
        tuple[tuple[str, ...], argparse.ArgumentParser]]:
    """(words, parser) of every runnable command under ``parser`` (argparse has no public walk)."""
    groups = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not groups:
        yield path, parser
    for group in groups:
        for name, child in group.choices.items():
            yield from _subcommands(child, (*path, name))


def _numeric_arguments() -> list[tuple[tuple[str, ...], argparse.ArgumentParser, argparse.Action]]:
    found = []
    for words, parser in _subcommands(build_parser()):
        for action in parser._actions:
            if isinstance(action.type, Quantity | WholeNumber):
                found.append((words, parser, action))
    return found


NUMERIC_ARGUMENTS = _numeric_arguments()


def test_the_walk_finds_the_numeric_arguments_of_every_command_group() -> None:
    commands = {words[0] for words, _, _ in NUMERIC_ARGUMENTS}
    assert {"ik", "fk", "workspace", "plan-deployment", "calibrate", "move", "scan", "home", "jog", "winch",
            "tether", "demo", "mark", "map"} <= commands
    assert len(NUMERIC_ARGUMENTS) > 50
    untyped = [(words, action.dest) for words, parser in _subcommands(build_parser()) for action in parser._actions
               if action.type in (float, int)]
    assert not untyped, f"numeric arguments without a range: {untyped}"


def _valid_text(kind: Quantity | WholeNumber) -> str:
    if isinstance(kind, WholeNumber):
        return str((kind.low + kind.high) // 2)
    return repr((kind.within.low + kind.within.high) / 2)


def _bad_texts(kind: Quantity | WholeNumber) -> st.SearchStrategy[str]:
    """Text that the argument must refuse: outside the range, not finite, or not a number at all."""
    not_a_number = st.text(max_size=12).filter(lambda text: not _parses(text, float))
    if isinstance(kind, WholeNumber):
        outside = st.integers(max_value=kind.low - 1) | st.integers(min_value=kind.high + 1)
        return outside.map(str) | not_a_number | st.sampled_from(["1.5", "1e3", "nan"])
    outside_floats = st.floats(allow_nan=True).filter(lambda value: not kind.within.contains(value))
    return outside_floats.map(repr) | not_a_number | st.sampled_from(["nan", "-inf", "1e999", "-1e308"])


def _valid_word(action: argparse.Action) -> str:
    """A value a non-numeric positional takes: a file, or a TRUCK/WINCH pair."""
    path = str(EXAMPLES / "paper-triangle.toml")
    if action.type in (None, str, Path):
        return path
    return "t1/w1"


def _parses(text: str, kind: Callable[[str], Any]) -> bool:
    try:
        kind(text)
    except ValueError:
        return False
    return True


def _argv(words: tuple[str, ...], parser: argparse.ArgumentParser, target: argparse.Action, bad: str) -> list[str]:
    """A command line that is valid except for ``bad`` given to ``target``."""
    argv = list(words)
    for action in parser._actions:
        if action.option_strings and action is not target:
            if action.required:
                count = action.nargs if isinstance(action.nargs, int) else 1
                value = (_valid_text(action.type) if isinstance(action.type, Quantity | WholeNumber)
                         else next(iter(action.choices)) if action.choices else str(EXAMPLES / "truck-t1.toml"))
                argv += [action.option_strings[0], *[value] * count]
            continue
        if action.option_strings:
            continue
        count = action.nargs if isinstance(action.nargs, int) else 1
        if isinstance(action.type, Quantity | WholeNumber):
            values = [_valid_text(action.type)] * count
        else:
            values = [_valid_word(action)] * count
        if action is target:
            values[0] = bad
        argv += values
    if target.option_strings:
        count = target.nargs if isinstance(target.nargs, int) else 1
        argv += [target.option_strings[0], bad, *[_valid_text(target.type)] * (count - 1)]
    if words[0] == "jog" and "--for" not in argv:
        argv += ["--for", "1"]
    return argv


def _report(request: pytest.FixtureRequest, examples: list[object]) -> None:
    """Print the number of examples a fuzz test ran (the closing notes quote them)."""
    assert examples, "no example ran"
    print(f"fuzz: {request.node.name}: {len(examples)} examples")


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    capsys.readouterr()
    code = run(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _assert_refused(argv: list[str], capsys: pytest.CaptureFixture[str], workdir: Path, codes: tuple[int, ...],
                    names: str = "") -> None:
    """``argv`` (and ``argv`` with --json) exit with one of ``codes``, one stderr line, and write nothing."""
    before = sorted(workdir.iterdir())
    code, _, err = _run(argv, capsys)
    lines = err.strip().splitlines()
    assert code in codes, (argv, code, err)
    assert len(lines) == 1 and lines[0].startswith("rdcr: "), (argv, err)
    assert names in lines[0], (argv, lines[0])
    code_json, out_json, _ = _run([*argv, "--json"], capsys)
    error = json.loads(out_json)["error"]
    assert code_json == code and error["message"] and error["code"] in ("invalid_input", "refused"), out_json
    assert sorted(workdir.iterdir()) == before, "an output file was written"


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("words", "parser", "action"), NUMERIC_ARGUMENTS,
                         ids=[f"{' '.join(w)} {a.option_strings[0] if a.option_strings else a.dest}"
                              for w, _, a in NUMERIC_ARGUMENTS])
def test_a_bad_number_on_the_command_line_is_refused(
    words: tuple[str, ...], parser: argparse.ArgumentParser, action: argparse.Action,
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest,
) -> None:
    monkeypatch.chdir(tmp_path)
    examples: list[object] = []  # a default output (rdcr-demo.png, <site>-planned.toml) would land here

    @FUZZ_ARGUMENT
    @given(bad=_bad_texts(action.type))
    def refused(bad: str) -> None:
        examples.append(bad)
        name = action.option_strings[0] if action.option_strings else ""
        shown = name if name and not bad.startswith("-") else ""
        _assert_refused(_argv(words, parser, action, bad), capsys, tmp_path, (2,), f"argument {shown}" if shown
                        else "")

    refused()
    _report(request, examples)


# ----------------------------------------------------------------------------------------- input files


def _leaves(node: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _leaves(value, (*path, key))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield from _leaves(value, (*path, index))
    else:
        yield path, node


def _replaced(data: Any, path: tuple[Any, ...], value: Any) -> Any:
    data = copy.deepcopy(data)
    node = data
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return data


# Absurd for every field of every file: beyond any range (2e7 m is the widest, a polygon vertex), or not finite.
ABSURD_NUMBERS = (st.floats(min_value=3e7, allow_infinity=True) | st.floats(max_value=-3e7, allow_infinity=True)
                  | st.just(math.nan) | st.integers(min_value=3 * 10**7, max_value=2**63 - 1)
                  | st.integers(min_value=-(2**63), max_value=-3 * 10**7))
WRONG_TYPES = st.sampled_from(["", "x", "1.0", True, [1, 2], {"a": 1}, [[1.0, 2.0]], 3.5e7])


class InputFile:
    """One kind of input file: an example to mutate and the command line that reads it."""

    def __init__(self, name: str, example: Path, argv: Callable[[Path, Path], list[str]], json_file: bool = False):
        self.name, self.example, self.argv, self.json_file = name, example, argv, json_file
        text = example.read_text()
        self.data = json.loads(text) if json_file else parse_toml(text, example)
        self.numeric = [path for path, value in _leaves(self.data)
                        if isinstance(value, int | float) and not isinstance(value, bool)]
        self.all = [path for path, _ in _leaves(self.data)]

    def encode(self, data: Any) -> bytes:
        """The file's bytes for ``data``."""
        return (json.dumps(data) if self.json_file else tomli_w.dumps(data)).encode()


def _site_geojson_folder(folder: Path) -> Path:
    """A site whose search area is the GeoJSON file input.geojson next to it."""
    site = parse_toml(example_site_text(), "site")
    site["search_area"] = {"geojson": "input.geojson"}
    (folder / "site.toml").write_text(tomli_w.dumps(site))
    return folder / "site.toml"


def _truck_example(folder: Path) -> Path:
    text = (EXAMPLES / "truck-t1.toml").read_text().replace('eds = "../hil/drives/rdcr_drive.eds"', f'eds = "{EDS}"')
    (folder / "truck-example.toml").write_text(text)
    return folder / "truck-example.toml"


def _input_files(folder: Path) -> list[InputFile]:
    robot, site = EXAMPLES / "paper-triangle.toml", EXAMPLES / "site-paper.toml"
    zones = folder / "zones-example.toml"
    zones.write_text('[[zone]]\nname = "crater"\npolygon_m = [[-6.0, 26.0], [6.0, 26.0], [6.0, 38.0]]\n')
    zones_json = folder / "zones-example.geojson"
    zones_json.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"name": "crater"}, "geometry": {
            "type": "Polygon", "coordinates": [[[7.4474, 46.9482], [7.4476, 46.9482], [7.4475, 46.9484]]]}}]}))
    area_json = folder / "area-example.geojson"
    area_json.write_text(json.dumps({"type": "Polygon", "coordinates": [
        [[7.44714, 46.94790], [7.44766, 46.94790], [7.44740, 46.94821], [7.44714, 46.94790]]]}))
    plan = ["plan-deployment", "--samples", "20", "-o", "plan.toml"]
    return [
        InputFile("robot", robot, lambda f, _: ["ik", str(f), "0", "0", "3"]),
        InputFile("site", site, lambda f, _: [*plan, str(f), str(robot)]),
        InputFile("measurements", EXAMPLES / "measurements-paper.toml",
                  lambda f, _: ["calibrate", "ground", str(robot), str(f), "-o", "calibrated.toml"]),
        InputFile("stretch test", EXAMPLES / "stretch-paper.toml",
                  lambda f, _: ["calibrate", "stretch", str(EXAMPLES / "paper-triangle-steel.toml"), str(f), "-o",
                                "roped.toml"]),
        InputFile("no-park zones", zones, lambda f, _: [*plan, str(site), str(robot), "--no-park", str(f)]),
        InputFile("no-park GeoJSON", zones_json, lambda f, _: [*plan, str(site), str(robot), "--no-park", str(f)],
                  json_file=True),
        InputFile("search-area GeoJSON", area_json,
                  lambda _, d: [*plan, str(_site_geojson_folder(d)), str(robot)], json_file=True),
        InputFile("truck file", _truck_example(folder), lambda f, _: ["winch", "status", "--config", str(f), "--hil"]),
    ]


FILE_KINDS = ["robot", "site", "measurements", "stretch test", "no-park zones", "no-park GeoJSON",
              "search-area GeoJSON", "truck file"]


@pytest.fixture
def input_file(request: pytest.FixtureRequest, tmp_path: Path) -> tuple[InputFile, Path]:
    examples = tmp_path / "examples"
    examples.mkdir()
    kind = next(item for item in _input_files(examples) if item.name == request.param)
    workdir = tmp_path / "work"
    workdir.mkdir()
    return kind, workdir


def _absurd_number(kind: InputFile) -> st.SearchStrategy[bytes]:
    def encode(path: tuple[Any, ...], value: Any) -> bytes:
        if kind.json_file and isinstance(value, float) and not math.isfinite(value):
            value = str(value)  # JSON has no NaN or infinity: the closest a GeoJSON file gets
        return kind.encode(_replaced(kind.data, path, value))

    return st.builds(encode, st.sampled_from(kind.numeric), ABSURD_NUMBERS)


def _wrong_type(kind: InputFile) -> st.SearchStrategy[bytes]:
    def encode(path: tuple[Any, ...], value: Any) -> bytes:
        node = kind.data
        for key in path:
            node = node[key]
        if type(node) is type(value) or (isinstance(node, int | float) and isinstance(value, float)):
            value = {"a": 1}  # the same type as the field's: not a wrong type
        return kind.encode(_replaced(kind.data, path, value))

    return st.builds(encode, st.sampled_from(kind.all), WRONG_TYPES)


def _random_bytes(kind: InputFile) -> st.SearchStrategy[bytes]:
    return st.binary(max_size=600) | st.text(max_size=300).map(str.encode)


MUTATIONS = {"absurd number": _absurd_number, "wrong type": _wrong_type, "random bytes": _random_bytes}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("mutation", MUTATIONS)
@pytest.mark.parametrize("input_file", FILE_KINDS, indirect=True)
def test_a_bad_input_file_is_refused(
    input_file: tuple[InputFile, Path], mutation: str, capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest,
) -> None:
    kind, workdir = input_file
    examples: list[object] = []
    monkeypatch.chdir(workdir)

    @FUZZ
    @given(content=MUTATIONS[mutation](kind))
    def refused(content: bytes) -> None:
        examples.append(content)
        for item in workdir.iterdir():
            shutil.rmtree(item) if item.is_dir() else item.unlink()
        path = workdir / ("input.geojson" if kind.json_file else "input.toml")
        path.write_bytes(content)
        _assert_refused(kind.argv(path, workdir), capsys, workdir, (2,))

    refused()
    _report(request, examples)
