"""Where to put calibration ground points: information of a point, greedy design, placement quality.

For the linearised model each ground point k contributes to the pole tops' (virtual pulleys')
information the Schur complement of its own position out of its joint information::

    I_k = Jv^T W Jv - Jv^T W Jg (Jg^T W Jg + Lambda_k)^-1 Jg^T W Jv

with W = 1 / sigma_L^2, Jv / Jg the length Jacobians (unit vectors) and Lambda_k the survey
information (zero for an unsurveyed pose). The sum over points plus the priors' information is the
inverse of the Cramer-Rao bound of the pole tops. The suggestion greedily adds the candidate that
shrinks the worst pole top's sqrt(trace) bound the most (minimax A-optimal design).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from coordinator.calibration.ground import PoleTopPrior, pole_top_prior
from coordinator.model.polygons import angular_order_m, polygon_contains
from coordinator.model.robot import Robot
from coordinator.model.statics import equilibrium_feasible

# A weak prior (sigma 100 m) that keeps an undetermined information matrix invertible in the greedy search.
_REGULARISATION_SIGMA_M = 100.0
DEFAULT_CANDIDATE_SPACING_M = 2.0
# Candidates keep this distance from the edge of the static-equilibrium workspace (cables stay well taut).
DEFAULT_WORKSPACE_MARGIN_M = 1.0
# The default candidate region: the pole tops' horizontal polygon shrunk about its centre.
_DEFAULT_REGION_SCALE = 0.9


def point_information(
    virtual_m: np.ndarray, ground_m: np.ndarray, length_sigma_m: float, survey_sigma_m: np.ndarray | None
) -> np.ndarray:
    """Information (c, 3n, 3n) on the virtual pulleys (n, 3) of each of c ground points (c, 3)."""
    ground = np.asarray(ground_m, dtype=float).reshape(-1, 3)
    n = len(virtual_m)
    offsets = virtual_m[None, :, :] - ground[:, None, :]
    units = offsets / np.linalg.norm(offsets, axis=2, keepdims=True)  # (c, n, 3)
    weight = 1.0 / length_sigma_m**2
    jv = np.zeros((len(ground), n, 3 * n))
    for i in range(n):
        jv[:, i, 3 * i : 3 * i + 3] = units[:, i, :]
    jg = -units
    own = weight * np.einsum("cni,cnj->cij", jg, jg)
    if survey_sigma_m is not None:
        own = own + np.diag(1.0 / np.asarray(survey_sigma_m, dtype=float) ** 2)[None]
    cross = weight * np.einsum("cnv,cng->cvg", jv, jg)  # (c, 3n, 3)
    direct = weight * np.einsum("cnv,cnw->cvw", jv, jv)
    return direct - cross @ np.linalg.solve(own, np.transpose(cross, (0, 2, 1)))


def prior_information(priors: list[PoleTopPrior | None]) -> np.ndarray:
    """Information (3n, 3n) of the pole-top priors (block diagonal)."""
    information = np.zeros((3 * len(priors), 3 * len(priors)))
    for i, prior in enumerate(priors):
        if prior is not None:
            information[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] = np.diag(1.0 / prior.sigma_m**2)
    return information


def pole_top_sigmas_m(information: np.ndarray) -> np.ndarray:
    """sqrt(trace) bound (..., n) per pole top of information matrices (..., 3n, 3n), regularised."""
    size = information.shape[-1]
    covariance = np.linalg.inv(information + np.eye(size) / _REGULARISATION_SIGMA_M**2)
    diagonal = np.diagonal(covariance, axis1=-2, axis2=-1)
    return np.sqrt(diagonal.reshape(*diagonal.shape[:-1], size // 3, 3).sum(axis=-1))


def candidate_points(
    robot: Robot,
    region_m: np.ndarray | None = None,
    ground_z_m: float = 0.0,
    spacing_m: float = DEFAULT_CANDIDATE_SPACING_M,
    margin_m: float = DEFAULT_WORKSPACE_MARGIN_M,
) -> np.ndarray:
    """Ground points (N, 3) on a grid inside ``region_m`` (polygon (k, 2), default: inside the pole tops)
    where the end-effector can be held (static equilibrium with taut cables), ``margin_m`` inside its edge."""
    if region_m is None:
        tops = robot.pulleys_m.mean(axis=1)[:, :2]
        centre = tops.mean(axis=0)
        region_m = centre + _DEFAULT_REGION_SCALE * (angular_order_m(tops) - centre)
    low, high = region_m.min(axis=0), region_m.max(axis=0)
    xs = np.arange(low[0], high[0] + 1e-9, spacing_m)
    ys = np.arange(low[1], high[1] + 1e-9, spacing_m)
    grid = np.array([[x, y, ground_z_m] for y in ys for x in xs])
    grid = grid[polygon_contains(region_m, grid)]
    steps = np.array([[0.0, 0.0, 0.0], [margin_m, 0, 0], [-margin_m, 0, 0], [0, margin_m, 0], [0, -margin_m, 0]])
    if len(grid) == 0:
        return grid
    held = equilibrium_feasible(robot, (grid[:, None, :] + steps[None, :, :]).reshape(-1, 3))
    return grid[held.reshape(len(grid), len(steps)).all(axis=1)]


@dataclass(frozen=True)
class SuggestedPoint:
    """One suggested ground point and the worst pole-top bound once it is added."""

    position_m: np.ndarray
    worst_sigma_after_m: float
    worst_key_after: str


def greedy_design(
    robot: Robot,
    virtual_m: np.ndarray,
    base_information: np.ndarray,
    candidates_m: np.ndarray,
    count: int,
    length_sigma_m: float,
    survey_sigma_m: np.ndarray,
) -> list[SuggestedPoint]:
    """Add ``count`` candidates one by one, each minimising the worst pole top's bound (ties: the sum)."""
    if len(candidates_m) == 0:
        return []
    gains = point_information(virtual_m, candidates_m, length_sigma_m, survey_sigma_m)
    information = base_information.copy()
    chosen: list[SuggestedPoint] = []
    taken: list[int] = []
    for _ in range(min(count, len(candidates_m))):
        sigmas = pole_top_sigmas_m(information[None] + gains)  # (c, n)
        scores = _worst_score(information[None] + gains)
        scores[taken] = np.inf  # each ground point once
        best = int(np.argmin(scores))
        taken.append(best)
        information = information + gains[best]
        worst = int(np.argmax(sigmas[best]))
        chosen.append(SuggestedPoint(candidates_m[best].copy(), float(sigmas[best, worst]), robot.keys[worst]))
    return chosen


def _worst_score(information: np.ndarray) -> np.ndarray:
    sigmas = pole_top_sigmas_m(information)
    return sigmas.max(axis=-1) + 1e-6 * sigmas.sum(axis=-1)


def exchange_design(
    robot: Robot,
    virtual_m: np.ndarray,
    base_information: np.ndarray,
    candidates_m: np.ndarray,
    count: int,
    length_sigma_m: float,
    survey_sigma_m: np.ndarray,
    max_sweeps: int = 10,
) -> tuple[np.ndarray, float]:
    """A set of ``count`` candidates (count, 3) and its worst bound: greedy, then Fedorov exchange until no
    single swap lowers the worst pole top's bound (a better set than greedy, in no particular order)."""
    chosen = greedy_design(robot, virtual_m, base_information, candidates_m, count, length_sigma_m, survey_sigma_m)
    if not chosen:
        return np.zeros((0, 3)), math.nan
    gains = point_information(virtual_m, candidates_m, length_sigma_m, survey_sigma_m)
    index = [int(np.flatnonzero(np.all(candidates_m == point.position_m, axis=1))[0]) for point in chosen]
    count = len(index)
    best = float(_worst_score(base_information + gains[index].sum(axis=0)))
    for _ in range(max_sweeps):
        improved = False
        for slot in range(count):
            others = base_information + gains[index[:slot] + index[slot + 1 :]].sum(axis=0)
            scores = _worst_score(others[None] + gains)
            scores[index[:slot] + index[slot + 1 :]] = np.inf
            candidate = int(np.argmin(scores))
            if scores[candidate] < best * (1.0 - 1e-9):
                index[slot], best, improved = candidate, float(scores[candidate]), True
        if not improved:
            break
    final = pole_top_sigmas_m(base_information + gains[index].sum(axis=0))
    return candidates_m[index].copy(), float(final.max())


def design_information(
    robot: Robot, virtual_m: np.ndarray, ground_m: np.ndarray, length_sigma_m: float, survey_sigma_m: np.ndarray,
    use_priors: bool = True,
) -> np.ndarray:
    """Information on the virtual pulleys of surveyed points ``ground_m`` plus (optionally) the pole priors."""
    priors = [pole_top_prior(pair) for pair in robot.pairs] if use_priors else [None] * robot.pair_count
    information = prior_information(priors)
    if len(ground_m):
        information = information + point_information(virtual_m, ground_m, length_sigma_m, survey_sigma_m).sum(axis=0)
    return information


def placement_inflation(
    robot: Robot,
    virtual_m: np.ndarray,
    ground_m: np.ndarray,
    candidates_m: np.ndarray,
    length_sigma_m: float,
    survey_sigma_m: np.ndarray,
    use_priors: bool = True,
) -> tuple[float, float, str]:
    """(worst bound of these points / worst bound of as many well-placed ones, that reference bound, worst key)."""
    given = pole_top_sigmas_m(design_information(robot, virtual_m, ground_m, length_sigma_m, survey_sigma_m,
                                                 use_priors))
    base = design_information(robot, virtual_m, np.zeros((0, 3)), length_sigma_m, survey_sigma_m, use_priors)
    _, reference_m = exchange_design(robot, virtual_m, base, candidates_m, len(ground_m), length_sigma_m,
                                     survey_sigma_m)
    return float(given.max()) / reference_m, reference_m, robot.keys[int(np.argmax(given))]
