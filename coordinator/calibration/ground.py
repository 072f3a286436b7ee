"""Pole-top calibration from pair lengths read at ground points: the paper's three spheres, then better.

Unknowns: each pair's virtual pulley ``V_i`` (the pole top is ``V_i + mean(a_i)``, the pulleys are
``V_i + a_ia``) and each ground point's true position ``G_k``. Measurements, each with its sigma:

* lengths ``L_ik = |V_i - G_k|`` (every pair at every point),
* the survey of each mark ``g_k = G_k`` (errors in variables: the survey is a prior, not the truth),
* the crew's pole priors (robot file ``pole`` tables): pole-top x, y from the base, z from the extension.

Exactly 3 surveyed points and no priors is the paper's method: per pair, the upper root of three spheres.
Otherwise the weighted least-squares (maximum-likelihood) fit of everything at once. Its covariance is
the Cramer-Rao bound of the data at the estimate; the reported sigma is the bound scaled up by the
a-posteriori variance factor when the residuals say the stated sigmas were optimistic. Unsurveyed
poses (no ``position_m``) join with their position free: with 4 pairs each adds one redundant length
(self-calibration). Optionally each pair's readings carry one fitted constant offset. Each point's and
each pole prior's residual block gets a deletion test (outliers are named, not dropped).

The drums read unstrained lengths. With a rope in the robot file each reading is first taken to its chord
by the cable model (``coordinator.model.catenary``: stretch and sag at the point's static tensions, with
the prior pulleys), the fit run, and the correction made again with the fitted pulleys until they settle.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import chi2

from coordinator.calibration.measurements import GroundPoint, Measurements
from coordinator.errors import InputError, Refusal
from coordinator.model.catenary import drum_lengths_m, position_from_drum_lengths_m
from coordinator.model.kinematics import inverse_kinematics, trilaterate
from coordinator.model.robot import Pair, Robot
from coordinator.model.rope import Rope

# False-alarm probability of the per-point outlier test (before the Bonferroni split over points).
OUTLIER_FALSE_ALARM = 1e-3
# Surveyed points whose off-line spread is below this fraction of their extent are "nearly collinear".
COLLINEAR_RATIO = 0.1
# Surveyed points closer than this to one mark (RMS), or to one line, cannot locate pole tops by themselves.
MIN_SPREAD_M = 0.05
# Spheres of the three-point method may miss by this much (noise) before the lengths are refused.
THREE_SPHERE_MISS_TOLERANCE_M = 0.05
# Information matrices whose condition number exceeds this leave some coordinate undetermined.
MAX_CONDITION = 1e12
# With a rope, the readings' correction to chords is made again with the fitted pulleys until they move
# less than this (a pair that sags a lot near the edge makes the correction sensitive to the geometry).
_CABLE_MODEL_PASSES = 8
_CABLE_MODEL_CONVERGED_M = 1e-5
_STIFFNESS_CONVERGED = 1e-4  # ... and the fitted EA changes by less than this fraction
# The rope properties a calibration may fit (``fit_rope``): each as a relative change of the robot file's, its
# drum-length sensitivity by a finite difference of _ROPE_STEP. One the readings determine worse than
# _MAX_ROPE_SIGMA (relative, 1 sigma) is kept at the robot file's (a warning says so); a fit changing one by more
# than _MAX_ROPE_CHANGE is refused.
ROPE_FITS = ("axial stiffness", "linear mass")
_ROPE_STEP = 0.01
_MAX_ROPE_SIGMA = 0.1
_MAX_ROPE_CHANGE = 0.5


class CalibrationRefusal(Refusal):
    """The data cannot determine the pole tops (too few points, degenerate placement, inconsistent lengths)."""

    code = "calibration_refused"


@dataclass(frozen=True)
class PoleTopPrior:
    """A pole-top prior per axis; sigma is inf on an axis the crew gave nothing for."""

    mean_m: np.ndarray  # (3,)
    sigma_m: np.ndarray  # (3,)


def pole_top_prior(pair: Pair) -> PoleTopPrior | None:
    """The pole-top prior implied by a pair's ``pole`` table (base x, y; base z + extension), if any."""
    pole = pair.pole
    if pole is None:
        return None
    mean, sigma = np.zeros(3), np.full(3, math.inf)
    if pole.base_m is not None and pole.base_sigma_m is not None:
        mean[:2], sigma[:2] = pole.base_m[:2], pole.base_sigma_m
    if pole.top_height_m is not None and pole.top_height_sigma_m is not None:
        if pole.base_m is not None and pole.base_sigma_m is not None:
            mean[2] = pole.base_m[2] + pole.top_height_m
            sigma[2] = math.hypot(pole.base_sigma_m, pole.top_height_sigma_m)
        else:
            mean[2], sigma[2] = pole.top_height_m, pole.top_height_sigma_m
    return None if np.all(np.isinf(sigma)) else PoleTopPrior(mean, sigma)


# ----------------------------------------------------------------------------------------- the model


class GroundProblem:
    """The whitened least-squares problem; parameters ``theta = [V (n*3), G (m*3), offsets (n, optional),
    rope changes (k, optional)]``.

    With ``fit_length_offsets`` every pair's readings carry one unknown constant offset (an encoder
    initialised at a wrong length): read = true free length + offset. With ``rope_sensitivity_m`` (m, n, k: how
    each reading's drum length changes per relative change of each of k rope properties, by the cable model)
    those changes are fitted too: read = chord + sum_j change_j x sensitivity_j (0: the model's rope is right).
    """

    def __init__(
        self,
        robot: Robot,
        points: list[GroundPoint],
        priors: list[PoleTopPrior | None],
        fit_length_offsets: bool = False,
        rope_sensitivity_m: np.ndarray | None = None,
        rope_names: tuple[str, ...] = (),
    ) -> None:
        self.robot = robot
        self.fit_length_offsets = fit_length_offsets
        self.rope_sensitivity_m = (np.zeros((len(points), robot.pair_count, 0)) if rope_sensitivity_m is None
                                   else np.asarray(rope_sensitivity_m, dtype=float))
        self.rope_count = self.rope_sensitivity_m.shape[2]
        self.rope_names = rope_names  # the ROPE_FITS of the sensitivity's columns
        self.points = points
        self.n, self.m = robot.pair_count, len(points)
        self.pole_offset_m = robot.attachments_m.mean(axis=1)  # pole top = V + offset
        self.lengths_m = np.array([[point.lengths_m[key] for key in robot.keys] for point in points])
        self.length_sigma_m = np.array([point.length_sigma_m for point in points])
        self.surveyed = np.array([k for k, point in enumerate(points) if point.surveyed], dtype=int)
        self.survey_m = np.array([points[k].position_m for k in self.surveyed]).reshape(-1, 3)
        self.survey_sigma_m = np.array([points[k].sigma_m for k in self.surveyed]).reshape(-1, 3)
        rows = [
            (i, axis, prior.mean_m[axis] - self.pole_offset_m[i, axis], prior.sigma_m[axis])
            for i, prior in enumerate(priors)
            if prior is not None
            for axis in range(3)
            if math.isfinite(prior.sigma_m[axis])
        ]
        self.prior_rows = rows
        self.offset_count = self.n if fit_length_offsets else 0
        self.parameter_count = 3 * (self.n + self.m) + self.offset_count + self.rope_count
        self.length_rows = self.n * self.m
        self.row_count = self.length_rows + 3 * len(self.surveyed) + len(rows)

    def unpack(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V (n, 3), G (m, 3)) from the parameter vector."""
        end = 3 * (self.n + self.m)
        return theta[: 3 * self.n].reshape(self.n, 3), theta[3 * self.n : end].reshape(self.m, 3)

    def length_offsets_m(self, theta: np.ndarray) -> np.ndarray:
        """(n,) fitted length offsets (zeros when not fitted)."""
        start = 3 * (self.n + self.m)
        return theta[start : start + self.n] if self.fit_length_offsets else np.zeros(self.n)

    def rope_changes(self, theta: np.ndarray) -> np.ndarray:
        """(k,) the fitted relative changes of the rope's properties (empty when not fitted)."""
        return theta[self.parameter_count - self.rope_count :]

    def model_lengths_m(self, theta: np.ndarray) -> np.ndarray:
        """(m, n) the readings the parameters predict."""
        virtual, ground = self.unpack(theta)
        distance = np.linalg.norm(virtual[None, :, :] - ground[:, None, :], axis=2) + self.length_offsets_m(theta)
        return distance + self.rope_sensitivity_m @ self.rope_changes(theta)

    def residuals(self, theta: np.ndarray) -> np.ndarray:
        """Whitened residuals: lengths (point-major), surveys, priors."""
        virtual, ground = self.unpack(theta)
        distance = self.model_lengths_m(theta)
        parts = [((distance - self.lengths_m) / self.length_sigma_m[:, None]).ravel()]
        parts.append(((ground[self.surveyed] - self.survey_m) / self.survey_sigma_m).ravel())
        parts.append(np.array([(virtual[i, axis] - mean) / sigma for i, axis, mean, sigma in self.prior_rows]))
        return np.concatenate(parts)

    def jacobian(self, theta: np.ndarray) -> np.ndarray:
        """Jacobian of ``residuals`` (rows, parameters)."""
        virtual, ground = self.unpack(theta)
        jac = np.zeros((self.row_count, self.parameter_count))
        offsets = virtual[None, :, :] - ground[:, None, :]  # (m, n, 3)
        units = offsets / np.linalg.norm(offsets, axis=2, keepdims=True) / self.length_sigma_m[:, None, None]
        for k in range(self.m):
            for i in range(self.n):
                row = k * self.n + i
                jac[row, 3 * i : 3 * i + 3] = units[k, i]
                jac[row, 3 * (self.n + k) : 3 * (self.n + k) + 3] = -units[k, i]
                if self.fit_length_offsets:
                    jac[row, 3 * (self.n + self.m) + i] = 1.0 / self.length_sigma_m[k]
                if self.rope_count:
                    jac[row, self.parameter_count - self.rope_count :] = (self.rope_sensitivity_m[k, i]
                                                                         / self.length_sigma_m[k])
        for s, k in enumerate(self.surveyed):
            for axis in range(3):
                jac[self.length_rows + 3 * s + axis, 3 * (self.n + k) + axis] = 1.0 / self.survey_sigma_m[s, axis]
        base = self.length_rows + 3 * len(self.surveyed)
        for row, (i, axis, _, sigma) in enumerate(self.prior_rows):
            jac[base + row, 3 * i + axis] = 1.0 / sigma
        return jac

    def point_rows(self, k: int) -> np.ndarray:
        """Row indices of point k's measurements (its lengths, and its survey if surveyed)."""
        rows = list(range(k * self.n, (k + 1) * self.n))
        where = np.flatnonzero(self.surveyed == k)
        if len(where):
            rows += [self.length_rows + 3 * int(where[0]) + axis for axis in range(3)]
        return np.array(rows)

    def prior_rows_of(self, pair_index: int) -> np.ndarray:
        """Row indices of one pole's prior."""
        base = self.length_rows + 3 * len(self.surveyed)
        return np.array([base + r for r, row in enumerate(self.prior_rows) if row[0] == pair_index])

    def theta(self, virtual_m: np.ndarray, ground_m: np.ndarray, offsets_m: np.ndarray | None = None) -> np.ndarray:
        """The parameter vector of virtual pulleys (n, 3), ground points (m, 3) and length offsets (n,) (the
        rope's changes, when fitted, start at 0)."""
        parts = [np.asarray(virtual_m, dtype=float).ravel(), np.asarray(ground_m, dtype=float).ravel()]
        if self.fit_length_offsets:
            parts.append(np.zeros(self.n) if offsets_m is None else np.asarray(offsets_m, dtype=float))
        parts.append(np.zeros(self.rope_count))
        return np.concatenate(parts)

    def information(self, theta: np.ndarray) -> np.ndarray:
        """Fisher information ``J^T J`` of all parameters at theta."""
        jac = self.jacobian(theta)
        return jac.T @ jac

    def covariance(self, theta: np.ndarray) -> np.ndarray:
        """Cramer-Rao bound of all parameters at theta; CalibrationRefusal naming what is undetermined."""
        return _checked_inverse(self.information(theta), self)

    def pole_top_covariance(self, theta: np.ndarray) -> np.ndarray:
        """Cramer-Rao bound (n, 3, 3) of the pole tops at theta (the V blocks of the inverse information)."""
        covariance = self.covariance(theta)
        return np.array([covariance[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(self.n)])


def _checked_inverse(information: np.ndarray, problem: GroundProblem) -> np.ndarray:
    """Inverse of an information matrix, or a refusal naming what the data leave undetermined."""
    scale = 1.0 / np.sqrt(np.maximum(np.diag(information), 1e-300))
    normalised = information * scale[:, None] * scale[None, :]
    eigenvalues, eigenvectors = np.linalg.eigh(normalised)
    if eigenvalues[0] <= eigenvalues[-1] / MAX_CONDITION:
        weakest = eigenvectors[:, 0] ** 2
        names = problem.robot.keys + [point.name for point in problem.points]
        share = [weakest[3 * j : 3 * j + 3].sum() for j in range(problem.n + problem.m)]
        start = 3 * (problem.n + problem.m)
        if problem.fit_length_offsets:
            names += [f"{key} length offset" for key in problem.robot.keys]
            share += weakest[start : start + problem.n].tolist()
        names += [f"the rope's {name} (spread the points' heights and tensions)" for name in problem.rope_names]
        share += weakest[problem.parameter_count - problem.rope_count :].tolist()
        involved = [names[j] for j in np.argsort(share)[::-1] if share[j] > 0.1]
        raise CalibrationRefusal(
            f"the data do not determine every pole top (undetermined: {', '.join(involved)}): give at least 3 "
            "well-spread surveyed ground points (not collinear), or pole priors"
        )
    return (np.linalg.inv(normalised) * scale[:, None]) * scale[None, :]


# ----------------------------------------------------------------------------------------- results


@dataclass(frozen=True)
class PoleTopEstimate:
    """One pair's calibrated pole top and pulleys with their uncertainty."""

    key: str
    pole_top_m: np.ndarray  # (3,) crossbar centre at the pulleys' exit height
    pulleys_m: np.ndarray  # (2, 3)
    covariance_m2: np.ndarray  # (3, 3) reported (bound x variance factor when that exceeds 1)
    bound_covariance_m2: np.ndarray  # (3, 3) Cramer-Rao bound of the given data
    prior_sigma_m: np.ndarray | None  # (3,) the prior used, inf per axis without one

    @property
    def sigma_m(self) -> np.ndarray:
        """Reported 1-sigma per axis."""
        return np.sqrt(np.diag(self.covariance_m2))

    @property
    def bound_sigma_m(self) -> np.ndarray:
        """Cramer-Rao 1-sigma per axis."""
        return np.sqrt(np.diag(self.bound_covariance_m2))

    @property
    def sigma_3d_m(self) -> float:
        """Reported RMS 3-D uncertainty, sqrt(trace)."""
        return float(math.sqrt(np.trace(self.covariance_m2)))


@dataclass(frozen=True)
class PointResidual:
    """A ground point's fit: length residuals, survey adjustment and its outlier test."""

    name: str
    surveyed: bool
    length_residual_m: dict[str, float]  # fitted minus read, per pair
    adjustment_m: np.ndarray | None  # fitted position minus surveyed position
    fitted_position_m: np.ndarray
    test_statistic: float  # chi-square of the point's deletion test (nan without redundancy)
    test_threshold: float
    outlier: bool


@dataclass(frozen=True)
class GroundCalibration:
    """The result of a ground-point calibration."""

    method: str  # "three-sphere" | "least-squares" | "self-calibration"
    robot: Robot
    poles: tuple[PoleTopEstimate, ...]
    points: tuple[PointResidual, ...]
    chi_square: float
    dof: int
    warnings: tuple[str, ...] = field(default=())
    length_offsets_m: dict[str, float] | None = None  # fitted per pair (read minus true), if asked for
    length_offset_sigma_m: dict[str, float] | None = None  # reported 1 sigma
    # With ``fit_rope``: the fitted rope properties (ROPE_FITS: the robot's cable has them) and their 1 sigma.
    rope_fit: dict[str, tuple[float, float]] | None = None  # name -> (value, sigma): EA in N, linear mass in kg/m
    rope_unseen: tuple[str, ...] = ()  # the ROPE_FITS the readings do not determine (kept at the robot file's)

    @property
    def variance_factor(self) -> float:
        """chi^2 / dof (1 when the stated sigmas are right; nan without redundancy)."""
        return self.chi_square / self.dof if self.dof > 0 else math.nan

    @property
    def outliers(self) -> list[str]:
        """Names of the points that fail the deletion test, worst first."""
        flagged = [p for p in self.points if p.outlier]
        return [p.name for p in sorted(flagged, key=lambda p: -p.test_statistic / p.test_threshold)]

    @property
    def rms_length_residual_m(self) -> float:
        """RMS of all length residuals."""
        values = [v for p in self.points for v in p.length_residual_m.values()]
        return float(np.sqrt(np.mean(np.square(values))))

    @property
    def worst(self) -> PoleTopEstimate:
        """The pole top with the largest reported uncertainty."""
        return max(self.poles, key=lambda pole: pole.sigma_3d_m)


# ----------------------------------------------------------------------------------------- solving


def _best_triangle(positions_m: np.ndarray) -> tuple[int, int, int]:
    """Indices of the three points spanning the largest horizontal triangle."""

    def area(triangle: tuple[int, ...]) -> float:
        (ax, ay), (bx, by), (cx, cy) = positions_m[list(triangle), :2]
        return abs((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))

    a, b, c = max(itertools.combinations(range(len(positions_m)), 3), key=area)
    return a, b, c


def collinearity(positions_m: np.ndarray) -> tuple[float, float]:
    """(RMS distance off the best-fit line, extent along it) of points' horizontal positions, metres."""
    centred = positions_m[:, :2] - positions_m[:, :2].mean(axis=0)
    singular = np.linalg.svd(centred, compute_uv=False)
    count = math.sqrt(len(positions_m))
    return float(singular[1] / count), float(singular[0] / count)


def _three_sphere(problem: GroundProblem, triangle: tuple[int, int, int]) -> np.ndarray:
    """The paper's step: each virtual pulley as the upper root of three spheres around surveyed points."""
    ground = problem.survey_m[list(triangle)]
    radii = problem.lengths_m[problem.surveyed[list(triangle)]]  # (3 points, n pairs)
    virtual, miss = trilaterate(np.broadcast_to(ground, (problem.n, 3, 3)), radii.T, root="upper")
    worst = int(np.argmax(miss))
    if miss[worst] > THREE_SPHERE_MISS_TOLERANCE_M:
        names = ", ".join(problem.points[problem.surveyed[k]].name for k in triangle)
        raise CalibrationRefusal(
            f"{problem.robot.keys[worst]}: the spheres around {names} do not meet (they miss by "
            f"{miss[worst] * 1e3:.0f} mm): a misread length or a misplaced point"
        )
    return virtual


def _initial_guess(problem: GroundProblem) -> np.ndarray:
    if len(problem.surveyed) >= 3 and collinearity(problem.survey_m)[0] >= MIN_SPREAD_M:
        virtual = _three_sphere(problem, _best_triangle(problem.survey_m))
    else:
        virtual = problem.robot.virtual_pulleys_m.copy()
        for i, axis, mean, _ in problem.prior_rows:
            virtual[i, axis] = mean
    ground = np.zeros((problem.m, 3))
    ground[problem.surveyed] = problem.survey_m
    free = [k for k in range(problem.m) if k not in set(problem.surveyed.tolist())]
    if free:
        # Unsurveyed poses hang below the pole tops: the lower root of the first three pairs.
        below, _ = trilaterate(np.broadcast_to(virtual[:3], (len(free), 3, 3)), problem.lengths_m[free, :3])
        ground[free] = below
    return problem.theta(virtual, ground)


def _solve(problem: GroundProblem, start: np.ndarray) -> np.ndarray:
    _checked_inverse(problem.information(start), problem)
    method = "lm" if problem.row_count >= problem.parameter_count else "trf"
    solution = least_squares(
        problem.residuals, start, jac=problem.jacobian, method=method, xtol=1e-14, ftol=1e-14, gtol=1e-14,
        max_nfev=200,
    )
    if not solution.success or not np.all(np.isfinite(solution.x)):
        raise CalibrationRefusal(f"the least-squares fit did not converge ({solution.message}): check the data")
    return solution.x


def _deletion_tests(
    problem: GroundProblem, theta: np.ndarray, blocks: list[np.ndarray], dof: int
) -> list[tuple[float, float, bool]]:
    """Per block of rows: (chi-square drop when the block is deleted, threshold, outlier?)."""
    if dof <= 0 or not blocks:
        return [(math.nan, math.nan, False)] * len(blocks)
    jac = problem.jacobian(theta)
    residuals = problem.residuals(theta)
    hat = jac @ np.linalg.pinv(jac.T @ jac) @ jac.T
    alpha = OUTLIER_FALSE_ALARM / len(blocks)
    results = []
    for rows in blocks:
        block = np.eye(len(rows)) - hat[np.ix_(rows, rows)]
        eigenvalues, eigenvectors = np.linalg.eigh(block)
        keep = eigenvalues > 1e-8
        rank = int(np.count_nonzero(keep))
        if rank == 0:
            results.append((math.nan, math.nan, False))
            continue
        projected = eigenvectors[:, keep].T @ residuals[rows]
        statistic = float(np.sum(projected**2 / eigenvalues[keep]))
        threshold = float(chi2.ppf(1.0 - alpha, rank))
        results.append((statistic, threshold, statistic > threshold))
    return results


def _prior_warnings(
    problem: GroundProblem, virtual_m: np.ndarray, tests: list[tuple[float, float, bool]], poles: list[int]
) -> list[str]:
    warnings = []
    for (statistic, threshold, flagged), i in zip(tests, poles, strict=True):
        if not flagged:
            continue
        rows = [(axis, mean, sigma) for j, axis, mean, sigma in problem.prior_rows if j == i]
        offsets = ", ".join(
            f"{'xyz'[axis]} {(virtual_m[i, axis] - mean) * 1e3:+.0f} mm ({(virtual_m[i, axis] - mean) / sigma:+.1f} "
            "sigma)" for axis, mean, sigma in rows
        )
        warnings.append(
            f"the pole prior of {problem.robot.keys[i]} disagrees with the measurements (deletion test "
            f"{statistic:.1f} > {threshold:.1f}; fitted minus prior: {offsets}): check its base and extension"
        )
    return warnings


def _positions_m(robot: Robot, points: list[GroundPoint]) -> list[np.ndarray]:
    """Each point's position: surveyed, else where ``robot``'s cable model puts its readings."""
    return [point.position_m if point.surveyed
            else position_from_drum_lengths_m(robot, np.array([point.lengths_m[key] for key in robot.keys]))[0]
            for point in points]


def chord_readings(robot: Robot, points: list[GroundPoint]) -> list[GroundPoint]:
    """The points with each drum (unstrained) reading taken to its chord by ``robot``'s cable model, at the
    surveyed position (an unsurveyed one: where the readings put it); unchanged for ideal cables."""
    if robot.cable is None:
        return points
    corrected = []
    for point, position in zip(points, _positions_m(robot, points), strict=True):
        correction = drum_lengths_m(robot, position)[0] - inverse_kinematics(robot, position)[0]
        lengths = {key: float(point.lengths_m[key] - correction[i]) for i, key in enumerate(robot.keys)}
        corrected.append(dataclasses.replace(point, lengths_m=lengths))
    return corrected


def _scaled_rope(rope: Rope, changes: dict[str, float]) -> Rope:
    """``rope`` with each named ROPE_FITS property times 1 + its change."""
    return rope.scaled(*(1.0 + changes.get(name, 0.0) for name in ROPE_FITS))


def rope_sensitivity_m(robot: Robot, points: list[GroundPoint], names: tuple[str, ...] = ROPE_FITS) -> np.ndarray:
    """(m, n, k) how each point's drum lengths change per relative change of each named ROPE_FITS property of
    ``robot``'s rope (a forward difference of ``_ROPE_STEP``)."""
    assert robot.cable is not None
    positions = np.array(_positions_m(robot, points))
    base = drum_lengths_m(robot, positions)
    columns = [(drum_lengths_m(dataclasses.replace(robot, cable=_scaled_rope(robot.cable, {name: _ROPE_STEP})),
                               positions) - base) / _ROPE_STEP for name in names]
    return np.stack(columns, axis=2)


def calibrate_ground(
    robot: Robot, measurements: Measurements, *, use_priors: bool = True, fit_length_offsets: bool = False,
    fit_rope: bool = False,
) -> GroundCalibration:
    """Calibrate every pole top from the lengths read at ground points (and the pole priors).

    ``fit_length_offsets`` also fits one constant offset per pair's readings (needs redundancy: priors,
    or 4 pairs with unsurveyed poses). ``fit_rope`` also fits the rope's axial stiffness EA and linear mass (one
    rope for every cable: the robot file's ``[cable]``), from how the readings' stretch and sag vary with the
    points' tensions and spans: points at several heights and across the workspace determine them.

    Raises InputError for measurements that do not fit the robot, CalibrationRefusal when the data
    cannot determine the pole tops. The returned robot has the calibrated pulleys (and rope) (input untouched).
    """
    measurements.check_robot(robot)
    if fit_rope and robot.cable is None:
        raise InputError(f"{robot.source}: fitting the rope needs the robot file's [cable] (a rope)")
    points = list(measurements.points)
    model = robot  # the pulleys and rope the readings are corrected with
    result = None
    fitted = ROPE_FITS if fit_rope else ()
    unseen_warnings: list[str] = []
    for _ in range(1 + (_CABLE_MODEL_PASSES if robot.cable is not None else 0)):
        sensitivity = rope_sensitivity_m(model, points, fitted) if fitted else None
        result = _calibrate_chords(robot, measurements, chord_readings(model, points), use_priors, fit_length_offsets,
                                   model.cable, sensitivity, fitted)
        if result.rope_unseen:  # fit again without what the readings do not show, from where this pass began
            fitted = tuple(name for name in fitted if name not in result.rope_unseen)
            unseen_warnings += [w for w in result.warnings if "do not show the rope's" in w]
            continue
        moved_m = float(np.max(np.abs(result.robot.virtual_pulleys_m - model.virtual_pulleys_m)))
        rope_changed = (0.0 if result.robot.cable is None or model.cable is None else
                        abs(result.robot.cable.axial_stiffness_n / model.cable.axial_stiffness_n - 1.0)
                        + abs(result.robot.cable.linear_mass_kg_per_m / model.cable.linear_mass_kg_per_m - 1.0))
        model = result.robot
        if moved_m < _CABLE_MODEL_CONVERGED_M and rope_changed < _STIFFNESS_CONVERGED:
            break
    assert result is not None
    if fit_rope and fitted != ROPE_FITS:
        result = dataclasses.replace(result, rope_unseen=tuple(name for name in ROPE_FITS if name not in fitted),
                                     warnings=(*result.warnings, *unseen_warnings))
    return result


def _calibrate_chords(robot: Robot, measurements: Measurements, points: list[GroundPoint], use_priors: bool,
                      fit_length_offsets: bool, rope: Rope | None = None,
                      sensitivity_m: np.ndarray | None = None, rope_names: tuple[str, ...] = ()) -> GroundCalibration:
    warnings: list[str] = []
    unsurveyed = [p.name for p in points if not p.surveyed]
    if unsurveyed and robot.pair_count == 3:
        warnings.append(
            f"ignored unsurveyed pose(s) {', '.join(unsurveyed)}: with 3 pairs an unsurveyed pose adds no redundancy"
        )
        points = [p for p in points if p.surveyed]
    priors = [pole_top_prior(pair) for pair in robot.pairs] if use_priors else [None] * robot.pair_count
    surveyed_positions = np.array([p.position_m for p in points if p.surveyed]).reshape(-1, 3)
    has_priors = any(prior is not None for prior in priors)
    if len(surveyed_positions) < 3 and not has_priors:
        raise CalibrationRefusal(
            f"{measurements.source}: {len(surveyed_positions)} surveyed ground point(s): the frame needs at least 3 "
            "(or pole priors in the robot file)"
        )
    if len(surveyed_positions) >= 3:
        off_line_m, extent_m = collinearity(surveyed_positions)
        if extent_m < MIN_SPREAD_M and not has_priors:
            raise CalibrationRefusal(
                f"{measurements.source}: the surveyed ground points all lie at one mark (within "
                f"{extent_m * 1e3:.0f} mm RMS): pole tops cannot be located; survey points spread under the robot"
            )
        if off_line_m < max(COLLINEAR_RATIO * extent_m, MIN_SPREAD_M):
            message = (
                f"the surveyed ground points are nearly collinear ({off_line_m:.2f} m RMS off their common line, "
                f"{extent_m:.1f} m along it)"
            )
            if not has_priors:
                raise CalibrationRefusal(f"{measurements.source}: {message}: pole tops cannot be located")
            warnings.append(message)
    problem = GroundProblem(robot, points, priors, fit_length_offsets, sensitivity_m, rope_names)
    dof = problem.row_count - problem.parameter_count
    if len(surveyed_positions) == 3 and not has_priors and not unsurveyed and not fit_length_offsets \
            and sensitivity_m is None:
        method = "three-sphere"
        theta = problem.theta(_three_sphere(problem, (0, 1, 2)), problem.survey_m)
    else:
        method = "self-calibration" if any(not p.surveyed for p in points) else "least-squares"
        theta = _solve(problem, _initial_guess(problem))
    virtual, ground = problem.unpack(theta)
    residuals = problem.residuals(theta)
    chi_square = float(residuals @ residuals)
    covariance = problem.covariance(theta)
    bound = np.array([covariance[3 * i : 3 * i + 3, 3 * i : 3 * i + 3] for i in range(problem.n)])
    inflation = max(1.0, chi_square / dof) if dof > 0 else 1.0
    if dof > 0 and chi_square / dof > float(chi2.ppf(0.999, dof)) / dof:
        warnings.append(
            f"residuals are {math.sqrt(chi_square / dof):.1f}x the stated sigmas (chi^2 {chi_square:.1f} for {dof} "
            "degrees of freedom): sigmas too optimistic or an outlier; reported uncertainties are scaled up"
        )
    pulleys = virtual[:, None, :] + robot.attachments_m
    poles = tuple(
        PoleTopEstimate(
            key,
            virtual[i] + problem.pole_offset_m[i],
            pulleys[i],
            bound[i] * inflation,
            bound[i],
            None if priors[i] is None else priors[i].sigma_m,
        )
        for i, key in enumerate(robot.keys)
    )
    point_blocks = [problem.point_rows(k) for k in range(problem.m)]
    prior_poles = sorted({i for i, *_ in problem.prior_rows})
    prior_blocks = [problem.prior_rows_of(i) for i in prior_poles]
    all_tests = _deletion_tests(problem, theta, point_blocks + prior_blocks, dof)
    tests = all_tests[: problem.m]
    offsets = problem.length_offsets_m(theta)
    distance = problem.model_lengths_m(theta)
    point_results = []
    survey_index = {int(k): s for s, k in enumerate(problem.surveyed)}
    for k, point in enumerate(points):
        adjustment = ground[k] - problem.survey_m[survey_index[k]] if k in survey_index else None
        residual = {key: float(distance[k, i] - problem.lengths_m[k, i]) for i, key in enumerate(robot.keys)}
        point_results.append(PointResidual(point.name, point.surveyed, residual, adjustment, ground[k], *tests[k]))
    warnings += _prior_warnings(problem, virtual, all_tests[problem.m :], prior_poles)
    outliers = sorted((p for p in point_results if p.outlier), key=lambda p: -p.test_statistic / p.test_threshold)
    if outliers:
        worst = outliers[0]
        warnings.append(
            f"point '{worst.name}' is out of line with the others (deletion test {worst.test_statistic:.1f} > "
            f"{worst.test_threshold:.1f}): check it, or drop it (--drop {worst.name}) and calibrate again"
        )
    offset_values = offset_sigmas = None
    if fit_length_offsets:
        start = 3 * (problem.n + problem.m)
        sigma = np.sqrt(np.diag(covariance)[start : start + problem.n] * inflation)
        offset_values = {key: float(v) for key, v in zip(robot.keys, offsets, strict=True)}
        offset_sigmas = {key: float(v) for key, v in zip(robot.keys, sigma, strict=True)}
    calibrated = robot.with_pulleys(pulleys)
    rope_fit, unseen = _fitted_rope(problem, theta, covariance, inflation, rope, warnings)
    if rope_fit is not None:
        assert rope is not None
        calibrated = dataclasses.replace(calibrated, cable=rope.scaled(
            *(rope_fit[name][0] / _rope_value(rope, name) if name in rope_fit else 1.0 for name in ROPE_FITS)))
    return GroundCalibration(
        method, calibrated, poles, tuple(point_results), chi_square, dof, tuple(warnings),
        offset_values, offset_sigmas, rope_fit, unseen,
    )


def _rope_value(rope: Rope, name: str) -> float:
    """A ROPE_FITS property of ``rope`` in its unit (N, kg/m)."""
    return rope.axial_stiffness_n if name == "axial stiffness" else rope.linear_mass_kg_per_m


RopeFit = dict[str, tuple[float, float]]  # a ROPE_FITS name -> (value, 1 sigma): EA in N, linear mass in kg/m


def _fitted_rope(problem: GroundProblem, theta: np.ndarray, covariance: np.ndarray, inflation: float,
                 rope: Rope | None, warnings: list[str]) -> tuple[RopeFit | None, tuple[str, ...]]:
    """The fitted rope properties {name: (value, sigma)} (None when none is fitted) and the ones the readings
    determine too poorly to fit (a warning each); CalibrationRefusal for a fit beyond any rope's."""
    if not problem.rope_count:
        return None, ()
    assert rope is not None
    changes = problem.rope_changes(theta)
    sigmas = np.sqrt(np.diag(covariance)[problem.parameter_count - problem.rope_count :] * inflation)
    unseen = tuple(name for name, sigma in zip(problem.rope_names, sigmas, strict=True) if sigma > _MAX_ROPE_SIGMA)
    for name, sigma in zip(problem.rope_names, sigmas, strict=True):
        if name in unseen:
            warnings.append(f"the readings do not show the rope's {name} (it would be fitted to +-{sigma * 100:.0f} "
                            "%): kept at the robot file's")
    fit = {}
    for name, change, sigma in zip(problem.rope_names, changes, sigmas, strict=True):
        if name in unseen:
            continue
        if abs(change) > _MAX_ROPE_CHANGE:
            raise CalibrationRefusal(
                f"the fitted rope {name} is {change * 100:+.0f} % off the robot file's: the readings do not show the "
                "rope's stretch and sag (spread the points' heights and tensions), or they are wrong")
        nominal = _rope_value(rope, name)
        fit[name] = (nominal * (1.0 + float(change)), float(sigma) * nominal)
    return fit, unseen
