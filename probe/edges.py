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
from scipy.ndimage import median_filter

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


_BAND_HALF = 3
_BAND_KERNEL = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * _BAND_HALF + 1, 2 * _BAND_HALF + 1))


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
        Where the sphere is (from `probe.detect.find_blobs` or `probe.detect.blob_in_box`).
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
    height, width = image.shape
    c0, r0, _, _ = blob.box
    empty = EdgePoints(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    rows_any = np.flatnonzero(blob.mask.any(axis=1))
    cols_any = np.flatnonzero(blob.mask.any(axis=0))
    if rows_any.size == 0:
        return empty
    # Only the band around the silhouette is needed, and the windows and filters of its pixels:
    # the region is cut to that, which leaves every value the same as on the whole box.
    reach = _BAND_HALF + pad
    e0, f0 = max(c0 + int(cols_any[0]) - reach, 0), max(r0 + int(rows_any[0]) - reach, 0)
    e1 = min(c0 + int(cols_any[-1]) + 1 + reach, width)
    f1 = min(r0 + int(rows_any[-1]) + 1 + reach, height)
    roi = image[f0:f1, e0:e1].astype(np.float64)
    h, w = roi.shape
    mask = np.zeros(roi.shape, dtype=np.uint8)
    c1, r1 = c0 + blob.mask.shape[1], r0 + blob.mask.shape[0]
    ya, yb, xa, xb = max(f0, r0), min(f1, r1), max(e0, c0), min(e1, c1)
    mask[ya - f0:yb - f0, xa - e0:xb - e0] = blob.mask[ya - r0:yb - r0, xa - c0:xb - c0]
    band = cv2.subtract(cv2.dilate(mask, _BAND_KERNEL), cv2.erode(mask, _BAND_KERNEL))
    # The gradient only picks the edge pixels (the sub-pixel edge comes from the raw values): float32.
    smooth = cv2.GaussianBlur(roi.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(smooth, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(smooth, cv2.CV_32F, 0, 1, ksize=3)
    mag = cv2.magnitude(gx, gy)
    # A relative threshold on the band's own maximum is independent of the Sobel scale.
    band_xy = cv2.findNonZero(band)  # row-major order, as np.nonzero
    if band_xy is None:
        return empty
    band_cols, band_rows = band_xy.reshape(-1, 2).T
    band_mag = mag[band_rows, band_cols]
    band_peak = band_mag.max()
    contrast = abs(blob.inside_level - blob.outside_level)
    # Edge pixels: strong, not within ``pad`` of the image (or region) border, and a maximum of the
    # gradient along its dominant axis (rows where |gy| >= |gx|, else columns).
    lo_r, hi_r = max(r0, pad) - f0, min(r1, height - pad) - f0
    lo_c, hi_c = max(c0, pad) - e0, min(c1, width - pad) - e0
    ok = ((band_mag > 0.25 * band_peak) & (band_rows >= lo_r) & (band_rows < hi_r)
          & (band_cols >= lo_c) & (band_cols < hi_c))
    rr, cc, mm = band_rows[ok], band_cols[ok], band_mag[ok]
    vertical = np.abs(gy[rr, cc]) >= np.abs(gx[rr, cc])
    pick_v = vertical & (mm >= mag[rr - 1, cc]) & (mm > mag[rr + 1, cc])
    pick_h = ~vertical & (mm >= mag[rr, cc - 1]) & (mm > mag[rr, cc + 1])

    # Both orientations in one set: the row-wise picks in row-major order, then the column-wise ones
    # in column-major order (as on the transposed region); ``rows``/``cols`` are along/across the
    # window, so for the column-wise picks they are the pixel's column and row.
    hv, hc = rr[pick_h], cc[pick_h]
    order_h = np.lexsort((hv, hc))
    rows = np.concatenate([rr[pick_v], hc[order_h]])
    cols = np.concatenate([cc[pick_v], hv[order_h]])
    n_rowwise = int(np.count_nonzero(pick_v))
    transposed = np.zeros(rows.size, dtype=bool)
    transposed[n_rowwise:] = True
    if rows.size == 0:
        return empty
    sums, level_a, level_b, spread = _window_sums(_window_blocks(roi, rows, cols, n_rowwise, m))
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


def _median(values: np.ndarray) -> float:
    """np.median of a 1-D array, without its overhead."""
    n = values.size
    part = np.partition(values, [(n - 1) // 2, n // 2])
    return 0.5 * (float(part[(n - 1) // 2]) + float(part[n // 2]))


def _smooth_along(values: np.ndarray, half: int = 15) -> np.ndarray:
    """Running median along a closed rim; a point far from its neighbours keeps its own value."""
    n = values.size
    if n < 2 * half + 1:
        return values
    med = median_filter(values, size=2 * half + 1, mode="wrap")
    resid = np.abs(values - med)
    sigma = 1.4826 * _median(resid) + 1e-9
    return np.where(resid < 4 * sigma, med, values)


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
    return float(max(_median(est), 0.0))


def _window_blocks(roi: np.ndarray, rows: np.ndarray, cols: np.ndarray, n_rowwise: int, m: int) -> np.ndarray:
    """Pixel values (N, 5, 2m + 1) around each edge pixel: five lines across the window's axis, each
    ``2m + 1`` long along it; down the rows for the first ``n_rowwise`` pixels, along the columns for
    the rest (whose ``rows``/``cols`` are the pixel's column and row)."""
    width = roi.shape[1]
    across, along = np.arange(-2, 3)[:, None], np.arange(-m, m + 1)[None, :]
    down = (rows[:n_rowwise] * width + cols[:n_rowwise])[:, None, None] + (along * width + across)
    side = (cols[n_rowwise:] * width + rows[n_rowwise:])[:, None, None] + (along + across * width)
    return roi.ravel().take(np.concatenate([down, side]))


def _window_weights(m: int) -> np.ndarray:
    """(2m + 1, 6) weights along a window line: its sum; its first two and last two pixels; and the net
    step, first and second moments (px, px^2) of its difference profile, as weights on the pixels."""
    n = 2 * m + 1
    pos = np.arange(-m, m) + 0.5  # position of the difference between pixels k and k + 1
    w = np.zeros((n, 6))
    w[:, 0] = 1.0
    w[[0, 1], 1] = 1.0
    w[[-2, -1], 2] = 1.0
    for col, f in ((3, np.ones_like(pos)), (4, pos), (5, pos * pos)):
        # sum_k (x[k+1] - x[k]) f[k] = sum_j x[j] (f[j-1] - f[j]), with f = 0 beyond the ends.
        w[1:, col] += f
        w[:-1, col] -= f
    return w


def _window_sums(block: np.ndarray):
    """Column sums (N, 3) over the ``2m + 1`` rows of each window at columns -1, 0, +1, the levels
    at both ends, and the second moment (px^2) of the centre column's difference profile.

    Every pixel value is an integer and every weight a multiple of 1/4, so these are exact."""
    n, _, length = block.shape
    out = (block.reshape(-1, length) @ _window_weights((length - 1) // 2)).reshape(n, 5, 6)
    sums = out[:, 1:4, 0]
    # Levels from the two end rows over five columns: ten pixels each side.
    level_a = 0.1 * out[:, :, 1].sum(axis=1)
    level_b = 0.1 * out[:, :, 2].sum(axis=1)
    total, first, second = out[:, 2, 3], out[:, 2, 4], out[:, 2, 5]
    flat = total == 0
    total = np.where(flat, 1.0, total)
    mean = first / total
    # A profile with no net step has no spread to speak of.
    spread = np.where(flat, 0.0, second / total - mean * mean)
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
