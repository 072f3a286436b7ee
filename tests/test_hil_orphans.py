"""A SIGKILLed parent leaves no HIL process behind: world, coordinator and agents all end (hil.orphan_guard).

The parent is a real Python process that starts the paper example's HilFleet from a helper thread which
then ends (the kernel's parent-death signal follows the forking *thread*: the fleet must outlive it), checks
that the world still answers, prints every child's PID and waits. The test SIGKILLs it and polls /proc
until every process of the children's sessions is gone.
"""

from __future__ import annotations

import contextlib
import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers.fleet import ROBOT_FILE, SITE_FILE, START_M, TRUCK_FILES

pytestmark = pytest.mark.hil

PARENT = """
import json, os, sys, threading, time
from pathlib import Path
from hil.fleet import HilFleet

robot, trucks, site, workdir, start = json.loads(sys.argv[1])
fleet = HilFleet(Path(robot), [Path(t) for t in trucks], Path(site), Path(workdir), tuple(start))
failures, thread_ids = [], []

def start_fleet():
    thread_ids.append(threading.get_native_id())
    try:
        fleet.start()
    except BaseException as error:
        failures.append(repr(error))

starter = threading.Thread(target=start_fleet)
starter.start()
starter.join()
if failures:
    sys.exit(f"fleet start failed: {failures[0]}")
# The starting thread is gone from the kernel's view too: a signal tied to it has been sent by now.
deadline = time.monotonic() + 10.0
while os.path.exists(f"/proc/self/task/{thread_ids[0]}"):
    if time.monotonic() > deadline:
        sys.exit("the starting thread did not end")
    time.sleep(0.01)
fleet.plant_position_m()  # raises if the world died with the starting thread
print(json.dumps({name: entry.process.pid for name, entry in fleet.processes.items()}), flush=True)
threading.Event().wait()
"""
START_TIMEOUT_S = 35.0
EXIT_TIMEOUT_S = 15.0


def _stat(pid: int) -> tuple[str, int, int, int] | None:
    """(state, parent PID, session ID, start time) of process ``pid``; None if there is none."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2:].split()
    return fields[0], int(fields[1]), int(fields[3]), int(fields[19])


def _processes() -> dict[int, tuple[str, int, int, int]]:
    found = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit() and (stat := _stat(int(entry))) is not None:
            found[int(entry)] = stat
    return found


def _running(identities: set[tuple[int, int]]) -> set[tuple[int, int]]:
    """The (PID, start time) identities still running (a zombie has ended; a reused PID is another process)."""
    running = set()
    for pid, started in identities:
        stat = _stat(pid)
        if stat is not None and stat[3] == started and stat[0] not in ("Z", "X"):
            running.add((pid, started))
    return running


def _sessions_members(sessions: set[int]) -> set[tuple[int, int]]:
    """Every process in one of ``sessions`` (each fleet child leads its own), grandchildren included."""
    return {(pid, stat[3]) for pid, stat in _processes().items() if stat[2] in sessions and stat[0] not in "ZX"}


def _describe(identities: set[tuple[int, int]]) -> str:
    lines = []
    for pid, _ in sorted(identities):
        with contextlib.suppress(OSError):
            lines.append(f"{pid}: {Path(f'/proc/{pid}/cmdline').read_bytes().replace(bytes(1), b' ')[:160]!r}")
    return "; ".join(lines)


def _read_line(process: subprocess.Popen, timeout_s: float) -> str:
    assert process.stdout is not None
    with selectors.DefaultSelector() as selector:
        selector.register(process.stdout, selectors.EVENT_READ)
        if not selector.select(timeout_s):
            raise AssertionError(f"the parent printed no PIDs within {timeout_s} s")
    return process.stdout.readline()


@pytest.mark.timeout(60)
def test_every_fleet_process_ends_when_its_parent_is_sigkilled(tmp_path: Path):
    workdir = tmp_path / "hil"
    spec = [str(ROBOT_FILE), [str(path) for path in TRUCK_FILES], str(SITE_FILE), str(workdir), list(START_M)]
    parent_log = (tmp_path / "parent.log").open("w")
    parent = subprocess.Popen([sys.executable, "-c", PARENT, json.dumps(spec)], stdout=subprocess.PIPE,
                              stderr=parent_log, text=True, start_new_session=True)
    parent_log.close()
    members: set[tuple[int, int]] = set()
    try:
        line = _read_line(parent, START_TIMEOUT_S)
        assert line, f"the parent exited {parent.wait()}: {(tmp_path / 'parent.log').read_text()[-3000:]}"
        pids = json.loads(line)
        assert set(pids) == {"world", "links", "coordinator", "agent-t1", "agent-t2", "agent-t3"}
        members = _sessions_members(set(pids.values()))
        assert {pid for pid, _ in members} >= set(pids.values()), "a fleet process ended before the kill"
        assert all(_stat(pid)[1] == parent.pid for pid in pids.values())  # the launcher exec'd: same PID

        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(timeout=5.0)
        deadline = time.monotonic() + EXIT_TIMEOUT_S
        while running := _running(members):
            assert time.monotonic() < deadline, (
                f"still running {EXIT_TIMEOUT_S} s after the parent's SIGKILL: {_describe(running)}")
            time.sleep(0.05)
    finally:
        # Whatever failed: the parent's children (found by parent PID while it lives) and every member of
        # their sessions get SIGKILL.
        children = {pid for pid, stat in _processes().items() if stat[1] == parent.pid}
        members |= _sessions_members(children | {pid for pid, _ in members})
        with contextlib.suppress(ProcessLookupError):
            os.killpg(parent.pid, signal.SIGKILL)
        parent.wait(timeout=5.0)
        for pid, _ in _running(members):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        if parent.stdout is not None:
            parent.stdout.close()
