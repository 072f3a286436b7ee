"""What a scan's camera saw, recorded in the site map while the scan's path runs.

A path request with a ``capture`` (``ScanCapture``: a camera of the robot file, the frame spacing, the ground's
z) starts a capture for its move. The recorder's thread follows the estimator: at the first estimate of the
move, then every ``frame_spacing_m`` of travel, where the platform comes to rest (a corner) and at the move's
end, it stores the camera's usable footprint
about the estimated position (``Camera.footprint_m`` at the camera's height above that ground) and its ground
sample distance with ``SiteMap.record_coverage``. The capture ends with the move (done, stopped or failed).
Writing is on this thread, never the estimator's or the supervisor's: the store commits with a full sync.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from coordinator.errors import InputError, RdcrError
from coordinator.model.camera import Camera
from coordinator.service.estimator import FusedState
from coordinator.service.periodic import PeriodicThread
from coordinator.sitemap.store import SiteMap
from firmware_host import wire as p

log = logging.getLogger(__name__)

POLL_PERIOD_S = 0.05
# At rest (a path's corner, its end) below this speed, a frame is due after this fraction of the frame spacing:
# the ends of a scan's passes are seen however the spacing falls along them.
REST_SPEED_MPS = 0.02
REST_FRAME_FRACTION = 0.1


@dataclass
class _Capture:
    move_id: str
    camera: Camera
    frame_spacing_m: float
    ground_z_m: float
    last_position_m: np.ndarray | None = None
    last_time_s: float | None = None
    frames: int = 0


def check_capture(capture: p.ScanCapture, cameras: tuple[Camera, ...],
                  waypoints_m: np.ndarray) -> Camera:
    """The robot's camera ``capture`` names; InputError for an unknown one, Refusal when it would be at or below
    the ground at a waypoint."""
    by_name = {camera.name: camera for camera in cameras}
    camera = by_name.get(capture.camera)
    if camera is None:
        known = ", ".join(by_name) or "none"
        raise InputError(f"path request: capture camera {capture.camera!r} is not a camera of the robot file "
                         f"(its cameras: {known})")
    for z_m in np.asarray(waypoints_m, dtype=float)[:, 2]:
        camera.optical_centre_height_m(float(z_m), capture.ground_z_m)
    return camera


class CoverageRecorder:
    """Records one capture at a time in ``site_map``; ``active_move_id()`` says which move runs (None: none)."""

    def __init__(self, site_map: SiteMap, latest: Callable[[], FusedState | None],
                 active_move_id: Callable[[], str | None], *, wall_clock: Callable[[], float] = time.time) -> None:
        self.site_map = site_map
        self._latest = latest
        self._active_move_id = active_move_id
        self._wall_clock = wall_clock
        self._lock = threading.Lock()
        self._capture: _Capture | None = None
        self.frames_recorded = 0
        self.last_error = ""
        self._thread = PeriodicThread("coverage-recorder", POLL_PERIOD_S, self.tick, log, "coverage recorder cycle")

    def start(self) -> None:
        """Start the recording thread."""
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (a running capture records no more frames)."""
        self._thread.close()

    def begin(self, move_id: str, camera: Camera, capture: p.ScanCapture) -> None:
        """Record ``camera``'s coverage while move ``move_id`` runs (a previous capture ends)."""
        with self._lock:
            self._capture = _Capture(move_id, camera, capture.frame_spacing_m, capture.ground_z_m)

    def status(self) -> dict[str, object]:
        """The capture running (move, camera, frames so far) or None, frames recorded in all, the last error."""
        with self._lock:
            capture = self._capture
            running = None if capture is None else {"move_id": capture.move_id, "camera": capture.camera.name,
                                                    "frames": capture.frames}
        return {"capture": running, "frames_recorded": self.frames_recorded, "error": self.last_error}

    def tick(self) -> None:
        """Record a frame when one is due (the first, one per frame spacing, the last); end a finished capture."""
        with self._lock:
            capture = self._capture
        if capture is None:
            return
        running = self._active_move_id() == capture.move_id
        state = self._latest()
        if state is not None and (state.time_s != capture.last_time_s):
            moved_m = (np.inf if capture.last_position_m is None
                       else float(np.linalg.norm(state.position_m[:2] - capture.last_position_m[:2])))
            at_rest = float(np.linalg.norm(state.velocity_mps)) < REST_SPEED_MPS
            rest_due = at_rest and moved_m >= REST_FRAME_FRACTION * capture.frame_spacing_m
            last_due = not running and capture.last_position_m is not None and moved_m > 0.0
            if (running and (moved_m >= capture.frame_spacing_m or rest_due)) or last_due:
                self._record(capture, state)
        if not running:
            with self._lock:
                if self._capture is capture:
                    self._capture = None
            log.info("capture of move %s ended: %d frame(s) of camera %s recorded", capture.move_id, capture.frames,
                     capture.camera.name)

    def _record(self, capture: _Capture, state: FusedState) -> None:
        camera = capture.camera
        try:
            height_m = camera.optical_centre_height_m(float(state.position_m[2]), capture.ground_z_m)
            footprint_m = camera.footprint_m(height_m) + state.position_m[:2]
            self.site_map.record_coverage(footprint_m, camera.ground_sample_distance_m(height_m), camera.name,
                                          self._wall_clock())
        except RdcrError as error:
            self.last_error = f"move {capture.move_id}: frame not recorded: {error}"
            log.warning("%s", self.last_error)
        else:
            capture.frames += 1
            self.frames_recorded += 1
        capture.last_position_m, capture.last_time_s = state.position_m.copy(), state.time_s
