"""``rdcr demo``: the whole system on the HIL, from power-on to teardown.

The one command that reaches into all three packages (the CLI entry point may): it starts the HIL
(``hil.fleet``) and drives the coordinator through the same requests as the fleet commands.

Plans a scan of the example site's search area from the robot file's visible camera (the footprint plan of
``rdcr scan``: its coverage and duration are shown first), brings up the HIL fleet of the paper's example
(world with drives and plant, coordinator, one agent process per truck), waits until every truck is present
and its clock synchronised, homes every winch at the known length, flies the scan through the coordinator
(the same request the `rdcr` CLI sends), prints a live status table, then measures the true platform path
from the plant against the planned one (and how far it strayed outside the area), writes a plot of planned
vs actual path and the pair tensions, and tears everything down.

The whole area takes about three minutes at the field's 0.5 m/s (the plan printed first says how long);
``--speed`` up to 1 m/s shortens it (the coordinator is started with that limit), but on a loaded machine
the emulated drives' 5 cm following-error window then trips on a stall of the world process.

``--console`` serves the crew's console (``rdcr console``) on the demo's coordinator while the scan flies, and
keeps the HIL running with the console open after it, until Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from coordinator.cli.console import add_listen_flag
from coordinator.cli.fleet import format_status
from coordinator.cli.main import CommandResult, Quantity
from coordinator.cli.scan import format_plan, scan_capture
from coordinator.client import CoordinatorClient
from coordinator.errors import InputError, Refusal
from coordinator.model import limits
from coordinator.model.camera import Camera
from coordinator.model.polygons import signed_distance_m
from coordinator.model.robot import load_robot
from coordinator.model.site import Site, load_site
from coordinator.motion.path_runner import MoveState
from coordinator.motion.planner import MotionLimits, PlannerConfig
from coordinator.search.coverage import CoveragePlan, plan_coverage
from coordinator.sitemap.plot import plot_site_map
from coordinator.sitemap.store import SiteMap, seen_ground
from firmware_host import wire as p
from firmware_host.wire.key_file import load_keyring
from hil.physics.measure import PlantLog, deviation_stats, distance_to_polyline

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = ROOT / "examples"
START_M = (0.0, 0.0, 1.0)
SCAN_HEIGHT_M = 7.5
SCAN_OVERLAP = 0.3
DEFAULT_SPEED_MPS = 0.5
START_ATTEMPTS = 3
# The scan may run this much longer than planned (a loaded machine) before the demo gives up on it.
_END_WAIT_FACTOR = 2.0
_END_WAIT_EXTRA_S = 60.0
# The camera's preview stream the demo maps (4096 x 3000 binned to 1024 x 750), and the estimates' longest gap.
STREAM_BINNING = 4
ESTIMATE_GAP_S = 0.5


@dataclass(frozen=True)
class DemoResult:
    """What the demo measured."""

    waypoints_m: np.ndarray
    plan: CoveragePlan
    duration_s: float
    outside_area_m: float  # how far the platform (its control point) strayed outside the search area, at most
    deviation_rms_m: float
    deviation_p99_m: float
    deviation_max_m: float
    final_error_m: float
    frames_recorded: int  # camera frames the coordinator recorded in the site map during the scan
    recorded_coverage: float  # the fraction of the search area those frames' footprints cover
    plot_path: Path | None
    map_plot_path: Path | None
    workdir: Path
    live_map: LiveMap | None = None  # the mosaic of the scan's frames, when one was asked for

    def summary(self) -> dict[str, Any]:
        """JSON-able summary."""
        return {
            "waypoints_m": self.waypoints_m.tolist(), "duration_s": self.duration_s,
            "plan": {key: value for key, value in self.plan.to_dict().items() if key not in ("waypoints_m",
                                                                                            "approach_m")},
            "outside_area_mm": self.outside_area_m * 1e3,
            "path_deviation_mm": {"rms": self.deviation_rms_m * 1e3, "p99": self.deviation_p99_m * 1e3,
                                  "max": self.deviation_max_m * 1e3},
            "final_error_mm": self.final_error_m * 1e3,
            "site_map": {"frames_recorded": self.frames_recorded, "recorded_coverage": self.recorded_coverage},
            "plot": str(self.plot_path) if self.plot_path else None,
            "map_plot": str(self.map_plot_path) if self.map_plot_path else None, "workdir": str(self.workdir),
            "live_map": None if self.live_map is None else self.live_map.summary(),
        }


@dataclass(frozen=True)
class LiveMap:
    """The scan's mosaic (``coordinator.mapper``) from the HIL camera's frames, placed from the estimates."""

    geotiff_path: Path
    png_path: Path
    frames: int
    placed: int
    registered: int
    registration_rms_px: float  # the mosaic against the site's ground image, in mosaic pixels
    resolution_m: float

    def summary(self) -> dict[str, Any]:
        """JSON-able summary."""
        return {"geotiff": str(self.geotiff_path), "png": str(self.png_path), "frames": self.frames,
                "placed": self.placed, "registered": self.registered,
                "registration_rms_px": self.registration_rms_px, "resolution_m": self.resolution_m}


class _EstimateTrack:
    """The coordinator's estimates as they arrive (wall clock), for the frames' estimated positions."""

    def __init__(self, client: CoordinatorClient) -> None:
        self._times_s: list[float] = []
        self._positions_m: list[tuple[float, float, float]] = []
        self._subscriber = client.subscribe_estimate(self._on_estimate)

    def _on_estimate(self, estimate: p.Estimate, sent_s: float) -> None:
        self._times_s.append(time.time())
        self._positions_m.append(estimate.position_m)

    def close(self) -> None:
        """Stop listening."""
        self._subscriber.undeclare()

    def position_at(self, time_s: float) -> np.ndarray | None:
        """The estimate at ``time_s`` (UNIX), interpolated; None outside what was heard or across a gap."""
        times = np.array(self._times_s)
        index = int(np.searchsorted(times, time_s))
        if index == 0 or index == len(times) or times[index] - times[index - 1] > ESTIMATE_GAP_S:
            return None
        positions = np.array(self._positions_m)
        return np.array([np.interp(time_s, times, positions[:, axis]) for axis in range(3)])


def build_live_map(site: Site, camera: Camera, times_s: np.ndarray, positions_m: np.ndarray,
                   estimate_m: Callable[[float], np.ndarray | None], spacing_m: float, directory: Path,
                   geotiff_path: Path) -> LiveMap:
    """Render the HIL camera's frames along the flown path (the plant's truth), map them from the estimates with
    ``coordinator.mapper``, write the GeoTIFF and a PNG beside it, and measure the mosaic against the ground."""
    import cv2

    from coordinator.mapper.export import write_geotiff
    from coordinator.mapper.mapper import Frame, Mapper, Placement
    from coordinator.mapper.quality import checkpoint_offsets_px, rms_px
    from hil.camera.render import Renderer
    from hil.camera.scan import flight_frames

    if site.ground_image is None:
        raise InputError(f"{site.source}: no [ground_image] for the HIL camera to render")
    ground = site.ground_image.load(site.frame)
    frames = flight_frames(Renderer(camera, ground), times_s, positions_m, spacing_m, estimate_m)
    reach_m = float(np.abs(camera.footprint_m(SCAN_HEIGHT_M)).max()) + 1.0
    low, high = site.search_area_m.min(axis=0) - reach_m, site.search_area_m.max(axis=0) + reach_m
    resolution_m = round(camera.ground_sample_distance_m(
        camera.optical_centre_height_m(SCAN_HEIGHT_M)), 4)
    mapper = Mapper(directory, (camera,), (float(low[0]), float(low[1]), float(high[0]), float(high[1])),
                    resolution_m)
    placements = [mapper.add_frame(Frame(camera.name, frame.time_s, frame.image), frame.estimated_position_m)
                  for frame in frames]
    mapper.commit()
    write_geotiff(mapper.mosaic, site.frame, geotiff_path)
    raster, weight = mapper.mosaic.raster()
    pixels = raster.pixels if raster.pixels.ndim == 3 else np.repeat(raster.pixels[..., None], 3, axis=2)
    alpha = np.where(weight > 0.0, 255, 0).astype(np.uint8)[..., None]
    png_path = geotiff_path.with_suffix(".png")
    cv2.imwrite(str(png_path), np.concatenate([pixels[..., ::-1], alpha], axis=2))
    return LiveMap(geotiff_path, png_path, len(frames), sum(isinstance(p_, Placement) for p_ in placements),
                   mapper.stats.registered, rms_px(checkpoint_offsets_px(mapper, ground)), resolution_m)


@dataclass(frozen=True)
class _ConsoleHold:
    """On leaving the demo's HIL (the scan done or failed, not interrupted): wait there for Ctrl-C, the console
    open."""

    url: str
    show: Callable[[str], None]

    def __call__(self, kind: type[BaseException] | None, *exc: object) -> bool:
        if kind is not KeyboardInterrupt:
            self.show(f"scan {'done' if kind is None else 'ended'}: the HIL keeps running with the console open at "
                      f"{self.url}; Ctrl-C ends the demo")
            with contextlib.suppress(KeyboardInterrupt):
                signal.pause()
        return False


def run_demo(workdir: Path | None = None, plot_path: Path | None = None, speed_mps: float = DEFAULT_SPEED_MPS,
             show: Callable[[str], None] = print, map_plot_path: Path | None = None,
             mosaic_path: Path | None = None, console_listen: tuple[str, int] | None = None) -> DemoResult:
    """Run the demo; ``show`` receives the plan and the live status text. Every process ends before it returns.
    ``map_plot_path``: where to draw the site map the scan recorded (``rdcr map show``'s figure);
    ``mosaic_path``: where to write the scan's mosaic as a GeoTIFF (a PNG beside it);
    ``console_listen``: serve the console there during the scan, and after it until Ctrl-C."""
    from hil.fleet import (  # the HIL only for this command
        HilFleet,
        bring_up,
        start_move,
        wait_move_end,
    )

    workdir = Path(workdir or tempfile.mkdtemp(prefix="rdcr-demo-"))
    robot_path = EXAMPLES / "paper-triangle.toml"
    robot = load_robot(robot_path)
    site = load_site(EXAMPLES / "site-paper.toml")
    camera = robot.cameras[0]
    plan = plan_coverage(robot, camera, site.search_area_m, height_m=SCAN_HEIGHT_M, overlap=SCAN_OVERLAP,
                         config=PlannerConfig(limits=MotionLimits(speed_mps=speed_mps)), start_m=START_M)
    show(format_plan(plan, camera.kind))
    waypoints = np.vstack([plan.approach_m[:-1], plan.waypoints_m])
    fleet = HilFleet(robot_path, [EXAMPLES / f"truck-{t}.toml" for t in ("t1", "t2", "t3")],
                     EXAMPLES / "site-paper.toml", workdir, START_M,
                     clock_offsets_s={"t1": 0.0, "t2": 0.037, "t3": -0.021},
                     clock_drifts_ppm={"t1": 0.0, "t2": 40.0, "t3": -25.0},  # the field's 1 ms clock bound
                     max_speed_mps=speed_mps)
    last_shown = [0.0]

    def live(status: dict[str, Any]) -> None:
        if time.monotonic() - last_shown[0] >= (0.5 if sys.stdout.isatty() else 2.0):
            last_shown[0] = time.monotonic()
            show(format_status(status))

    with fleet, contextlib.ExitStack() as console_open:
        show(f"HIL fleet up: world, coordinator at {fleet.endpoint}, agents t1 t2 t3 (logs in {workdir})")
        if console_listen is not None:
            from coordinator.console.server import Console, ConsoleThread

            console = console_open.enter_context(ConsoleThread(Console(robot, site, fleet.site_map_path,
                                                                       fleet.endpoint, console_listen)))
            show(f"console at {console.url}")
            console_open.push(_ConsoleHold(console.url, show))
        with CoordinatorClient(fleet.endpoint, site.name, timeout_s=20.0, sender="rdcr-demo",
                               keyring=load_keyring(fleet.key_path)) as client:
            try:
                bring_up(client, robot, START_M, show=live)
            except (TimeoutError, RuntimeError) as error:
                raise Refusal(f"demo: {error}") from None
            show(f"scanning the site's search area: {plan.passes} passes at z = {SCAN_HEIGHT_M} m, "
                 f"{plan.speed_mps:.2f} m/s, about {plan.duration_s:.0f} s")
            plant_log = PlantLog(fleet.plant_log_path)
            mark = plant_log.mark()
            estimates = _EstimateTrack(client)
            request = p.PathRequest([tuple(map(float, w)) for w in waypoints[1:]], plan.speed_mps,
                                    capture=scan_capture(plan))
            reply = start_move(client, request, START_ATTEMPTS, show=live, on_refusal=lambda attempt, refused: show(
                f"scan refused (attempt {attempt} of {START_ATTEMPTS}): {refused.message}"))
            if not reply.ok:
                raise Refusal(f"demo: scan refused: {reply.message}")
            began = time.monotonic()
            move = wait_move_end(client, reply.move_id, _END_WAIT_FACTOR * plan.duration_s + _END_WAIT_EXTRA_S, live)
            if move["state"] != MoveState.DONE:
                raise Refusal(f"demo: the scan ended {move['state']}: {move['reason']}")
            duration_s = time.monotonic() - began
            estimates.close()
            show(format_status(client.request(p.StatusRequest()).data))
        records = plant_log.since(mark)
    positions = records.position_m
    deviation = deviation_stats(positions, waypoints)
    times = records.t_s - records.t_s[0]
    outside_m = max(0.0, float(np.max(signed_distance_m(site.search_area_m, positions))))
    if plot_path is not None:
        write_plot(plot_path, waypoints, positions, times, records.tension_n, robot.keys, site.search_area_m, plan)
    with SiteMap(fleet.site_map_path, site) as site_map:
        frames = site_map.coverage()
        area = shapely.Polygon(site.search_area_m)
        recorded_coverage = float(shapely.intersection(seen_ground(frames), area).area / area.area)
        if map_plot_path is not None:
            plot_site_map(map_plot_path, site_map, site, robot=robot, scan_height_m=SCAN_HEIGHT_M)
    live_map = None
    if mosaic_path is not None:
        show(f"mapping the scan: the HIL camera's frames ({camera.name} binned {STREAM_BINNING}x{STREAM_BINNING}) "
             "placed from the coordinator's estimates")
        stream = camera.binned(STREAM_BINNING)
        live_map = build_live_map(site, stream, records.t_s, positions, estimates.position_at,
                                  min(stream.footprint_size_m(SCAN_HEIGHT_M)) * (1.0 - SCAN_OVERLAP) / 2.0,
                                  workdir / "map", mosaic_path)
    return DemoResult(waypoints, plan, duration_s, outside_m, deviation.rms_m, deviation.p99_m, deviation.max_m,
                      float(np.linalg.norm(positions[-1] - waypoints[-1])), len(frames), recorded_coverage,
                      plot_path, map_plot_path, workdir, live_map)


def write_plot(path: Path, waypoints_m: np.ndarray, positions_m: np.ndarray, times_s: np.ndarray,
               tensions_n: np.ndarray, keys: list[str], area_m: np.ndarray, plan: CoveragePlan) -> None:
    """Planned vs actual path (top view, over the search area and what the camera sees, and height) and pair
    tensions over time, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, (top, height, tension) = plt.subplots(1, 3, figsize=(15, 4.5))
    seen = [part for part in shapely.get_parts(shapely.intersection(plan.seen, shapely.Polygon(area_m)))
            if isinstance(part, shapely.Polygon)]
    for number, part in enumerate(seen):
        top.fill(*part.exterior.xy, color="C2", alpha=0.2, lw=0, label="seen by the camera" if number == 0 else None)
    top.fill(*np.vstack([area_m, area_m[:1]]).T, fill=False, ec="0.4", lw=1, label="search area")
    for number, part in enumerate(plan.uncovered):
        top.fill(*part.polygon.exterior.xy, color="C3", alpha=0.3, lw=0, label="not seen" if number == 0 else None)
    top.plot(waypoints_m[:, 0], waypoints_m[:, 1], "k--", lw=1, label="planned")
    top.plot(positions_m[:, 0], positions_m[:, 1], "C0", lw=1.5, label="actual (plant)")
    top.set(xlabel="x (m)", ylabel="y (m)", title="path, top view", aspect="equal")
    top.legend()
    deviation_mm = distance_to_polyline(positions_m, waypoints_m) * 1e3
    height.plot(times_s, positions_m[:, 2], "C0", label="z (m)")
    height.set(xlabel="time (s)", ylabel="z (m)", title="height and path deviation")
    twin = height.twinx()
    twin.plot(times_s, deviation_mm, "C3", lw=0.8, label="deviation (mm)")
    twin.set_ylabel("deviation from planned path (mm)")
    for index, key in enumerate(keys):
        tension.plot(times_s, tensions_n[:, index], label=key)
    tension.set(xlabel="time (s)", ylabel="pair tension (N)", title="pair tensions")
    tension.legend()
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def _demo(args: argparse.Namespace) -> CommandResult:
    if args.speed <= 0 or args.speed > 1.0:
        raise InputError(f"--speed must be within (0, 1] m/s, got {args.speed}")
    show = (lambda text: None) if args.json else (lambda text: print(text, flush=True))
    result = run_demo(args.workdir, args.png, args.speed, show, args.map_png, args.mosaic,
                      args.listen if args.console else None)
    summary = result.summary()
    deviation = summary["path_deviation_mm"]
    text = (f"scan done in {result.duration_s:.1f} s (planned {result.plan.duration_s:.1f} s), camera coverage "
            f"{result.plan.coverage * 100:.1f} % of the search area planned, {result.recorded_coverage * 100:.1f} % "
            f"recorded in the site map ({result.frames_recorded} frames); the platform strayed "
            f"{summary['outside_area_mm']:.1f} mm outside it at most; path deviation from the plan (plant): "
            f"RMS {deviation['rms']:.2f} mm, p99 {deviation['p99']:.2f} mm, max {deviation['max']:.2f} mm; "
            f"final error {summary['final_error_mm']:.2f} mm"
            + (f"; plot: {result.plot_path}" if result.plot_path else "")
            + (f"; site map: {result.map_plot_path}" if result.map_plot_path else "")
            + (f"; mosaic: {result.live_map.geotiff_path} and {result.live_map.png_path.name} ({result.live_map.placed}"
               f" of {result.live_map.frames} frames, {result.live_map.registered} registered, "
               f"{result.live_map.registration_rms_px:.2f} px RMS against the ground image at "
               f"{result.live_map.resolution_m * 1e3:.1f} mm/px)" if result.live_map else "")
            + f"; logs: {result.workdir}")
    return CommandResult(summary, text)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``rdcr demo``."""
    demo = subparsers.add_parser("demo", help="run the whole system on the HIL: home, scan, measure, tear down")
    demo.add_argument("--png", type=Path, default=Path("rdcr-demo.png"), help="plot of planned vs actual path")
    demo.add_argument("--map-png", dest="map_png", type=Path, default=Path("rdcr-demo-map.png"),
                      help="the site map the scan recorded: coverage, workspace, trucks (default %(default)s)")
    demo.add_argument("--mosaic", type=Path, default=Path("rdcr-demo-mosaic.tif"),
                      help="the scan's mosaic from the HIL camera: a GeoTIFF, and a PNG beside it "
                           "(default %(default)s)")
    demo.add_argument("--workdir", type=Path, default=None, help="where logs go (default: a new temp folder)")
    demo.add_argument("--speed", type=Quantity(limits.SPEED_MPS), default=DEFAULT_SPEED_MPS,
                      help="scan speed, m/s (default %(default)s, the field's)")
    demo.add_argument("--console", action="store_true",
                      help="serve the crew's console during the scan, and keep the HIL running with it after the "
                           "scan until Ctrl-C")
    add_listen_flag(demo, "--console-listen")
    demo.set_defaults(handler=_demo)
