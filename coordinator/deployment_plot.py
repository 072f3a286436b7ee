"""The planner's figure, drawn like the paper's: the site, the trucks and crossbars, the workspace slice
at the working height, the rule-of-thumb triangle, no-park zones and what is left uncovered.

Drawn with matplotlib's object API (no pyplot, no global backend state), so it is safe in a service.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from coordinator.deployment import DeploymentPlan, buffer_outline_m, point_margin, polygon_centroid_m
from coordinator.errors import InputError

SLICE_RESOLUTION = 220


def _closed(polygon_m: np.ndarray) -> np.ndarray:
    return np.vstack([polygon_m, polygon_m[:1]])


def plot_deployment(plan: DeploymentPlan, path: str | Path, *, title: str = "") -> Path:
    """Write the plan's PNG to ``path`` and return it."""
    request = plan.request
    trucks = plan.placement.trucks_m
    robot = plan.placement.robot
    everything = np.vstack([trucks, request.area_m, *[zone.polygon_m for zone in request.no_park]])
    low, high = everything.min(axis=0), everything.max(axis=0)
    pad = 0.08 * float(np.max(high - low))
    low, high = low - pad, high + pad
    xs = np.linspace(low[0], high[0], SLICE_RESOLUTION)
    ys = np.linspace(low[1], high[1], SLICE_RESOLUTION)
    grid_x, grid_y = np.meshgrid(xs, ys)
    points = np.column_stack([grid_x.ravel(), grid_y.ravel(), np.full(grid_x.size, request.working_height_m)])
    margin = point_margin(request, robot, points).reshape(grid_x.shape)

    figure = Figure(figsize=(8.0, 8.0), dpi=110)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot(1, 1, 1)
    axes.contourf(grid_x, grid_y, margin, levels=[0.0, np.inf], colors=["#b7e4b0"])
    axes.contour(grid_x, grid_y, margin, levels=[0.0], colors=["#2e7d32"], linewidths=1.2)
    axes.plot([], [], color="#2e7d32", label=f"workspace slice at z = {request.working_height_m:g} m")
    for k, zone in enumerate(request.no_park):
        outline = _closed(zone.polygon_m)
        axes.fill(outline[:, 0], outline[:, 1], facecolor="none", edgecolor="#c62828", hatch="//",
                  label="no-park zone" if k == 0 else None)
        axes.annotate(zone.name, zone.polygon_m.mean(axis=0), color="#c62828", ha="center", fontsize=8)
    area = _closed(request.area_m)
    axes.plot(area[:, 0], area[:, 1], color="black", linewidth=1.8, label="search area")
    if request.margin_m > 0:
        ring = buffer_outline_m(request.area_m, request.margin_m)
        axes.plot(ring[:, 0], ring[:, 1], color="black", linewidth=0.8, linestyle="--",
                  label=f"{request.margin_m:g} m margin")
    if len(trucks) == 3:
        midpoints = _closed((trucks + np.roll(trucks, -1, axis=0)) / 2)
        axes.plot(midpoints[:, 0], midpoints[:, 1], color="#1565c0", linestyle=":", linewidth=1.2,
                  label="rule of thumb (midpoint triangle)")
    order = np.argsort(np.arctan2(*(trucks - trucks.mean(axis=0)).T[::-1]))
    polygon = _closed(trucks[order])
    axes.plot(polygon[:, 0], polygon[:, 1], color="#616161", linewidth=0.8, label="truck polygon")
    centre = polygon_centroid_m(request.area_m)
    for pair, truck in zip(robot.pairs, trucks, strict=True):
        for pulley in pair.pulleys_m:  # the cables to the end-effector over the area's centre
            axes.plot([pulley[0], centre[0]], [pulley[1], centre[1]], color="#9e9e9e", linewidth=0.4)
        axes.plot(pair.pulleys_m[:, 0], pair.pulleys_m[:, 1], color="#e65100", linewidth=4.0, solid_capstyle="butt")
        axes.plot(truck[0], truck[1], marker="s", color="#e65100", markersize=7)
        axes.annotate(pair.truck, truck, textcoords="offset points", xytext=(8, 8), fontsize=10, weight="bold")
    axes.plot([], [], color="#e65100", linewidth=4.0, label="truck and crossbar")
    uncovered = plan.coverage.uncovered_m
    if len(uncovered):
        axes.scatter(uncovered[:, 0], uncovered[:, 1], s=6, color="#d50000", label="not covered", zorder=5)
    coverage = plan.coverage
    axes.set_title(title or (
        f"{100 * coverage.fraction:.1f} % covered" + (" with margin" if coverage.covered_with_margin else "")
        + f", truck perimeter {plan.placement.perimeter_m:.1f} m"))
    axes.set_xlabel("x east (m)")
    axes.set_ylabel("y north (m)")
    axes.set_aspect("equal")
    axes.set_xlim(low[0], high[0])
    axes.set_ylim(low[1], high[1])
    axes.grid(True, linewidth=0.3)
    axes.legend(loc="upper left", fontsize=7, framealpha=0.85)
    path = Path(path)
    try:
        figure.savefig(path, bbox_inches="tight")
    except OSError as error:
        raise InputError(f"cannot write the figure {path}: {error.strerror or error}") from None
    return path
