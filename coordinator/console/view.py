"""What the console page shows, as plain JSON-able data.

- ``scene``: the site and the robot as drawn in the top view (outline, search area, trucks, poles, pulleys,
  the platform's attachments), sent once per connection;
- ``live_state``: a status reply and the latest estimate in the page's words: per truck its presence, clock
  health, telemetry age, each winch's tension against its window, drive state, faults; the move with its
  progress and ETA; the alarms; what is stale;
- ``WorkspaceBands``: the wrench-feasible workspace's boundary at the platform's height, computed once per
  height band;
- ``map_view``: markers and the ground the cameras have seen, from the site map store.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from coordinator.client import clock_health, not_ready_besides_move
from coordinator.model.robot import Robot
from coordinator.model.site import Site
from coordinator.model.workspace import workspace_slices, wrench_condition
from coordinator.sitemap.store import SiteMap, seen_ground
from firmware_host import wire as p

# Telemetry or an estimate older than the coordinator's own limit is stale.
STALE_AFTER_S = p.DEFAULT_TELEMETRY_MAX_AGE_S
# The console polls the status at 10 Hz: a reply older than this means the coordinator is not answering.
STATUS_STALE_AFTER_S = 1.0
HEIGHT_BAND_M = 0.25  # the workspace boundary is computed once per band of the platform's height
WORKSPACE_STEP_M = 0.5  # its grid step (the boundary is good to half of it)
COVERAGE_TOLERANCE_M = 0.05  # the seen ground is simplified to this before it is sent
SCENE_MARGIN_M = 5.0  # around the outline and the pulleys in the top view


def _points(array: np.ndarray) -> list[list[float]]:
    return np.round(np.asarray(array, dtype=float), 3).tolist()


def scene(robot: Robot, site: Site) -> dict[str, Any]:
    """The static drawing: site outline and search area, trucks with their poles and pulleys, the platform."""
    trucks = []
    for truck in dict.fromkeys(pair.truck for pair in robot.pairs):
        pairs = [pair for pair in robot.pairs if pair.truck == truck]
        parked = next((t.position_m for t in site.trucks if t.name == truck and t.position_m is not None), None)
        pulleys = np.vstack([pair.pulleys_m for pair in pairs])
        trucks.append({"name": truck, "base_m": None if parked is None else _points(parked[:2]),
                       "pole_top_m": _points(pulleys.mean(axis=0)),
                       "pairs": [{"pair": pair.key, "winch": pair.winch, "pulleys_m": _points(pair.pulleys_m)}
                                 for pair in pairs]})
    corners = np.vstack([site.outline_m, site.search_area_m, robot.virtual_pulleys_m[:, :2]])
    low, high = corners.min(axis=0) - SCENE_MARGIN_M, corners.max(axis=0) + SCENE_MARGIN_M
    return {"site": site.name, "robot": robot.name, "robot_hash": robot.model_hash(),
            "outline_m": _points(site.outline_m), "search_area_m": _points(site.search_area_m),
            "trucks": trucks, "pairs": robot.keys, "attachments_m": _points(robot.attachments_m),
            "bounds_m": {"min": _points(low), "max": _points(high)}}


@dataclass
class Estimate:
    """The latest estimate the coordinator published, and when it arrived here (this process's clock)."""

    position_m: list[float]
    velocity_mps: list[float]
    sent_s: float  # the coordinator's clock when published
    received_s: float  # time.monotonic() here when it arrived

    @classmethod
    def of(cls, estimate: p.Estimate, sent_s: float, received_s: float) -> Estimate:
        return cls(list(estimate.position_m), list(estimate.velocity_mps), sent_s, received_s)


def _tension_state(tension_n: float, window: dict[str, Any] | None) -> str:
    if window is None:
        return "unknown"
    if tension_n < window["min_tension_n"]:
        return "slack"
    return "overload" if tension_n > window["max_tension_n"] else "ok"


def _truck(truck: dict[str, Any], alarms: list[str]) -> dict[str, Any]:
    age_s = truck["telemetry_age_s"]
    stale = age_s is None or age_s > STALE_AFTER_S
    if not truck["present"]:
        alarms.append(f"truck {truck['name']} lost: {truck['absent_reason'] or 'not present'}")
    elif stale:
        alarms.append(f"truck {truck['name']}: telemetry stale"
                      + ("" if age_s is None else f" ({age_s:.1f} s old)"))
    winches = []
    for winch in truck["winches"]:
        window = truck["limits"].get(winch["winch"])
        state = _tension_state(winch["tension_n"], window)
        pair = f"{truck['name']}/{winch['winch']}"
        if state in ("slack", "overload"):
            alarms.append(f"pair {pair} {state}: {winch['tension_n']:.0f} N outside "
                          f"{window['min_tension_n']:.0f}-{window['max_tension_n']:.0f} N")
        winches.append({"pair": pair, "winch": winch["winch"], "tension_n": winch["tension_n"],
                        "min_tension_n": None if window is None else window["min_tension_n"],
                        "max_tension_n": None if window is None else window["max_tension_n"],
                        "tension_state": state, "length_m": winch["length_m"] if winch["homed"] else None,
                        "rate_mps": winch["rate_mps"], "drive_state": winch["drive_state"], "mode": winch["mode"],
                        "homed": winch["homed"], "fault": winch["fault"]})
    uncertainty_s = truck["clock_uncertainty_s"]
    return {"name": truck["name"], "present": truck["present"], "clock": clock_health(uncertainty_s),
            "clock_synchronised": uncertainty_s is not None, "telemetry_age_s": age_s, "stale": stale,
            "winches": winches, "faults": truck["faults"]}


def _move(move: dict[str, Any] | None) -> dict[str, Any] | None:
    if move is None:
        return None
    remaining_s = max(0.0, move["starts_in_s"]) + (1.0 - move["progress"]) * move["duration_s"]
    active = move["state"] in ("starting", "running", "stopping")
    return {"move_id": move["move_id"], "state": move["state"], "reason": move["reason"],
            "progress": move["progress"], "duration_s": move["duration_s"],
            "eta_s": remaining_s if active else None, "target_m": move["target_m"]}


def live_state(status: dict[str, Any] | None, status_received_s: float | None, estimate: Estimate | None,
               problem: str = "", now_s: float | None = None) -> dict[str, Any]:
    """The page's state from the latest status reply (received at ``status_received_s``, this process's clock)
    and the latest published estimate; ``problem``: why there is no fresh status (no coordinator answers)."""
    now = time.monotonic() if now_s is None else now_s
    alarms: list[str] = []
    status_age_s = None if status_received_s is None else now - status_received_s
    if status is None or status_age_s is None or status_age_s > STATUS_STALE_AFTER_S:
        alarms.append(f"coordinator not answering{': ' + problem if problem else ''}")
    position = velocity = sent_s = None
    estimate_age_s = None
    if estimate is not None:
        position, velocity, sent_s = estimate.position_m, estimate.velocity_mps, estimate.sent_s
        estimate_age_s = now - estimate.received_s
    elif status is not None and status.get("estimate"):
        position, velocity = status["estimate"]["position_m"], status["estimate"]["velocity_mps"]
        estimate_age_s = status["estimate"]["age_s"] + (status_age_s or 0.0)
    state: dict[str, Any] = {
        "type": "state", "status_age_s": status_age_s, "problem": problem,
        "estimate": None if position is None else {
            "position_m": position, "speed_mps": math.hypot(*velocity), "sent_s": sent_s, "age_s": estimate_age_s,
            "stale": estimate_age_s > STALE_AFTER_S},
    }
    if status is None:
        return {**state, "alarms": alarms, "trucks": [], "move": None, "estop": None, "ready": False,
                "not_ready": [], "robot_hash": "", "coverage_frames": 0}
    if status["estop_latched"]:
        alarms.append(f"e-stop latched: {status['estop_reason'] or 'no reason given'}")
    trucks = [_truck(truck, alarms) for truck in status["trucks"]]
    alarms.extend(status["faults"])
    if position is None:
        alarms.append(f"end-effector position unknown: {status.get('estimate_error') or 'no estimate'}")
    elif state["estimate"]["stale"]:
        alarms.append(f"end-effector estimate stale ({estimate_age_s:.1f} s old)")
    return {**state, "alarms": alarms, "trucks": trucks, "move": _move(status["move"]),
            "estop": {"latched": status["estop_latched"], "reason": status["estop_reason"]},
            "ready": status["ready"], "not_ready": not_ready_besides_move(status), "robot_hash": status["robot_hash"],
            "coverage_frames": status["coverage"]["frames_recorded"]}


def _rings(geometry: shapely.Geometry) -> list[dict[str, Any]]:
    """Polygons of a shapely geometry as exterior and hole rings (lists of [x, y])."""
    return [{"exterior_m": _points(np.asarray(part.exterior.coords)[:-1, :2]),
             "holes_m": [_points(np.asarray(ring.coords)[:-1, :2]) for ring in part.interiors]}
            for part in shapely.get_parts(geometry) if isinstance(part, shapely.Polygon) and not part.is_empty]


class WorkspaceBands:
    """The boundary of the robot's wrench-feasible workspace at a height, one computation per height band."""

    def __init__(self, robot: Robot) -> None:
        self.robot = robot
        self._condition = wrench_condition(robot)
        self._bands: dict[float, dict[str, Any]] = {}

    @staticmethod
    def band_m(z_m: float) -> float:
        """The height band ``z_m`` falls in (its centre)."""
        return round(round(z_m / HEIGHT_BAND_M) * HEIGHT_BAND_M, 6)

    def boundary(self, band_m: float) -> dict[str, Any]:
        """``{"type": "workspace", "z_m", "polygons"}``: the slice at the band's height (computed once)."""
        if band_m not in self._bands:
            (ws_slice,) = workspace_slices(self.robot, self._condition, [band_m], step_m=WORKSPACE_STEP_M)
            self._bands[band_m] = {"type": "workspace", "z_m": band_m,
                                   "polygons": [polygon.to_dict() for polygon in ws_slice.polygons]}
        return self._bands[band_m]


def map_view(path: Path, site: Site) -> dict[str, Any]:
    """Active markers and the camera coverage of the site map at ``path`` (nothing yet if there is no file)."""
    if not path.exists():
        return {"type": "map", "markers": [], "coverage": [], "frames": 0, "note": f"no site map at {path} yet"}
    with SiteMap(path, site) as site_map:
        markers = [{"name": marker.name, "kind": marker.kind, "position_m": list(marker.position_m[:2]),
                    "note": marker.note} for marker in site_map.markers()]
        records = site_map.coverage()
    seen = shapely.simplify(seen_ground(records), COVERAGE_TOLERANCE_M) if records else shapely.Polygon()
    return {"type": "map", "markers": markers, "coverage": _rings(seen), "frames": len(records), "note": ""}
