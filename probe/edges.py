"""Sub-pixel edge points of a sphere's rim, with their normals.

Edge pixels are the maxima of the gradient along the dominant axis (Canny's
non-maximum suppression, restricted to a band around the thresholded
silhouette). Each is then located to sub-pixel precision by the partial-area
effect (Trujillo-Pino et al. 2013): along the dominant axis, the sum of a
window of pixel values is linear in the area on either side of the edge, so the
sums of three adjacent columns (or rows) give the edge as a parabola
``y = a + b x + c x^2`` across them, exactly for a straight or parabolic edge
and for any symmetric blur:

.. math::

    S_j = (A + B)(m + \\tfrac12) + (A - B)\\,\\bar h_j, \\qquad
    \\bar h_j = a + b j + c j^2 + c / 12, \\quad j \\in \\{-1, 0, 1\\}

with ``A`` and ``B`` the levels on either side and ``2m + 1`` the window.

Blur along the edge smooths the column sums across columns, which moves a
curved edge inward by ``c sigma^2 = kappa sigma^2 / 2`` (the convolution of a
parabola with a Gaussian); ``sigma`` is measured per sphere from the second
moment of the edge profiles and the shift undone with the silhouette's mean
curvature, so the rim is unbiased for any blur.

References
----------
A. Trujillo-Pino, K. Krissian, M. Aleman-Flores, D. Santana-Cedres,
"Accurate subpixel edge location based on partial area effect",
Image and Vision Computing 31 (2013) 72-90, doi:10.1016/j.imavis.2012.10.005.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from probe.detect import Blob


@dataclass(frozen=True, eq=False)
class EdgePoints:
    """Sub-pixel rim points of one sphere image, distorted pixels.

    ``normals_px`` are unit vectors pointing out of the sphere's silhouette;
    ``contrast`` is the step across the edge (outside minus inside level,
    signed by polarity so that it is positive); ``curvature_per_px`` is the
    signed curvature of the local parabola.
    """

    points_px: np.ndarray
    normals_px: np.ndarray
    contrast: np.ndarray
    curvature_per_px: np.ndarray

    def __len__(self) -> int:
        return len(self.points_px)

    def subset(self, keep: np.ndarray) -> "EdgePoints":
        return EdgePoints(self.points_px[keep], self.normals_px[keep], self.contrast[keep],
                          self.curvature_per_px[keep])


def _window_half(blur_sigma_px: float) -> int:
    # The window must reach past the blurred step on both sides, plus one pixel
    # of slope across the three columns and one of placement error.
    return int(np.ceil(3.0 * np.hypot(blur_sigma_px, 0.5) + 2.0))


def rim_edges(image: np.ndarray, blob: Blob, *, max_blur_sigma_px: float = 1.5,
              min_contrast_fraction: float = 0.3) -> EdgePoints:
    """Sub-pixel edge points on the rim of one blob.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The whole camera image.
    blob : Blob
        Where the sphere is (from `probe.detect.find_blobs`).
    max_blur_sigma_px : float
        Largest optical blur the window must tolerate, pixels.
    min_contrast_fraction : float
        An edge point's step must be at least this fraction of the blob's
        inside-to-outside contrast (drops interior shading and faint clutter).

    Returns
    -------
    EdgePoints
        Possibly empty.
    """
    m = _window_half(max_blur_sigma_px)
    pad = m + 3
    c0, r0, c1, r1 = blob.box
    e0, f0 = max(c0 - pad, 0), max(r0 - pad, 0)
    e1, f1 = min(c1 + pad, image.shape[1]), min(r1 + pad, image.shape[0])
    roi = image[f0:f1, e0:e1].astype(np.float64)
    mask = np.zeros(roi.shape, dtype=np.uint8)
    mask[r0 - f0:r1 - f0, c0 - e0:c1 - e0] = blob.mask
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))
    band = (cv2.dilate(mask, kernel) > 0) & ~(cv2.erode(mask, kernel) > 0)

    smooth = cv2.GaussianBlur(roi, (0, 0), 1.0)
    gx = cv2.Sobel(smooth, cv2.CV_64F, 1, 0, ksize=3)
    gy = cv2.Sobel(smooth, cv2.CV_64F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    contrast = abs(blob.inside_level - blob.outside_level)
    # A blurred step of height C has a peak Sobel(3) response near 8 C / (sqrt(2 pi) sigma) / ... ;
    # a relative threshold on the band's own maximum is independent of that constant.
    band_peak = np.max(mag[band]) if band.any() else 0.0
    strong = band & (mag > 0.25 * band_peak)
    vertical = np.abs(gy) >= np.abs(gx)

    h, w = roi.shape
    inner = np.zeros_like(strong)
    inner[pad:h - pad, pad:w - pad] = True
    strong &= inner
    nms_v = (mag >= np.roll(mag, 1, axis=0)) & (mag > np.roll(mag, -1, axis=0))
    nms_h = (mag >= np.roll(mag, 1, axis=1)) & (mag > np.roll(mag, -1, axis=1))
    pick_v = strong & vertical & nms_v
    pick_h = strong & ~vertical & nms_h

    # Window sums and levels of every edge pixel, both orientations, in one set.
    parts = []
    for pick, transpose in ((pick_v, False), (pick_h, True)):
        img = roi.T if transpose else roi
        rows, cols = np.nonzero(pick.T if transpose else pick)
        if rows.size:
            sums, level_a, level_b, spread = _window_sums(img, rows, cols, m)
            parts.append((rows, cols, sums, level_a, level_b, spread, np.full(rows.size, transpose)))
    if not parts:
        empty = np.zeros((0, 2))
        return EdgePoints(empty, empty, np.zeros(0), np.zeros(0))
    rows, cols, sums, level_a, level_b, spread, transposed = (np.concatenate(x) for x in zip(*parts))
    inside_is_a = np.abs(level_a - blob.inside_level) < np.abs(level_b - blob.inside_level)
    inside = np.where(inside_is_a, level_a, level_b)
    outside = np.where(inside_is_a, level_b, level_a)
    # Levels vary slowly along the rim (shading, background); averaging neighbours along
    # the rim cuts their noise, which otherwise dominates the edge's.
    x_px = np.where(transposed, rows, cols) + e0
    y_px = np.where(transposed, cols, rows) + f0
    order = np.argsort(np.arctan2(y_px - blob.centre_px[1], x_px - blob.centre_px[0]))
    inside[order] = _smooth_along(inside[order])
    outside[order] = _smooth_along(outside[order])
    level_a = np.where(inside_is_a, inside, outside)
    level_b = np.where(inside_is_a, outside, inside)
    y_edge, x_edge, slope, curv, keep = _pae(sums, rows, cols, level_a, level_b, m)
    blur_var = _blur_variance(spread, slope, keep)
    # Tangent (1, slope) in (x, y) of this orientation; the normal points from A toward B,
    # which is outward when A is the inside.
    norm = np.hypot(slope, 1.0)
    sign = np.where(inside_is_a, 1.0, -1.0)
    nx, ny = -slope / norm * sign, sign / norm
    x_edge, y_edge = np.where(transposed, y_edge, x_edge), np.where(transposed, x_edge, y_edge)
    nx, ny = np.where(transposed, ny, nx), np.where(transposed, nx, ny)
    step = np.abs(level_a - level_b)
    keep &= step >= min_contrast_fraction * contrast
    # Undo the inward shift of blur along the curved rim (module docstring), c sigma^2 with the
    # silhouette's mean curvature: one point's own c is far noisier than its position, and the
    # rim's departure from a circle leaves a symmetric pattern that moves no centre.
    shift = blur_var / (2.0 * max(blob.radius_px, 1.0))
    points = np.column_stack([x_edge + e0 + shift * nx, y_edge + f0 + shift * ny])
    return EdgePoints(points[keep], np.column_stack([nx, ny])[keep], step[keep], curv[keep])


def _smooth_along(values: np.ndarray, half: int = 15) -> np.ndarray:
    """Running median along a closed rim; a point far from its neighbours keeps its own value."""
    n = values.size
    if n < 2 * half + 1:
        return values
    padded = np.concatenate([values[-half:], values, values[:half]])
    window = np.lib.stride_tricks.sliding_window_view(padded, 2 * half + 1)
    med = np.median(window, axis=1)
    resid = values - med
    sigma = 1.4826 * np.median(np.abs(resid)) + 1e-9
    return np.where(np.abs(resid) < 4 * sigma, med, values)


def _blur_variance(spread: np.ndarray, slope: np.ndarray, keep: np.ndarray) -> float:
    """The PSF's variance, px^2, from the edge profiles' second moments (median over the rim).

    A blurred step sampled along a column at slope ``b`` has a difference profile of
    variance ``sigma^2 (1 + b^2) + (b^2 + 2) / 12`` (the PSF stretched along the column,
    the pixel's footprint across the sloped edge, and the two pixel boxes of a difference).
    """
    if not np.any(keep):
        return 0.0
    b2 = slope[keep] ** 2
    est = (spread[keep] - (b2 + 2) / 12.0) / (1 + b2)
    return float(max(np.median(est), 0.0))


def _window_sums(img: np.ndarray, rows: np.ndarray, cols: np.ndarray, m: int):
    """Column sums (N, 3) over ``2m + 1`` rows at columns -1, 0, +1, the levels at both ends, and the
    second moment (px^2) of the centre column's difference profile."""
    offsets = np.arange(-m, m + 1)
    rr = rows[:, None] + offsets[None, :]
    sums = np.stack([img[rr, (cols + dc)[:, None]].sum(axis=1) for dc in (-1, 0, 1)], axis=1)
    # Levels from the two end rows over five columns: ten pixels each side.
    cc = cols[:, None] + np.arange(-2, 3)[None, :]
    level_a = 0.5 * (img[(rows - m)[:, None], cc].mean(axis=1) + img[(rows - m + 1)[:, None], cc].mean(axis=1))
    level_b = 0.5 * (img[(rows + m)[:, None], cc].mean(axis=1) + img[(rows + m - 1)[:, None], cc].mean(axis=1))
    profile = img[rr, cols[:, None]]
    diff = np.diff(profile, axis=1)
    diff *= np.sign(diff.sum(axis=1, keepdims=True))
    pos = offsets[:-1] + 0.5
    total = diff.sum(axis=1)
    total = np.where(np.abs(total) > 1e-9, total, 1.0)
    mean = (diff * pos).sum(axis=1) / total
    spread = (diff * (pos[None, :] - mean[:, None]) ** 2).sum(axis=1) / total
    return sums, level_a, level_b, spread


def _pae(sums: np.ndarray, rows: np.ndarray, cols: np.ndarray, level_a: np.ndarray, level_b: np.ndarray,
         m: int):
    """Partial-area-effect edge along the rows axis at (rows, cols); see the module docstring."""
    diff = level_a - level_b
    ok = np.abs(diff) > 1e-9
    diff = np.where(ok, diff, 1.0)
    h = (sums.T - (level_a + level_b) * (m + 0.5)) / diff
    c = 0.5 * (h[0] + h[2] - 2 * h[1])
    b = 0.5 * (h[2] - h[0])
    a = h[1] - c / 12.0
    curvature = 2 * c / (1 + b * b) ** 1.5
    keep = ok & (np.abs(a) <= 1.0) & (np.abs(b) <= 1.2) & (np.abs(curvature) < 0.5)
    return rows + a, cols.astype(np.float64), b, curvature, keep
