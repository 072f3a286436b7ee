"""The live map against its ground image: registration error, seam offset, and the mapper's time per frame.

    python -m benchmarks.bench_mapper [--spacing 1.0] [--pose-sigma 0.003] [--seed 7] [--baseline-frames 8]
                                      [--geotiff FILE]

The example site's scan (``plan_coverage``: the robot file's nadir lens and sensor width, cropped to 16:9, at
7.5 m with 30 % overlap) is rendered from the site's ground image (``hil.camera``) at 1920x1080 and at 960x540,
a frame every ``--spacing`` metres of the path (a subsample of the camera's 10 frames/s), with a position
estimate off the truth by Gaussian noise of ``--pose-sigma`` per horizontal axis that the mapper does not know.
Each frame goes to the mapper as a JPEG (quality 90) with its estimated position, into a mosaic at the
camera's ground pixel. Measured against the ground image:

- registration error: the mosaic's offset from the ground image (resampled on the mosaic's grid) at
  checkpoints every 64 mosaic pixels (phase correlation of 64-pixel patches), RMS in mosaic pixels (goal <= 2);
- seam offset: consecutive frames, each orthorectified where the mapper placed it, at 64-pixel patches of
  their overlap, RMS in pixels (goal <= 2);
- speed, on one core (this process pinned to one CPU, OpenCV on one thread): each frame's wall time in
  ``Mapper.add_frame`` (decode, orthorectification, registration, blending, the periodic commit of tiles)
  as frames per second, against the real-time budget of a frame in the map within 1 s of its capture (goal
  >= 1x), against every frame of a 10 frames/s stream, and against the mapper with its orthorectification
  maps exact at every pixel (the naive way, interleaved frame by frame over the first ``--baseline-frames``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.common import Row, format_table, write_results
from coordinator.mapper.export import write_geotiff
from coordinator.mapper.mapper import Frame, Mapper, Placement
from coordinator.mapper.quality import checkpoint_offsets_px, rms_px, seam_offsets_px
from coordinator.model.camera import Camera, parse_camera
from coordinator.model.robot import load_robot
from coordinator.model.site import load_site
from coordinator.search.coverage import plan_coverage
from hil.camera.render import Renderer
from hil.camera.scan import scan_frames

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"
HEIGHT_M = 7.5
OVERLAP = 0.3
RESOLUTIONS_PX = ((1920, 1080), (960, 540))
LATENCY_BUDGET_S = 1.0
STREAM_RATE_HZ = 10.0
GOAL_PX = 2.0


def cropped(camera: Camera, width_px: int, height_px: int) -> Camera:
    """The camera's lens and sensor width, its sensor cropped to ``width_px`` x ``height_px`` square pixels."""
    table = camera.to_dict()
    sensor_width_mm = table["sensor_size_mm"][0]
    table.update(resolution_px=[width_px, height_px], sensor_size_mm=[sensor_width_mm,
                                                                      sensor_width_mm * height_px / width_px])
    return parse_camera(table, "bench", f"{camera.name} {width_px}x{height_px}")


def _mapper(directory: Path, camera: Camera, extent_m: tuple[float, float, float, float],
            **options: Any) -> Mapper:
    resolution_m = round(camera.ground_sample_distance_m(HEIGHT_M + camera.mounting_offset_m[2]), 4)
    return Mapper(directory, (camera,), extent_m, resolution_m, **options)


def run_resolution(camera: Camera, waypoints_m: np.ndarray, speed_mps: float, args: argparse.Namespace,
                   work: Path, geotiff: Path | None) -> dict[str, Any]:
    site = load_site(EXAMPLES / "site-paper.toml")
    ground = site.ground_image.load(site.frame)
    started = time.perf_counter()
    frames = scan_frames(Renderer(camera, ground, seed=args.seed), waypoints_m, args.spacing, speed_mps,
                         args.pose_sigma, seed=args.seed)
    render_s = time.perf_counter() - started
    encoded = [cv2.imencode(".jpg", f.image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes() for f in frames]
    reach_m = max(np.abs(camera.footprint_m(HEIGHT_M)).max(axis=0)) + 1.0
    extent = (float(waypoints_m[:, 0].min() - reach_m), float(waypoints_m[:, 1].min() - reach_m),
              float(waypoints_m[:, 0].max() + reach_m), float(waypoints_m[:, 1].max() + reach_m))
    mapper = _mapper(work / f"map-{camera.resolution_px[0]}", camera, extent)
    baseline = _mapper(work / f"exact-{camera.resolution_px[0]}", camera, extent, map_step_px=1)
    times_s, baseline_s, placements = [], [], []
    for index, (frame, data) in enumerate(zip(frames, encoded, strict=True)):
        item = Frame(camera.name, frame.time_s, data)
        start = time.perf_counter()
        placements.append(mapper.add_frame(item, frame.estimated_position_m))
        times_s.append(time.perf_counter() - start)
        if index < args.baseline_frames:
            start = time.perf_counter()
            baseline.add_frame(item, frame.estimated_position_m)
            baseline_s.append(time.perf_counter() - start)
    start = time.perf_counter()
    mapper.commit()
    commit_s = time.perf_counter() - start
    placed = [p for p in placements if isinstance(p, Placement)]
    registration = checkpoint_offsets_px(mapper, ground)
    seams = np.concatenate([seam_offsets_px(mapper, camera, (a.image, pa.position_m), (b.image, pb.position_m))
                            for a, b, pa, pb in zip(frames, frames[1:], placements, placements[1:], strict=False)
                            if isinstance(pa, Placement) and isinstance(pb, Placement)])
    truth_error_m = [np.linalg.norm(np.asarray(p.position_m[:2]) - f.true_position_m[:2])
                     for p, f in zip(placements, frames, strict=True) if isinstance(p, Placement)]
    estimate_error_m = [np.linalg.norm(f.estimated_position_m[:2] - f.true_position_m[:2]) for f in frames]
    if geotiff is not None:
        write_geotiff(mapper.mosaic, site.frame, geotiff.with_name(f"{geotiff.stem}-{camera.resolution_px[0]}.tif"))
    return {
        "resolution_px": list(camera.resolution_px), "frames": len(frames), "placed": len(placed),
        "registered": mapper.stats.registered, "fallbacks": dict(mapper.stats.fallbacks),
        "dropped": dict(mapper.stats.dropped), "mosaic_resolution_m": mapper.mosaic.grid.resolution_m,
        "mosaic_px": [mapper.mosaic.grid.cols, mapper.mosaic.grid.rows],
        "registration_rms_px": rms_px(registration), "checkpoints": int(np.isfinite(registration).all(axis=1).sum()),
        "seam_rms_px": rms_px(seams), "seam_patches": int(np.isfinite(seams).all(axis=1).sum()),
        "placed_error_rms_m": float(np.sqrt(np.mean(np.square(truth_error_m)))),
        "estimate_error_rms_m": float(np.sqrt(np.mean(np.square(estimate_error_m)))),
        "frame_median_s": float(np.median(times_s)), "frame_p95_s": float(np.percentile(times_s, 95)),
        "frame_max_s": float(np.max(times_s)), "final_commit_s": commit_s, "render_s": render_s,
        "paired_median_s": float(np.median(times_s[: len(baseline_s)])),
        "baseline_median_s": float(np.median(baseline_s)) if baseline_s else None,
    }


def _rows(result: dict[str, Any]) -> list[Row]:
    width, height = result["resolution_px"]
    operation = f"map a {width}x{height} frame"
    rate = 1.0 / result["frame_median_s"]
    note = (f"median {result['frame_median_s'] * 1e3:.0f} ms, p95 {result['frame_p95_s'] * 1e3:.0f} ms, "
            f"max {result['frame_max_s'] * 1e3:.0f} ms over {result['frames']} frames, one core")
    rows = [Row(operation, "Mapper.add_frame (JPEG in)", rate, f"budget: in the map within {LATENCY_BUDGET_S:g} s",
                1.0 / LATENCY_BUDGET_S, goal_ratio=1.0, note=note),
            Row(operation, "Mapper.add_frame (JPEG in)", rate, f"every frame of a {STREAM_RATE_HZ:g} frames/s stream",
                STREAM_RATE_HZ, note="" if rate >= STREAM_RATE_HZ else
                "below 1x: on one core the mapper keeps up with a subsample of the stream (key frames)")]
    if result["baseline_median_s"]:
        rows.append(Row(operation, "maps exact every 16 px", 1.0 / result["paired_median_s"],
                        "maps exact at every pixel", 1.0 / result["baseline_median_s"],
                        note="interleaved frame by frame over the first frames"))
    return rows


def format_quality(results: list[dict[str, Any]]) -> str:
    """The registration and seam figures as a table."""
    header = ["frames", "placed", "registered", "mosaic px", "registration RMS px", "checkpoints", "seam RMS px",
              "seam patches", "estimate err mm", "placed err mm", "goal", "met"]
    lines = []
    for r in results:
        met = r["registration_rms_px"] <= GOAL_PX and r["seam_rms_px"] <= GOAL_PX
        lines.append([f"{r['resolution_px'][0]}x{r['resolution_px'][1]}: {r['frames']}", str(r["placed"]),
                      str(r["registered"]), f"{r['mosaic_resolution_m'] * 1e3:.1f} mm",
                      f"{r['registration_rms_px']:.2f}",
                      str(r["checkpoints"]), f"{r['seam_rms_px']:.2f}", str(r["seam_patches"]),
                      f"{r['estimate_error_rms_m'] * 1e3:.1f}", f"{r['placed_error_rms_m'] * 1e3:.1f}",
                      f"<= {GOAL_PX:g} px", "yes" if met else "NO"])
    widths = [max(len(c) for c in column) for column in zip(header, *lines, strict=True)]
    rows = [header, ["-" * w for w in widths], *lines]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)) for row in rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--spacing", type=float, default=1.0, help="metres of path between frames (default 1.0)")
    parser.add_argument("--pose-sigma", type=float, default=0.003, help="estimate error per axis, m (0.003)")
    parser.add_argument("--seed", type=int, default=7)
    parser.add_argument("--baseline-frames", type=int, default=8, help="frames the exact-map baseline maps")
    parser.add_argument("--geotiff", type=Path, help="also write each mosaic as FILE-<width>.tif")
    args = parser.parse_args(argv)
    os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # at most one core
    cv2.setNumThreads(1)
    robot = load_robot(EXAMPLES / "paper-triangle.toml")
    site = load_site(EXAMPLES / "site-paper.toml")
    full_hd = cropped(robot.cameras[0], *RESOLUTIONS_PX[0])
    plan = plan_coverage(robot, full_hd, site.search_area_m, height_m=HEIGHT_M, overlap=OVERLAP)
    started = time.perf_counter()
    results, rows = [], []
    with tempfile.TemporaryDirectory(prefix="bench-mapper-") as work:
        for width, height in RESOLUTIONS_PX:
            result = run_resolution(cropped(robot.cameras[0], width, height), plan.waypoints_m, plan.speed_mps,
                                    args, Path(work), args.geotiff)
            results.append(result)
            rows += _rows(result)
    print(f"scan: {plan.passes} passes, {plan.path_length_m:.0f} m at {plan.speed_mps:.2f} m/s, a frame every "
          f"{args.spacing:g} m, estimate error {args.pose_sigma * 1e3:g} mm per axis")
    print(format_quality(results))
    print()
    print(format_table(rows, unit="frames/s"))
    path = write_results("mapper", rows, {"results": results, "spacing_m": args.spacing,
                                          "pose_sigma_m": args.pose_sigma, "seed": args.seed,
                                          "passes": plan.passes, "path_length_m": plan.path_length_m,
                                          "wall_s": time.perf_counter() - started})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
