"""The image of a sphere's centre from the rays through its rim.

Under perspective the rim of a sphere is where the image plane cuts the cone of
rays tangent to the sphere; the cone's axis is the ray through the centre, so
the centre's image is the axis' image, not the centre of the rim's ellipse
(Geng et al. 2019, eq. 1). Every method here takes un-distorted edge rays.

- ``ellipse``: centre of an ellipse fitted to the un-distorted edge points
  (the traditional estimate, biased by several pixels off-axis);
- ``cone-linear``: eq. (11) of the paper, linear least squares in
  ``(x_c, y_c, T_1)`` with ``T_1 K_i = x_i x_c + y_i y_c + f^2``;
- ``cone-nonlinear``: eq. (8) of the paper, ``min sum (T - T_i)^2``;
- ``best``: a geometric fit of the cone to the rays, with angular residuals

  .. math::

      r_i = \\angle(\\hat u_i, \\hat a) - \\theta,

  started from the plane through all ray tips when it fits most of them, else
  from a predicted cone (a tracker's), else from RANSAC on 3-ray samples
  (three unit rays fix the plane ``a . u = cos(theta)``); refined by
  iteratively reweighted least squares with Tukey's biweight run to its fixed
  point (the same from any of these starts), then plain least squares on the
  inliers; it gives the centre image point, the half-angle, their covariance
  and the inliers.

References
----------
H. Geng, H. Zhao, P. Bu, Y. Ma, Y. Zhuang, Z. Fu, "High accuracy positioning
method based on 2D imaging for the coordinates of the center of a sphere",
Laser & Optoelectronics Progress 56(2) (2019) 021501, doi:10.3788/LOP56.021501.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.optimize import least_squares

from calibration.camera import Camera

log = logging.getLogger(__name__)

Method = Literal["ellipse", "cone-linear", "cone-nonlinear", "best"]
METHODS: tuple[str, ...] = ("ellipse", "cone-linear", "cone-nonlinear", "best")
MIN_EDGE_POINTS = 12
# A sphere that fills more than ~70 deg of view is no CMM target; such "cones" come from straight edges.
MAX_HALF_ANGLE_RAD = 0.6
# Edge points whose spread across their main direction is below this fraction lie on a line.
MIN_SPREAD_RATIO = 1e-2


@dataclass(frozen=True, eq=False)
class CentreFit:
    """A located sphere centre image in one view.

    Attributes
    ----------
    method : str
        Which estimator.
    axis_cam : ndarray, shape (3,)
        Unit ray through the sphere's centre, camera frame.
    half_angle_rad : float
        Half-angle of the tangent cone (NaN for ``ellipse``).
    centre_px : ndarray, shape (2,)
        The centre's image, distorted pixels.
    cov_centre_px2 : ndarray, shape (2, 2)
        Covariance of ``centre_px`` (NaN where the method has none).
    half_angle_std_rad : float
        Standard deviation of the half-angle.
    inliers : ndarray of bool, shape (N,)
        Which edge rays the fit kept.
    rms_residual_px : float
        RMS angular residual of the inliers, as pixels at the image centre
        (angle times the focal length), sqrt(sum r^2 / n_inliers).
    """

    method: str
    axis_cam: np.ndarray
    half_angle_rad: float
    centre_px: np.ndarray
    cov_centre_px2: np.ndarray
    half_angle_std_rad: float
    inliers: np.ndarray
    rms_residual_px: float

    def __bool__(self) -> bool:
        return True

    @property
    def inlier_count(self) -> int:
        return int(np.count_nonzero(self.inliers))

    def distance_mm(self, diameter_mm: float) -> float:
        """Distance from the optical centre to the sphere's centre, ``R / sin(theta)``."""
        return 0.5 * diameter_mm / np.sin(self.half_angle_rad)

    def centre_cam_mm(self, diameter_mm: float) -> np.ndarray:
        """3-D centre in the camera frame from this one view and a known diameter."""
        return self.axis_cam * self.distance_mm(diameter_mm)


@dataclass(frozen=True)
class FitFailure:
    """A fit that could not be made; ``reason`` says why. Falsy."""

    method: str
    reason: str

    def __bool__(self) -> bool:
        return False


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product of two 3-vectors (np.cross costs more than the arithmetic)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _sin_cos(axis: np.ndarray, rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """|u| sin and |u| cos of the angles between a unit axis and rays u (N, 3); the sine from the
    rays' components across the axis, so that it stays precise near zero."""
    cos = rays @ axis
    across = rays - cos[:, None] * axis
    return np.sqrt(np.einsum("ij,ij->i", across, across)), cos


def _angles(axis: np.ndarray, rays: np.ndarray) -> np.ndarray:
    """Angles (N,) between a unit axis and rays (N, 3), precise near zero."""
    return np.arctan2(*_sin_cos(axis, rays))


def _basis(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    helper = np.array([1.0, 0, 0]) if abs(axis[0]) < 0.9 else np.array([0, 1.0, 0])
    e1 = _cross(axis, helper)
    e1 /= np.sqrt(e1 @ e1)
    return e1, _cross(axis, e1)


def _result(method: str, camera: Camera, axis: np.ndarray, half_angle: float, rays: np.ndarray,
            inliers: np.ndarray, cov_params: np.ndarray | None) -> CentreFit:
    """Package a cone (axis, half-angle) with its covariance in (e1, e2, theta) tangent coordinates."""
    axis = _unit(axis)
    xy = axis[:2] / axis[2]
    centre_px = camera.normalised_to_pixels(xy)[0]
    resid = _angles(axis, rays[inliers]) - half_angle if np.isfinite(half_angle) else np.zeros(0)
    rms = float(np.sqrt(np.mean(resid ** 2)) * camera.focal_px) if resid.size else float("nan")
    cov_px = np.full((2, 2), np.nan)
    theta_std = float("nan")
    if cov_params is not None:
        e1, e2 = _basis(axis)
        # d(xy)/d(axis) of the perspective division, then along the tangent basis.
        d_div = np.array([[1 / axis[2], 0, -axis[0] / axis[2] ** 2], [0, 1 / axis[2], -axis[1] / axis[2] ** 2]])
        j_xy = d_div @ np.column_stack([e1, e2])
        j_px = camera.pixel_jacobian(xy)[0] @ j_xy
        cov_px = j_px @ cov_params[:2, :2] @ j_px.T
        theta_std = float(np.sqrt(cov_params[2, 2]))
    return CentreFit(method=method, axis_cam=axis, half_angle_rad=float(half_angle), centre_px=centre_px,
                     cov_centre_px2=cov_px, half_angle_std_rad=theta_std, inliers=inliers,
                     rms_residual_px=rms)


# --------------------------------------------------------------------- ellipse
def fit_ellipse(points: np.ndarray) -> np.ndarray | None:
    """Conic coefficients ``(a, b, c, d, e, f)`` of an ellipse through points (N, 2).

    Direct least-squares fit (Fitzgibbon et al. 1999) in the numerically stable
    form of Halir and Flusser (1998), on points centred and scaled first.
    Returns None when the points do not determine an ellipse.
    """
    mean = points.mean(axis=0)
    scale = np.sqrt(np.mean(np.sum((points - mean) ** 2, axis=1)))
    if not scale > 0:
        return None
    p = (points - mean) / scale
    x, y = p[:, 0], p[:, 1]
    d1 = np.column_stack([x * x, x * y, y * y])
    d2 = np.column_stack([x, y, np.ones_like(x)])
    s1, s2, s3 = d1.T @ d1, d1.T @ d2, d2.T @ d2
    try:
        t = -np.linalg.solve(s3, s2.T)
    except np.linalg.LinAlgError:
        return None
    m = s1 + s2 @ t
    m = np.array([m[2] / 2, -m[1], m[0] / 2])
    vals, vecs = np.linalg.eig(m)
    vecs = np.real(vecs)
    cond = 4 * vecs[0] * vecs[2] - vecs[1] ** 2
    good = np.flatnonzero(cond > 0)
    if good.size == 0:
        return None
    a1 = vecs[:, good[0]]
    a, b, c = a1
    d, e, f = t @ a1
    # Undo the normalisation: substitute p = (q - mean) / scale.
    mx, my, s = mean[0], mean[1], scale
    A, B, C = a / s**2, b / s**2, c / s**2
    D = d / s - 2 * A * mx - B * my
    E = e / s - 2 * C * my - B * mx
    F = f + A * mx**2 + B * mx * my + C * my**2 - d / s * mx - e / s * my
    return np.array([A, B, C, D, E, F])


def ellipse_centre(conic: np.ndarray) -> np.ndarray:
    a, b, c, d, e, _ = conic
    return np.linalg.solve(np.array([[2 * a, b], [b, 2 * c]]), np.array([-d, -e]))


def ellipse_centre_px(camera: Camera, rays: np.ndarray) -> np.ndarray | None:
    """The traditional estimate: centre of the ellipse through the un-distorted rim, distorted pixels."""
    xy = rays[:, :2] / rays[:, 2:3]
    pts = np.column_stack([camera.fx * xy[:, 0] + camera.cx, camera.fy * xy[:, 1] + camera.cy])
    conic = fit_ellipse(pts)
    if conic is None:
        return None
    cu, cv = ellipse_centre(conic)
    return camera.normalised_to_pixels(np.array([(cu - camera.cx) / camera.fx, (cv - camera.cy) / camera.fy]))[0]


# ------------------------------------------------------------------ the paper
def _paper_coordinates(camera: Camera, rays: np.ndarray) -> tuple[np.ndarray, float]:
    f = camera.focal_px
    return f * rays[:, :2] / rays[:, 2:3], f


def fit_cone_linear(camera: Camera, rays: np.ndarray) -> CentreFit | FitFailure:
    """Eq. (11) of Geng et al. (2019): ``P = (A^T A)^{-1} A^T B``.

    Coordinates are the un-distorted image points relative to the principal
    point in pixels (the paper's ``(x_i, y_i, f)``, with ``f`` the focal length
    in pixels).
    """
    pts, f = _paper_coordinates(camera, rays)
    k = np.sqrt(np.sum(pts**2, axis=1) + f * f)
    a = np.column_stack([pts, -k])
    b = -np.full(len(pts), f * f)
    sol, _, rank, sv = np.linalg.lstsq(a, b, rcond=None)
    if rank < 3 or sv[-1] < 1e-9 * sv[0]:
        return FitFailure("cone-linear", "edge points do not determine a cone (rank-deficient system)")
    xc, yc, t1 = sol
    axis = _unit(np.array([xc, yc, f]))
    cos_t = t1 / np.sqrt(xc * xc + yc * yc + f * f)
    half = float(np.arccos(np.clip(cos_t, -1, 1)))
    return _result("cone-linear", camera, axis, half, rays, np.ones(len(rays), bool), None)


def fit_cone_nonlinear(camera: Camera, rays: np.ndarray) -> CentreFit | FitFailure:
    """Eq. (8) of Geng et al. (2019): ``min sum_i (T - T_i(x_c, y_c))^2``, seeded by eq. (11)."""
    seed = fit_cone_linear(camera, rays)
    if not seed:
        return FitFailure("cone-nonlinear", seed.reason)
    pts, f = _paper_coordinates(camera, rays)
    k = np.sqrt(np.sum(pts**2, axis=1) + f * f)

    def resid(p):
        xc, yc, t = p
        ti = (pts[:, 0] * xc + pts[:, 1] * yc + f * f) / (k * np.sqrt(xc * xc + yc * yc + f * f))
        return t - ti

    x0 = np.array([*(seed.axis_cam[:2] / seed.axis_cam[2] * f), np.cos(seed.half_angle_rad)])
    sol = least_squares(resid, x0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    xc, yc, t = sol.x
    axis = _unit(np.array([xc, yc, f]))
    return _result("cone-nonlinear", camera, axis, float(np.arccos(np.clip(t, -1, 1))), rays,
                   np.ones(len(rays), bool), None)


# --------------------------------------------------------------- the project's
def _plane_fit(rays: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Total least-squares plane ``n . u = d`` through unit-ray tips; returns n, d and a conditioning ratio."""
    mean = rays.mean(axis=0)
    _, sv, vt = np.linalg.svd(rays - mean, full_matrices=False)
    n = vt[2]
    if n @ mean < 0:
        n = -n
    return n, float(n @ mean), float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def _gauss_newton(rays: np.ndarray, axis: np.ndarray, half: float, weights: np.ndarray | None = None,
                  iterations: int = 20) -> tuple[np.ndarray, float, np.ndarray]:
    """(Weighted) least squares of angular residuals over (axis on the sphere, half-angle), unit rays."""
    jtj = np.eye(3)
    jac = np.empty((len(rays), 3))
    jac[:, 2] = -1.0
    for _ in range(iterations):
        e1, e2 = _basis(axis)
        sin, cos = _sin_cos(axis, rays)
        r = np.arctan2(sin, cos) - half
        # d(angle)/d(axis + alpha e) = -(u . e) / sin(angle)
        np.divide(rays @ np.column_stack([e1, e2]), -np.maximum(sin, 1e-12)[:, None], out=jac[:, :2])
        jw = jac if weights is None else jac * weights[:, None]
        jtj = jw.T @ jac
        step = np.linalg.solve(jtj, -(r @ jw))
        axis = axis + step[0] * e1 + step[1] * e2
        axis /= np.sqrt(axis @ axis)
        half += step[2]
        if np.max(np.abs(step)) < 1e-15:
            break
    return axis, half, jtj


def _tukey_weights(r_px: np.ndarray, consensus: np.ndarray, inlier_floor_px: float) -> np.ndarray:
    """Tukey biweights of residuals, with the scale from the robust sigma of the current consensus."""
    sigma = max(1.4826 * _median(np.abs(r_px[consensus])), 1e-4)
    w = r_px * (1.0 / max(4.685 * sigma, inlier_floor_px))
    np.square(w, out=w)
    np.subtract(1.0, w, out=w)
    np.maximum(w, 0.0, out=w)
    return np.square(w, out=w)


def _median(values: np.ndarray) -> float:
    n = values.size
    part = np.partition(values, [(n - 1) // 2, n // 2])
    return 0.5 * (float(part[(n - 1) // 2]) + float(part[n // 2]))


def _irls(rays: np.ndarray, consensus: np.ndarray, focal_px: float,
          inlier_floor_px: float) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Tukey-weighted cone fit from a consensus set, iterated to its fixed point; returns axis,
    half-angle and the final consensus (the weights' support).

    The cone is the plane ``q . u = 1`` through the unit-ray tips (``q = a / cos(theta)``), so each
    weighted step is a 3x3 linear solve; its residual ``q . u - 1`` is the angular one times
    ``-tan(theta)`` to first order, which sets the weights. The end point depends only on the rays
    and the basin it starts in, not on the start: iteration stops when the weights' support stays
    the same and no residual moves by more than `_IRLS_TOL_PX` (a support still changing after half
    the iterations stays frozen for the scale, so a point hovering at the edge of the support cannot
    make the result depend on the iteration count).
    """
    inside = rays[consensus]
    q = np.linalg.solve(inside.T @ inside, inside.sum(axis=0))
    # In a frame whose z is near the axis the 3x3 systems are near diagonal, so the fixed point is
    # found to rounding rather than to the ~1e-12 of the raw normal equations.
    e1, e2 = _basis(_unit(q))
    rotation = np.array([e1, e2, _unit(q)])
    local = rays @ rotation.T
    q = rotation @ q
    # [u | 1] so that one product gives both sides of the weighted normal equations.
    extended = np.hstack([local, np.ones((len(local), 1))])
    across = float(np.sqrt(np.max(local[:, 0] ** 2 + local[:, 1] ** 2)))
    for it in range(_IRLS_ITERATIONS):
        px_per_unit = focal_px / np.sqrt(max(q @ q - 1.0, 1e-30))
        r_px = (local @ q - 1.0) * -px_per_unit
        w = _tukey_weights(r_px, consensus, inlier_floor_px)
        support = w > 0
        if np.count_nonzero(support) < MIN_EDGE_POINTS:
            return None
        normal = (local.T * w) @ extended
        q_new = np.linalg.solve(normal[:, :3], normal[:, 3])
        # |u . dq| <= |u_xy| |dq_xy| + |dq_z|: a bound on how far any residual moved, px.
        dq = q_new - q
        moved_px = (across * float(np.hypot(dq[0], dq[1])) + abs(float(dq[2]))) * px_per_unit
        q = q_new
        frozen = it >= _IRLS_ITERATIONS // 2
        if (frozen or np.array_equal(support, consensus)) and moved_px <= _IRLS_TOL_PX:
            break
        if not frozen:
            consensus = support
    norm = np.linalg.norm(q)
    if not norm > 1.0:
        return None
    return rotation.T @ q / norm, float(np.arccos(1.0 / norm)), consensus


_IRLS_ITERATIONS = 60
# Far below any inlier tolerance, far above the rounding floor of the iteration (~1e-8 px).
_IRLS_TOL_PX = 1e-7
# A start other than RANSAC's is taken when this share of the rays lies within ``outlier_px`` of it.
START_CONSENSUS_FRACTION = 0.8


def fit_cone_robust(camera: Camera, rays: np.ndarray, *, rng: np.random.Generator | None = None,
                    ransac_iterations: int = 200, inlier_floor_px: float = 0.08,
                    outlier_px: float = 1.0, seed: tuple[np.ndarray, float] | None = None) -> CentreFit | FitFailure:
    """The ``best`` method: RANSAC-seeded, Tukey-reweighted geometric cone fit.

    Parameters
    ----------
    camera : Camera
        Gives the focal length that turns angles into pixel-sized tolerances and
        maps the axis back to pixels.
    rays : ndarray, shape (N, 3)
        Unit rays through the un-distorted edge points, camera frame.
    rng : numpy.random.Generator, optional
        For the RANSAC samples (seeded with 0 when omitted, so results repeat).
    ransac_iterations : int
        3-ray samples to try.
    inlier_floor_px : float
        Least inlier tolerance, pixels (the tolerance is 3.5 robust sigmas above it).
    outlier_px : float
        Tolerance of the RANSAC consensus, pixels.
    seed : (ndarray (3,), float), optional
        A predicted cone (unit axis, camera frame; half-angle, rad), e.g. from a
        tracked pose.

    Notes
    -----
    The reweighting starts from the plane fitted to all ray tips when at least
    `START_CONSENSUS_FRACTION` of the rays lie within ``outlier_px`` of it (a
    clean rim), else from ``seed`` on the same condition, else from RANSAC; it
    then runs to its fixed point, which is the same from any of these starts.
    """
    n = len(rays)
    if n < MIN_EDGE_POINTS:
        return FitFailure("best", f"too few edge points ({n} < {MIN_EDGE_POINTS})")
    f = camera.focal_px
    tol2 = outlier_px**2
    n0, d0, cond = _plane_fit(rays)
    if cond < 1e-3:
        return FitFailure("best", "edge points lie on a line: no cone through them")
    # Starts for the reweighting, cheapest first: the plane through all ray tips (enough for a
    # clean rim), a predicted cone, then RANSAC. Each must agree with most rays to be taken.
    starts = [(n0, float(np.arccos(np.clip(d0, -1, 1))))]
    if seed is not None:
        starts.append((_unit(np.asarray(seed[0], dtype=np.float64)), float(seed[1])))
    start = None
    for axis, half in starts:
        if half < MAX_HALF_ANGLE_RAD:
            consensus = (_angles(axis, rays) - half) ** 2 * f * f < tol2
            if np.count_nonzero(consensus) >= START_CONSENSUS_FRACTION * n:
                start = axis, half, consensus
                break
    if start is None:
        rng = rng if rng is not None else np.random.default_rng(0)
        start = _ransac(rays, n0, d0, f, tol2, rng, ransac_iterations)
        if start is None:
            return FitFailure("best", "no plausible cone through the edge points")
    axis, half, consensus = start
    if np.count_nonzero(consensus) < MIN_EDGE_POINTS:
        return FitFailure("best", "no consistent rim among the edge points")
    robust = _irls(rays, consensus, f, inlier_floor_px)
    if robust is None:
        return FitFailure("best", "too few edge points agree on one rim")
    axis, half, consensus = robust
    # Least squares on the inliers, with the exact angular residuals.
    r_px = (_angles(axis, rays) - half) * f
    sigma = max(1.4826 * _median(np.abs(r_px[consensus])), 1e-4)
    inliers = np.abs(r_px) < max(3.5 * sigma, inlier_floor_px)
    if np.count_nonzero(inliers) < MIN_EDGE_POINTS:
        return FitFailure("best", "too few edge points agree on one rim")
    axis, half, jtj = _gauss_newton(rays[inliers], axis, half)
    resid = _angles(axis, rays[inliers]) - half
    dof = max(np.count_nonzero(inliers) - 3, 1)
    cov = np.linalg.inv(jtj) * float(resid @ resid) / dof
    return _result("best", camera, axis, half, rays, inliers, cov)


def _ransac(rays: np.ndarray, n0: np.ndarray, d0: float, f: float, tol2: float, rng: np.random.Generator,
            iterations: int) -> tuple[np.ndarray, float, np.ndarray] | None:
    """Best cone by truncated squared residual over the plane fit of all rays and 3-ray samples;
    returns axis, half-angle and the rays within tolerance of it."""
    n = len(rays)
    best_axis, best_half = n0, float(np.arccos(np.clip(d0, -1, 1)))
    best_score = (np.sum(np.minimum((_angles(best_axis, rays) - best_half) ** 2 * f * f, tol2))
                  if best_half < MAX_HALF_ANGLE_RAD else np.inf)
    # All samples at once: the plane through three unit rays has normal (u_j - u_i) x (u_k - u_i).
    idx = rng.integers(0, n, size=(iterations, 3))
    idx = idx[(idx[:, 0] != idx[:, 1]) & (idx[:, 1] != idx[:, 2]) & (idx[:, 0] != idx[:, 2])]
    normals = np.cross(rays[idx[:, 1]] - rays[idx[:, 0]], rays[idx[:, 2]] - rays[idx[:, 0]])
    norms = np.linalg.norm(normals, axis=1)
    good = norms > 1e-18
    normals = normals[good] / norms[good, None]
    d = np.einsum("ij,ij->i", normals, rays[idx[good, 0]])
    normals *= np.where(d < 0, -1.0, 1.0)[:, None]
    d = np.abs(d)
    halves = np.arccos(np.clip(d, -1, 1))
    # Only cones a sphere can make: straight edges (occluders) give half-angles near 90 deg.
    plausible = halves < MAX_HALF_ANGLE_RAD
    normals, halves, d = normals[plausible], halves[plausible], d[plausible]
    if len(normals):
        # Angular residuals to first order, (cos(theta) - u . a) / sin(theta): no arccos per ray and sample.
        r = (d[None, :] - rays @ normals.T) * (f / np.sin(halves))[None, :]
        scores = np.sum(np.minimum(r * r, tol2), axis=0)
        k = int(np.argmin(scores))
        if scores[k] < best_score:
            best_axis, best_half, best_score = normals[k], float(halves[k]), scores[k]
    if not np.isfinite(best_score):
        return None
    consensus = (_angles(best_axis, rays) - best_half) ** 2 * f * f < tol2
    return best_axis, best_half, consensus


def fit_centre(camera: Camera, rays: np.ndarray, *, method: Method = "best",
               rng: np.random.Generator | None = None,
               seed: tuple[np.ndarray, float] | None = None) -> CentreFit | FitFailure:
    """Fit the centre image of one sphere from the unit rays (N, 3) through its rim.

    ``ellipse`` returns its centre as a `CentreFit` whose axis is the ray
    through the ellipse's centre and whose half-angle is NaN. ``seed`` (a
    predicted cone) is used by ``best`` only, see `fit_cone_robust`.
    """
    rays = np.asarray(rays, dtype=np.float64)
    if rays.ndim != 2 or rays.shape[1] != 3:
        raise ValueError(f"rays must have shape (N, 3), got {rays.shape}")
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
    if len(rays) < MIN_EDGE_POINTS:
        return FitFailure(method, f"too few edge points ({len(rays)} < {MIN_EDGE_POINTS})")
    if np.any(rays[:, 2] <= 0):
        raise ValueError("rays must point forward (z > 0)")
    xy = rays[:, :2] / rays[:, 2:3]
    sv = np.linalg.svd(xy - xy.mean(axis=0), compute_uv=False)
    if not sv[1] > MIN_SPREAD_RATIO * sv[0]:
        return FitFailure(method, "edge points lie on a line: no rim through them")
    fit = _fit(camera, rays, method, rng, seed)
    if fit and method != "ellipse" and not (0 < fit.half_angle_rad < MAX_HALF_ANGLE_RAD and fit.axis_cam[2] > 0):
        return FitFailure(method, f"no plausible cone through the edge points (half-angle "
                                  f"{np.degrees(fit.half_angle_rad):.1f} deg)")
    return fit


def _fit(camera: Camera, rays: np.ndarray, method: str, rng, seed) -> CentreFit | FitFailure:
    if method == "ellipse":
        centre = ellipse_centre_px(camera, rays)
        if centre is None:
            return FitFailure("ellipse", "edge points do not determine an ellipse")
        xy = camera.pixels_to_normalised(centre)[0]
        axis = _unit(np.array([xy[0], xy[1], 1.0]))
        return CentreFit("ellipse", axis, float("nan"), centre, np.full((2, 2), np.nan), float("nan"),
                         np.ones(len(rays), bool), float("nan"))
    if method == "cone-linear":
        return fit_cone_linear(camera, rays)
    if method == "cone-nonlinear":
        return fit_cone_nonlinear(camera, rays)
    if method == "best":
        return fit_cone_robust(camera, rays, rng=rng, seed=seed)
    raise ValueError(f"unknown method {method!r}; expected one of {METHODS}")
