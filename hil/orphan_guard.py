"""HIL child processes that die with the process that started them (Linux only, like the HIL).

Each HIL process (world, coordinator, agents) runs in its own session so that a test can signal it; when
the process that started it is SIGKILLed (a test timeout, a killed benchmark), nothing would end it.
``guarded_popen(argv, **popen_kwargs)`` starts ``argv`` through this module's launcher,
``python -m hil.orphan_guard PARENT_PID -- ARGV...``: it asks the kernel for SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)``), exits if the parent died before that (its parent PID is no longer
``PARENT_PID``), then execs ``ARGV``: same PID, same session, and the setting survives the exec.

Two pitfalls this avoids:

- The kernel sends the signal when the parent *thread* that forked the child ends, not the process. So
  every child is forked by one spawner thread that lives as long as the process, whichever thread asks
  (a test's helper thread, a thread pool worker).
- ``preexec_fn`` is unsafe in a process with threads (Zenoh's): the launcher keeps the plain fork/exec
  path of ``subprocess``.
"""

from __future__ import annotations

import concurrent.futures
import ctypes
import os
import queue
import signal
import subprocess
import sys
import threading
from typing import Any, NoReturn

_MODULE = "hil.orphan_guard"
_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>
PARENT_DEATH_SIGNAL = signal.SIGTERM  # what ``HilFleet.stop`` sends first: every child shuts down cleanly


class _Spawner:
    """Runs every ``Popen`` on one thread that never ends before the process does."""

    def __init__(self) -> None:
        self._requests: queue.SimpleQueue[tuple[list[str], dict[str, Any], concurrent.futures.Future]] = (
            queue.SimpleQueue())
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def popen(self, argv: list[str], kwargs: dict[str, Any]) -> subprocess.Popen:
        with self._lock:
            if self._thread is None or not self._thread.is_alive():  # first use, or in a forked child
                self._thread = threading.Thread(target=self._serve, name="hil-spawner", daemon=True)
                self._thread.start()
        done: concurrent.futures.Future = concurrent.futures.Future()
        self._requests.put((argv, kwargs, done))
        return done.result()

    def _serve(self) -> None:
        while True:
            argv, kwargs, done = self._requests.get()
            try:
                done.set_result(subprocess.Popen(argv, **kwargs))
            except BaseException as error:
                done.set_exception(error)


_SPAWNER = _Spawner()


def guarded_argv(argv: list[str], parent_pid: int) -> list[str]:
    """The launcher's command line that runs ``argv`` until the process ``parent_pid`` dies."""
    return [sys.executable, "-m", _MODULE, str(parent_pid), "--", *argv]


def guarded_popen(argv: list[str], **popen_kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen(argv, **popen_kwargs)`` whose process gets SIGTERM when this process dies."""
    return _SPAWNER.popen(guarded_argv(argv, os.getpid()), popen_kwargs)


def main(argv: list[str] | None = None) -> None:
    """The launcher: ``PARENT_PID -- COMMAND...``; exit 2 if it cannot guard, 127 if COMMAND cannot run."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) < 3 or args[1] != "--" or not args[0].isdigit():
        _fail(f"usage: python -m {_MODULE} PARENT_PID -- COMMAND [ARG...] (got {args!r})")
    parent_pid, command = int(args[0]), args[2:]
    if not sys.platform.startswith("linux"):
        _fail(f"needs Linux (prctl PR_SET_PDEATHSIG), not {sys.platform}")
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(_PR_SET_PDEATHSIG, int(PARENT_DEATH_SIGNAL), 0, 0, 0) != 0:
        _fail(f"prctl(PR_SET_PDEATHSIG) failed: {os.strerror(ctypes.get_errno())}")
    if os.getppid() != parent_pid:  # the parent died before prctl: no signal would come
        _fail(f"parent {parent_pid} is gone; not starting {command[0]}")
    try:
        os.execvp(command[0], command)
    except OSError as error:
        _fail(f"cannot run {command[0]}: {error}", 127)


def _fail(message: str, code: int = 2) -> NoReturn:
    print(f"{_MODULE}: {message}", file=sys.stderr)
    sys.exit(code)

if __name__ == "__main__":
    main()
