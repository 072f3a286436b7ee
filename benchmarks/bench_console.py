"""Benchmark of the crew's console on the HIL fleet: how fresh the page is, how smoothly it draws, and whether
an open console slows the e-stop.

    python -m benchmarks.bench_console [--trucks 4|3] [--seconds 20] [--estops 8]

The HIL fleet as processes, ``rdcr console`` as its own process, the page in headless Chromium (the system's
``/usr/bin/chromium``). Four trucks (default): ``examples/square-4pair.toml``, a square site and a fourth truck
file written into the work folder from ``truck-t3.toml``; the platform holds at its start, because the HIL's
quasi-static plant leaves two diagonal pairs slack with four pairs (their slack faults show on the page, as
alarms). Three trucks: the paper's example, the platform flying back and forth between two points.

- state age at the page: the coordinator stamps each estimate with its wall clock when it publishes it (the
  header time); the page records, when it draws a state, its wall clock and that estimate's time: age = drawn
  - published, one clock on one machine (p50 / p99; goal p99 < 100 ms);
- frame time: the intervals between the page's animation frames while it draws the live state (p50 / p95;
  goal p95 < 33 ms), and the page's own work per state drawn (its share of a frame);
- e-stop latency from the CLI (the request ``rdcr estop`` sends, from this process) to the last truck's agent
  logging its latch (1 ms log resolution), interleaved: no console at all, and the console with its page open
  (each e-stop 3 s after the console started or stopped);
- the CPU the console process and Chromium take meanwhile (a share of one core).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
import tomllib
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from benchmarks.bench_fleet import first_after_s, log_times_s, process_cpu_s
from benchmarks.common import write_results
from coordinator.client import CoordinatorClient
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from firmware_host.wire.transport import free_tcp_endpoint
from hil.fleet import HilFleet, bring_up, start_move, wait_move_end, wait_ready, wait_status

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
CHROMIUM = "/usr/bin/chromium"
START_M = (0.0, 0.0, 3.0)
TARGETS_M = ((4.0, 2.0, 3.5), (-4.0, -2.0, 2.5))
SETTLE_S = 3.0  # a console's start (its page loading, its first workspace) is over by then
GOALS = {"state_age_p99_ms": 100.0, "frame_p95_ms": 33.0}
SQUARE_TRUCKS_M = {"t1": (-25.0, -25.0), "t2": (25.0, -25.0), "t3": (25.0, 25.0), "t4": (-25.0, 25.0)}


def four_truck_files(workdir: Path) -> tuple[Path, Path, list[Path]]:
    """The four-pair robot, a square site around it and a truck file per truck (t4 from t3's)."""
    site = {"name": "square-example",
            "frame": {"origin_latitude_deg": 46.948, "origin_longitude_deg": 7.4474, "origin_height_m": 590.0},
            "search_area": {"polygon_m": [[-20.0, -20.0], [20.0, -20.0], [20.0, 20.0], [-20.0, 20.0]]},
            "truck": [{"name": name, "position_m": [x, y, 0.0]} for name, (x, y) in SQUARE_TRUCKS_M.items()]}
    site_path = workdir / "site-square.toml"
    site_path.write_text(tomli_w.dumps(site))
    trucks = [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)]
    t4 = tomllib.loads(trucks[2].read_text())
    t4["truck_id"], t4["bus"]["channel"] = "t4", "rdcr-t4"
    for winch in t4["winches"].values():
        winch["eds"] = str((EXAMPLES / winch["eds"]).resolve())
    trucks.append(workdir / "truck-t4.toml")
    trucks[3].write_text(tomli_w.dumps(t4))
    return EXAMPLES / "square-4pair.toml", site_path, trucks


def _browser_pids() -> list[int]:
    """Playwright's driver, a child of this process, and everything below it: the browser (Linux ``/proc``)."""
    children: dict[int, list[int]] = {}
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        children.setdefault(int(fields[1]), []).append(int(stat.parent.name))
    todo = [pid for pid in children.get(os.getpid(), [])
            if b"playwright" in Path(f"/proc/{pid}/cmdline").read_bytes()]
    found = list(todo)
    while todo:
        found.extend(below := children.get(todo.pop(), []))
        todo.extend(below)
    return found


def _cpu_s(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        try:
            total += process_cpu_s(pid)
        except (OSError, IndexError):  # ended meanwhile
            continue
    return total


def _stats_ms(values_s: list[float], percentile: float) -> dict[str, float | int | None]:
    if not values_s:
        return {"n": 0, "p50_ms": None, f"p{percentile:g}_ms": None, "max_ms": None}
    array = np.array(values_s) * 1e3
    return {"n": len(array), "p50_ms": float(np.percentile(array, 50)),
            f"p{percentile:g}_ms": float(np.percentile(array, percentile)), "max_ms": float(array.max())}


def _serving(url: str) -> bool:
    try:
        with urllib.request.urlopen(url, timeout=1.0) as response:
            return response.status == 200
    except OSError:  # urllib's URLError included
        return False


class ConsoleRun:
    """``rdcr console`` for the fleet as a process, and a Chromium page on it."""

    def __init__(self, fleet: HilFleet, robot_path: Path, site_path: Path, workdir: Path) -> None:
        port = int(free_tcp_endpoint().rsplit(":", 1)[1])
        self.url = f"http://127.0.0.1:{port}/"
        self.log_path = workdir / "console.log"
        with self.log_path.open("w") as log:
            self.process = subprocess.Popen(
                [str(Path(sys.executable).parent / "rdcr"), "console", "--connect", fleet.endpoint, "--site",
                 str(site_path), "--robot", str(robot_path), "--map", str(fleet.site_map_path), "--listen",
                 f"127.0.0.1:{port}"], stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.page: Any = None

    def open(self, browser: Any) -> None:
        """A page on the console once it serves (within 30 s), connected."""
        deadline = time.monotonic() + 30.0
        while not _serving(self.url):
            if time.monotonic() > deadline or self.process.poll() is not None:
                raise RuntimeError(f"rdcr console not serving at {self.url}: {self.log_path.read_text()[-500:]}")
            time.sleep(0.1)
        self.page = browser.new_page(viewport={"width": 1400, "height": 900})
        self.page.goto(self.url)
        self.page.wait_for_function("document.getElementById('link').textContent === 'connected'", timeout=30_000)

    def close(self) -> None:
        if self.page is not None:
            self.page.close()
            self.page = None

    def stop(self) -> None:
        self.close()
        self.process.terminate()
        try:
            self.process.wait(timeout=10.0)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait(timeout=10.0)


def fly(client: CoordinatorClient, seconds: float) -> int:
    """Moves back and forth between TARGETS_M for ``seconds``; how many completed."""
    done, end_s = 0, time.monotonic() + seconds
    while time.monotonic() < end_s:
        wait_ready(client)
        reply = start_move(client, p.MoveRequest(TARGETS_M[done % 2], speed_mps=0.5))
        if reply.ok:
            done += wait_move_end(client, reply.move_id, 60.0)["state"] == "done"
    return done


def estop_latency_s(fleet: HilFleet, client: CoordinatorClient) -> float | None:
    """``rdcr estop``'s request, ``SETTLE_S`` after the last change (a console started or stopped) -> the last
    truck's agent logging its latch; then reset."""
    time.sleep(SETTLE_S)
    event_s = time.time()
    client.request(p.EStopRequest(reason="bench console"))
    latched = []
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline and len(latched) < len(fleet.truck_paths):
        latched = [t for name, entry in fleet.processes.items() if name.startswith("agent-")
                   if (t := first_after_s(log_times_s(entry.log_path, "e-stop latched"), event_s)) is not None]
        time.sleep(0.05)
    client.request(p.ResetRequest())
    wait_status(client, lambda data: not data["estop_latched"], 10.0, "the e-stop reset")
    return max(latched) - event_s if len(latched) == len(fleet.truck_paths) else None


def run(trucks: int, seconds: float, estops: int) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    workdir = Path(tempfile.mkdtemp(prefix="rdcr-bench-console-"))
    if trucks == 4:
        robot_path, site_path, truck_paths = four_truck_files(workdir)
    else:
        robot_path, site_path = EXAMPLES / "paper-triangle.toml", EXAMPLES / "site-paper.toml"
        truck_paths = [EXAMPLES / f"truck-t{i}.toml" for i in (1, 2, 3)]
    from coordinator.model.robot import load_robot

    robot = load_robot(robot_path)
    fleet = HilFleet(robot_path, truck_paths, site_path, workdir / "hil", START_M)
    console: ConsoleRun | None = None
    with fleet, sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=CHROMIUM, headless=True,
                                             args=["--no-sandbox"] if os.geteuid() == 0 else [])
        with CoordinatorClient(fleet.endpoint, fleet.site_name, timeout_s=20.0, sender="bench-console",
                               keyring=load_keyring(fleet.key_path)) as client:
            bring_up(client, robot, START_M)
            try:
                console = ConsoleRun(fleet, robot_path, site_path, workdir)
                console.open(browser)
                console.page.evaluate("for (const k of ['frames', 'draws', 'received']) "
                                      "window.consoleStats[k].length = 0")
                browser_pids = _browser_pids()
                cpu_before_s = {"console": _cpu_s([console.process.pid]), "chromium": _cpu_s(browser_pids)}
                began_s = time.monotonic()
                if trucks == 4:
                    moves = 0
                    console.page.wait_for_timeout(seconds * 1e3)
                else:
                    moves = fly(client, seconds)
                wall_s = time.monotonic() - began_s
                cpu_share = {"console": (_cpu_s([console.process.pid]) - cpu_before_s["console"]) / wall_s,
                             "chromium": (_cpu_s(browser_pids) - cpu_before_s["chromium"]) / wall_s}
                stats = console.page.evaluate("window.consoleStats")
                ages = [wall_ms / 1e3 - sent_s for wall_ms, sent_s in stats["received"]]
                frames = [interval / 1e3 for interval in stats["frames"]]
                draws = [duration / 1e3 for duration in stats["draws"]]
                with_console, without = [], []
                for trial in range(2 * estops):  # interleaved: both see the same load
                    if trial % 2 == 0:  # no console at all
                        console.stop()
                    else:
                        console = ConsoleRun(fleet, robot_path, site_path, workdir)
                        console.open(browser)
                    (without if trial % 2 == 0 else with_console).append(estop_latency_s(fleet, client))
            finally:
                if console is not None:
                    console.stop()
                browser.close()
    return {
        "trucks": len(truck_paths), "seconds": seconds, "moves_done": moves, "workdir": str(workdir),
        "state_age": _stats_ms(ages, 99), "frame_time": _stats_ms(frames, 95), "draw_time": _stats_ms(draws, 95),
        "load_average": os.getloadavg(), "cpu_share_of_a_core": cpu_share,
        "estop_without_console": _stats_ms([v for v in without if v is not None], 99),
        "estop_with_console": _stats_ms([v for v in with_console if v is not None], 99),
        "estop_missed": sum(v is None for v in without + with_console),
    }


def format_report(report: dict[str, Any]) -> str:
    """The report as a table."""
    age, frame = report["state_age"], report["frame_time"]
    rows = [("state age at the page (estimate -> drawn)", age, "p99_ms", f"< {GOALS['state_age_p99_ms']:g} ms"),
            ("frame time in headless Chromium", frame, "p95_ms", f"< {GOALS['frame_p95_ms']:g} ms"),
            ("the page's work per state drawn", report["draw_time"], "p95_ms", "-"),
            ("e-stop, CLI -> every truck latched, no console", report["estop_without_console"], "p99_ms", "-"),
            ("e-stop, CLI -> every truck latched, console open", report["estop_with_console"], "p99_ms", "-")]
    fmt = lambda v: "-" if v is None else f"{v:.1f}"  # noqa: E731
    lines = [f"{'what':<50}{'n':>6}{'p50 ms':>9}{'tail':>6}{'tail ms':>9}{'max ms':>9}  goal"]
    for name, stats, tail, goal in rows:
        met = ""
        if goal != "-" and stats[tail] is not None:
            met = "  met" if stats[tail] < float(goal.split()[1]) else "  NOT MET"
        lines.append(f"{name:<50}{stats['n']:>6}{fmt(stats['p50_ms']):>9}{tail[1:-3]:>6}{fmt(stats[tail]):>9}"
                     f"{fmt(stats['max_ms']):>9}  {goal}{met}")
    share = report["cpu_share_of_a_core"]
    lines.append(f"CPU while the page is open: rdcr console {share['console'] * 100:.0f} %, Chromium "
                 f"{share['chromium'] * 100:.0f} % of a core")
    lines.append(f"{report['trucks']} trucks, {report['moves_done']} moves in {report['seconds']:g} s, "
                 f"{report['estop_missed']} e-stop(s) not seen on every truck; load average "
                 f"{', '.join(f'{v:.1f}' for v in report['load_average'])} on {os.cpu_count()} cores; "
                 f"logs in {report['workdir']}")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trucks", type=int, choices=(3, 4), default=4, help="the square site or the paper's")
    parser.add_argument("--seconds", type=float, default=20.0, help="how long the platform flies with the page open")
    parser.add_argument("--estops", type=int, default=8, help="e-stops with and without the console, each")
    args = parser.parse_args()
    report = run(args.trucks, args.seconds, args.estops)
    print(format_report(report))
    print(f"results: {write_results('console', [], extra=report)}")


if __name__ == "__main__":
    main()
