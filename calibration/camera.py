"""Pinhole camera with the full OpenCV lens-distortion model.

Conventions (see ``docs/conventions.md``): pixel (u, v) = (col, row) at the pixel
centre, camera axes x right, y down, z forward, ``x_cam = R x_world + t``.
Normalised coordinates are ``(X/Z, Y/Z)`` of a point in the camera frame before
distortion; "distorted normalised" are the same after the lens model, so that
``u = fx * x_d + cx`` and ``v = fy * y_d + cy``.

The distortion model is OpenCV's, coefficients in OpenCV's order
``k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tau_x tau_y]]]]``:

.. math::

    r^2 = x^2 + y^2,\\quad
    g = \\frac{1 + k_1 r^2 + k_2 r^4 + k_3 r^6}{1 + k_4 r^2 + k_5 r^4 + k_6 r^6}

    x_d = x g + 2 p_1 x y + p_2 (r^2 + 2 x^2) + s_1 r^2 + s_2 r^4

    y_d = y g + p_1 (r^2 + 2 y^2) + 2 p_2 x y + s_3 r^2 + s_4 r^4

followed by the tilted-sensor projection of ``tau_x, tau_y``. Un-distortion
inverts the tilt in closed form and the rest by Newton's method with the
analytic Jacobian, to machine precision (OpenCV's ``undistortPoints`` stops
after 5 fixed-point iterations by default and leaves visible error in the
corners of strongly distorted lenses).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DISTORTION_LENGTHS = (4, 5, 8, 12, 14)
_NEWTON_MAX_ITER = 60
_NEWTON_TOL = 1e-15


def _as_points(array: np.ndarray, dim: int, name: str) -> np.ndarray:
    points = np.asarray(array, dtype=np.float64)
    if points.ndim == 1 and points.shape[0] == dim:
        points = points[None, :]
    if points.ndim != 2 or points.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {np.shape(array)}")
    return points


def tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """OpenCV's tilted-sensor projection (``computeTiltProjectionMatrix``), 3x3."""
    cx, sx = np.cos(tau_x), np.sin(tau_x)
    cy, sy = np.cos(tau_y), np.sin(tau_y)
    rot_x = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    rot_y = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([
        [rot_xy[2, 2], 0, -rot_xy[0, 2]],
        [0, rot_xy[2, 2], -rot_xy[1, 2]],
        [0, 0, 1],
    ])
    return proj_z @ rot_xy


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera of a rig.

    Parameters
    ----------
    name : str
        Name used in rig files, sequences and reports.
    width, height : int
        Image size in pixels.
    fx, fy, cx, cy : float
        Intrinsics in pixels.
    dist : ndarray, shape (14,)
        OpenCV distortion coefficients, zero-padded to the full model.
    rotation : ndarray, shape (3, 3)
        ``R`` of ``cam_from_world``.
    translation_mm : ndarray, shape (3,)
        ``t`` of ``cam_from_world``, mm.
    dist_length : int
        How many coefficients the rig file gave (kept for writing it back).
    """

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    dist: np.ndarray = field(default_factory=lambda: np.zeros(14))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))
    translation_mm: np.ndarray = field(default_factory=lambda: np.zeros(3))
    dist_length: int = 5

    def __post_init__(self) -> None:
        dist = np.zeros(14)
        given = np.asarray(self.dist, dtype=np.float64).ravel()
        if given.size not in DISTORTION_LENGTHS + (14,):
            raise ValueError(f"dist must have one of {DISTORTION_LENGTHS} coefficients, got {given.size}")
        dist[: given.size] = given
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "rotation", np.asarray(self.rotation, dtype=np.float64).reshape(3, 3))
        object.__setattr__(self, "translation_mm", np.asarray(self.translation_mm, dtype=np.float64).reshape(3))
        tilt = tilt_matrix(dist[12], dist[13])
        object.__setattr__(self, "_tilt", tilt)
        object.__setattr__(self, "_tilt_inv", np.linalg.inv(tilt))
        object.__setattr__(self, "_has_tilt", bool(dist[12] != 0 or dist[13] != 0))

    # ------------------------------------------------------------------ frames
    @property
    def camera_matrix(self) -> np.ndarray:
        """3x3 intrinsic matrix ``K``."""
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    @property
    def cam_from_world(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.rotation
        out[:3, 3] = self.translation_mm
        return out

    @property
    def world_from_cam(self) -> np.ndarray:
        out = np.eye(4)
        out[:3, :3] = self.rotation.T
        out[:3, 3] = -self.rotation.T @ self.translation_mm
        return out

    @property
    def centre_world_mm(self) -> np.ndarray:
        """Optical centre in the world frame, mm."""
        return -self.rotation.T @ self.translation_mm

    @property
    def focal_px(self) -> float:
        """Geometric-mean focal length, pixels (a scale for angular residuals)."""
        return float(np.sqrt(self.fx * self.fy))

    def to_cam(self, points_world_mm: np.ndarray) -> np.ndarray:
        """World points (N, 3) mm to the camera frame (N, 3) mm."""
        points = _as_points(points_world_mm, 3, "points_world_mm")
        return points @ self.rotation.T + self.translation_mm

    # -------------------------------------------------------------- distortion
    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised (N, 2) to distorted normalised (N, 2)."""
        xy = _as_points(xy, 2, "xy")
        out = self._distort_no_tilt(xy)
        if self._has_tilt:
            hom = np.column_stack([out, np.ones(len(out))]) @ self._tilt.T
            out = hom[:, :2] / hom[:, 2:3]
        return out

    def _distort_no_tilt(self, xy: np.ndarray) -> np.ndarray:
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist[:12]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        g = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = x * g + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + r2 * (s1 + s2 * r2)
        yd = y * g + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + r2 * (s3 + s4 * r2)
        return np.column_stack([xd, yd])

    def _distort_jacobian(self, xy: np.ndarray) -> np.ndarray:
        """d(distorted, before tilt)/d(undistorted), shape (N, 2, 2)."""
        k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = self.dist[:12]
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        num = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        dnum = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        dden = k4 + r2 * (2 * k5 + 3 * k6 * r2)
        g = num / den
        dg = (dnum * den - num * dden) / (den * den)  # d g / d r2
        sx = s1 + 2 * s2 * r2
        sy = s3 + 2 * s4 * r2
        jac = np.empty((len(xy), 2, 2))
        jac[:, 0, 0] = g + 2 * x * x * dg + 2 * p1 * y + 6 * p2 * x + 2 * x * sx
        jac[:, 0, 1] = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y + 2 * y * sx
        jac[:, 1, 0] = 2 * x * y * dg + 2 * p1 * x + 2 * p2 * y + 2 * x * sy
        jac[:, 1, 1] = g + 2 * y * y * dg + 6 * p1 * y + 2 * p2 * x + 2 * y * sy
        return jac

    def undistort(self, xy_distorted: np.ndarray, *, initial: np.ndarray | None = None) -> np.ndarray:
        """Distorted normalised (N, 2) to undistorted normalised (N, 2).

        Points where Newton's method does not converge (outside the domain where
        the lens model is invertible) come back as NaN. ``initial`` (N, 2) is an
        optional first guess of the result (e.g. OpenCV's ``undistortPoints``):
        Newton's method then needs fewer steps to the same root.
        """
        target = _as_points(xy_distorted, 2, "xy_distorted")
        if self._has_tilt:
            hom = np.column_stack([target, np.ones(len(target))]) @ self._tilt_inv.T
            target = hom[:, :2] / hom[:, 2:3]
        if not np.any(self.dist[:12]):
            return target.copy()
        if initial is not None:
            xy = _as_points(initial, 2, "initial").copy()
            if xy.shape != target.shape:
                raise ValueError(f"initial must have shape {target.shape}, got {xy.shape}")
            xy[~np.isfinite(xy)] = target[~np.isfinite(xy)]
        else:
            xy = target.copy()
        active = np.ones(len(xy), dtype=bool)
        for _ in range(_NEWTON_MAX_ITER):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            cur = xy[idx]
            resid = self._distort_no_tilt(cur) - target[idx]
            jac = self._distort_jacobian(cur)
            det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
            step = np.column_stack([
                (jac[:, 1, 1] * resid[:, 0] - jac[:, 0, 1] * resid[:, 1]) / det,
                (-jac[:, 1, 0] * resid[:, 0] + jac[:, 0, 0] * resid[:, 1]) / det,
            ])
            xy[idx] = cur - step
            done = np.abs(step).max(axis=1) <= _NEWTON_TOL * (1 + np.abs(cur).max(axis=1))
            active[idx[done | ~np.isfinite(step).all(axis=1)]] = False
        resid = np.abs(self._distort_no_tilt(xy) - target).max(axis=1)
        jac = self._distort_jacobian(xy)
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        # A root where the lens map folds back (det <= 0) or points the other way is not the image.
        valid = (resid < 1e-12 * (1 + np.abs(target).max(axis=1))) & (det > 0) & (np.sum(xy * target, axis=1) >= 0)
        xy[~valid] = np.nan
        return xy

    # -------------------------------------------------------------- projection
    def normalised_to_pixels(self, xy: np.ndarray) -> np.ndarray:
        """Undistorted normalised (N, 2) to distorted pixels (N, 2)."""
        xd = self.distort(xy)
        return np.column_stack([self.fx * xd[:, 0] + self.cx, self.fy * xd[:, 1] + self.cy])

    def pixels_to_normalised(self, px: np.ndarray, *, initial: np.ndarray | None = None) -> np.ndarray:
        """Distorted pixels (N, 2) to undistorted normalised (N, 2); ``initial`` as in `undistort`."""
        px = _as_points(px, 2, "px")
        xd = np.column_stack([(px[:, 0] - self.cx) / self.fx, (px[:, 1] - self.cy) / self.fy])
        return self.undistort(xd, initial=initial)

    def project(self, points_world_mm: np.ndarray) -> np.ndarray:
        """World points (N, 3) mm to distorted pixels (N, 2)."""
        cam = self.to_cam(points_world_mm)
        return self.normalised_to_pixels(cam[:, :2] / cam[:, 2:3])

    def pixel_jacobian(self, xy: np.ndarray) -> np.ndarray:
        """d(distorted px)/d(undistorted normalised), shape (N, 2, 2).

        Used to carry covariances from ray space to pixels.
        """
        xy = _as_points(xy, 2, "xy")
        jac = self._distort_jacobian(xy)
        if self._has_tilt:
            d = self._distort_no_tilt(xy)
            hom = np.column_stack([d, np.ones(len(d))]) @ self._tilt.T
            w = hom[:, 2]
            h = self._tilt
            jt = np.empty((len(xy), 2, 2))
            for i in range(2):
                for j in range(2):
                    jt[:, i, j] = (h[i, j] * w - hom[:, i] * h[2, j]) / (w * w)
            jac = jt @ jac
        scale = np.array([[self.fx, 0.0], [0.0, self.fy]])
        return scale @ jac

    def rays_cam(self, px: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the camera frame through distorted pixels (N, 2)."""
        xy = self.pixels_to_normalised(px)
        rays = np.column_stack([xy, np.ones(len(xy))])
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def rays_world(self, px: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in the world frame through distorted pixels (N, 2)."""
        return self.rays_cam(px) @ self.rotation

    def in_image(self, px: np.ndarray, *, margin_px: float = 0.0) -> np.ndarray:
        """Which pixel positions (N, 2) lie inside the image, ``margin_px`` from the border."""
        px = _as_points(px, 2, "px")
        return (
            (px[:, 0] >= -0.5 + margin_px) & (px[:, 0] <= self.width - 0.5 - margin_px)
            & (px[:, 1] >= -0.5 + margin_px) & (px[:, 1] <= self.height - 0.5 - margin_px)
        )
