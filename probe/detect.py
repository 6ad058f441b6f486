"""Finding sphere images: bright or dark blobs of plausible size and roundness.

The search runs on a decimated copy of the image (area averaging, straight
from the camera's integer pixels), so that no full-resolution pass touches the
whole frame; each candidate region is then handed to `blob_in_box`, which
works at full resolution inside the region only: the local levels inside and
outside the sphere set the threshold, and the region is re-drawn around the
silhouette it found until it settles. The settled blob depends on the sphere,
not on where the search started, so a tracker that starts from a predicted
region gets exactly the blob a full search gets.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import Literal

import cv2
import numba
import numpy as np

log = logging.getLogger(__name__)

Polarity = Literal["bright", "dark", "auto"]
# Passes of `blob_in_box` before a region that keeps moving is given up.
MAX_BOX_PASSES = 12


@dataclass(frozen=True, eq=False)
class Blob:
    """One candidate sphere image.

    ``box`` is ``(c0, r0, c1, r1)`` in full-resolution pixels, ends exclusive;
    ``mask`` is the thresholded silhouette inside that box.
    """

    centre_px: np.ndarray
    radius_px: float
    box: tuple[int, int, int, int]
    mask: np.ndarray
    polarity: Literal["bright", "dark"]
    inside_level: float
    outside_level: float
    solidity: float
    touches_border: bool


class Workspace:
    """Arrays reused from frame to frame (the decimated image and its halvings), by name."""

    def __init__(self) -> None:
        self._arrays: dict[str, np.ndarray] = {}

    def get(self, name: str, shape: tuple[int, ...], dtype) -> np.ndarray:
        arr = self._arrays.get(name)
        if arr is None or arr.shape != shape or arr.dtype != dtype:
            arr = self._arrays[name] = np.empty(shape, dtype=dtype)
        return arr


def _decimation(min_radius_px: float) -> int:
    # Keep the smallest sphere at least about 3 px in radius after decimation; powers of two
    # so that the decimation is a chain of 2x2 averages (OpenCV's fastest area resize).
    return int(2 ** np.clip(np.floor(np.log2(max(min_radius_px / 3.0, 1.0))), 0, 3))


def decimate(image: np.ndarray, factor: int, workspace: Workspace | None = None) -> np.ndarray:
    """Area-averaged image, ``factor`` (1, 2, 4 or 8) times smaller, in the image's own dtype."""
    workspace = workspace or Workspace()
    out = image
    step = 1
    while step < factor:
        h, w = out.shape[0] // 2, out.shape[1] // 2
        dst = workspace.get(f"half{step}", (h, w), image.dtype)
        out = cv2.resize(out[: 2 * h, : 2 * w], (w, h), dst=dst, interpolation=cv2.INTER_AREA)
        step *= 2
    return out


def _median_of_histogram(values: np.ndarray, counts: np.ndarray) -> float:
    """np.median of the sample whose sorted distinct values are ``values`` with ``counts``."""
    cum = np.cumsum(counts)
    n = int(cum[-1])
    lo = values[np.searchsorted(cum, (n - 1) // 2, side="right")]
    hi = values[np.searchsorted(cum, n // 2, side="right")]
    return 0.5 * (float(lo) + float(hi))


def background_and_noise(small: np.ndarray) -> tuple[float, float]:
    """Median, and the noise sigma from neighbouring pixels' differences, of an integer image.

    Both from histograms (no sort of the pixels). The noise comes from differences because a
    large uniform object (an occluder, a backdrop) makes the image's own spread bimodal; the
    MAD of horizontal neighbours' differences, over sqrt(2), sees only the noise. Every fourth row
    is plenty for two order statistics of millions of pixels, at a quarter of the time.
    """
    bins = 256 if small.dtype == np.uint8 else 65536
    if small.shape[0] >= 256:
        small = small[::4]
    hist = cv2.calcHist([small], [0], None, [bins], [0, bins]).ravel()
    values = np.flatnonzero(hist)
    bg = _median_of_histogram(values, hist[values])
    diff = cv2.absdiff(small[:, 1:], small[:, :-1])
    dhist = cv2.calcHist([diff], [0], None, [bins], [0, bins]).ravel()
    dvalues = np.flatnonzero(dhist)
    mad = _median_of_histogram(dvalues, dhist[dvalues])
    return bg, 1.4826 * mad / np.sqrt(2) + 1e-6


def find_blobs(image: np.ndarray, *, polarity: Polarity = "auto", min_radius_px: float = 8.0,
               max_radius_px: float | None = None, min_solidity: float = 0.75,
               min_axis_ratio: float = 0.4, workspace: Workspace | None = None) -> list[Blob]:
    """Find sphere images in a grey image.

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8 or uint16
        The camera image.
    polarity : {"bright", "dark", "auto"}
        Bright spheres on a dark background, the reverse, or both.
    min_radius_px, max_radius_px : float
        Plausible silhouette radii, full-resolution pixels.
    min_solidity : float
        Least area / convex-hull area; a sphere partly hidden by a straight
        occluder stays convex, clutter does not. Two spheres overlapping in the
        image make one blob of solidity down to about 0.8: the locator fits both.
    min_axis_ratio : float
        Least minor / major axis of the silhouette (two touching spheres: 0.5).
    workspace : Workspace, optional
        Buffers to reuse for the decimated image (a tracker keeps one per camera).

    Returns
    -------
    list of Blob
        Sorted by position (row, then column).
    """
    if image.ndim != 2:
        raise ValueError(f"image must be 2-D grey, got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise TypeError(f"image must be uint8 or uint16, got {image.dtype}")
    height, width = image.shape
    full_scale = 255.0 if image.dtype == np.uint8 else 65535.0
    max_radius_px = max_radius_px or 0.5 * min(height, width)
    factor = _decimation(min_radius_px)
    small = decimate(image, factor, workspace)
    bg, noise = background_and_noise(small)
    polarities = ("bright", "dark") if polarity == "auto" else (polarity,)
    found: dict[tuple, Blob] = {}
    memo: dict = {}
    min_area = 0.4 * np.pi * (min_radius_px / factor) ** 2
    full_min_area = 0.4 * np.pi * min_radius_px ** 2
    max_area = 1.2 * np.pi * (max_radius_px / factor) ** 2
    step = max(6.0 * noise, 0.04 * full_scale)
    for pol in polarities:
        sign = 1.0 if pol == "bright" else -1.0

        def above(sub: np.ndarray, level: float) -> np.ndarray:
            """Pixels whose brightness above background (by polarity) exceeds ``level``; integer
            pixels compare against the rounded threshold exactly."""
            if pol == "bright":
                return cv2.threshold(sub, np.floor(bg + level), 1, cv2.THRESH_BINARY)[1].astype(np.uint8, copy=False)
            return cv2.threshold(sub, np.ceil(bg - level) - 1, 1, cv2.THRESH_BINARY_INV)[1].astype(np.uint8, copy=False)

        def search(x0: int, y0: int, x1: int, y1: int, level: float, depth: int) -> list[tuple]:
            """Candidate blobs in a box at a level; each region (an outer contour) is first split at half
            its own height, so a sphere merged with dimmer clutter (an occluder, a reflection) comes
            out alone."""
            boxes: list[tuple] = []
            binary = above(small[y0:y1, x0:x1], level)
            # Outer contours find the regions far faster than a labelling of the whole image.
            contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            for contour in contours:
                x, y, w, h = cv2.boundingRect(contour)
                region = binary[y:y + h, x:x + w]
                area = cv2.countNonZero(region)
                if area < min_area:
                    continue
                inner: list[tuple] = []
                brighter: list[tuple] = []
                if depth < 3:
                    values = sign * (small[y0 + y:y0 + y + h, x0 + x:x0 + x + w][region > 0] - bg)
                    p95, p995 = np.percentile(values, [95, 99.5])
                    higher = 0.5 * float(p95)
                    if higher > level + step:
                        inner = search(x0 + x, y0 + y, x0 + x + w, y0 + y + h, higher, depth + 1)
                        # The split only counts if it removed a real part of the region.
                        split_area = sum(np.pi * (r / factor) ** 2 for _, r in inner)
                        if inner and split_area > 0.7 * area:
                            inner = []
                    # A small sphere inside a large dimmer region (an occluder filling most of it)
                    # barely moves the 95th percentile: split at half the region's peak as well. What
                    # the region itself gives stays too; the rim fit rejects outlines that are no rim.
                    peak = 0.5 * float(p995)
                    if not inner and peak > max(level, higher) + step:
                        brighter = [b for b in search(x0 + x, y0 + y, x0 + x + w, y0 + y + h, peak, depth + 1)
                                    if np.pi * (b[1] / factor) ** 2 < 0.5 * area]
                if inner:
                    boxes += inner
                    continue
                boxes += brighter
                if area <= max_area:
                    cx, cy = x0 + x, y0 + y
                    margin = int(0.25 * max(w, h) * factor) + 12
                    box = (max(cx * factor - margin, 0), max(cy * factor - margin, 0),
                           min((cx + w) * factor + margin, width), min((cy + h) * factor + margin, height))
                    # Every silhouette of sphere size in the region, each settled on its own: spheres that
                    # touch at the decimated scale are apart at full resolution.
                    shapes = _silhouettes(image, box, pol)
                    for contour in (shapes[2] if shapes else ()):
                        if cv2.contourArea(contour) < full_min_area:
                            continue
                        x, y, w, h = cv2.boundingRect(contour)
                        start = box_around((x + box[0], y + box[1], w, h), width, height)
                        blob = blob_in_box(image, start, pol, min_radius_px=min_radius_px, max_radius_px=max_radius_px,
                                           min_solidity=min_solidity, min_axis_ratio=min_axis_ratio, memo=memo)
                        if blob is not None:
                            boxes.append((blob, blob.radius_px))
            return boxes

        for blob, _ in search(0, 0, small.shape[1], small.shape[0], step, 0):
            # Two search regions that settle on the same silhouette are one blob.
            found.setdefault((blob.box, blob.polarity), blob)
    return sorted(found.values(), key=lambda b: (b.centre_px[1], b.centre_px[0]))


def box_around(bbox: tuple[int, int, int, int], width: int, height: int) -> tuple[int, int, int, int]:
    """The region `blob_in_box` keeps around a silhouette's bounding box ``(x, y, w, h)``, clipped."""
    x, y, w, h = (int(v) for v in bbox)
    margin = int(0.15 * max(w, h)) + 10
    return (max(x - margin, 0), max(y - margin, 0), min(x + w + margin, width), min(y + h + margin, height))


def _levels(roi: np.ndarray, polarity: str) -> tuple[float, float] | None:
    """Outside level (median of the region's border) and inside level (the 90th percentile, or 10th
    for dark spheres, of the pixels beyond it), both as np.median and np.percentile give them."""
    bright = polarity == "bright"
    ok, outside, inside = _levels_kernel(roi, 256 if roi.dtype == np.uint8 else 65536, bright, 0.9 if bright else 0.1)
    return (outside, inside) if ok else None


@numba.njit(cache=True, nogil=True)
def _levels_kernel(roi, bins, bright, q):
    h, w = roi.shape
    border = np.empty(2 * w + 2 * (h - 2), dtype=np.int64)
    n = 0
    for c in range(w):
        border[n] = roi[0, c]
        border[n + 1] = roi[h - 1, c]
        n += 2
    for r in range(1, h - 1):
        border[n] = roi[r, 0]
        border[n + 1] = roi[r, w - 1]
        n += 2
    if bins <= 256:
        # 8-bit: the two middle values from counts, a quarter of the time of sorting the border.
        counts = np.zeros(bins, dtype=np.int64)
        for i in range(n):
            counts[border[i]] += 1
        outside = 0.5 * (float(_value_at_rank(counts, (n - 1) // 2)) + float(_value_at_rank(counts, n // 2)))
    else:
        border.sort()
        outside = 0.5 * (float(border[(n - 1) // 2]) + float(border[n // 2]))
    # Every pixel into the histogram: a test per pixel against a level in the noise costs more.
    hist = np.zeros(bins, dtype=np.int64)
    for r in range(h):
        row = roi[r]
        for c in range(w):
            hist[row[c]] += 1
    # The pixels beyond the outside level, in increasing order of value.
    first, last = (int(np.floor(outside)) + 1, bins) if bright else (0, int(np.ceil(outside)))
    total = 0
    for v in range(first, last):
        total += hist[v]
    if total == 0:
        return False, outside, 0.0
    # In float32, as on OpenCV's histogram counts: the level is then the one every earlier release gave.
    pos = np.float32(q) * np.float32(total - 1)
    k_lo, k_hi = np.floor(pos), np.ceil(pos)
    lo, hi, seen = -1, -1, 0
    for v in range(first, last):
        if hist[v] == 0:
            continue
        seen += hist[v]
        if lo < 0 and seen > k_lo:
            lo = v
        if seen > k_hi:
            hi = v
            break
    return True, outside, lo + float(pos - k_lo) * (hi - lo)


@numba.njit(cache=True, nogil=True)
def _value_at_rank(counts, rank):
    """The value at ``rank`` (0-based) of the sorted values that ``counts`` counts."""
    seen = 0
    for v in range(counts.shape[0]):
        seen += counts[v]
        if seen > rank:
            return v
    return counts.shape[0] - 1


@numba.njit(cache=True, nogil=True)
def _mask_centroid(mask):
    """Centroid (x, y) of a binary mask's pixels, as cv2.moments(binaryImage=True) gives it."""
    m00, m10, m01 = 0, 0, 0
    h, w = mask.shape
    for r in range(h):
        for c in range(w):
            if mask[r, c]:
                m00 += 1
                m10 += c
                m01 += r
    return m10 / m00, m01 / m00


def _silhouettes(image: np.ndarray, box: tuple[int, int, int, int], polarity: str,
                 levels: tuple[float, float] | None = None):
    """The region's levels (or the ``levels`` given) and the outer contours of its pixels beyond
    the mid-level (region coordinates): (outside, inside, contours), or None when nothing is beyond
    the outside level."""
    c0, r0, c1, r1 = box
    roi = image[r0:r1, c0:c1]
    if levels is None:
        levels = _levels(roi, polarity)
    if levels is None:
        return None
    outside, inside = levels
    threshold = 0.5 * (inside + outside)
    # Integer pixels: v > t  <=>  v > floor(t), and v < t  <=>  v <= ceil(t) - 1.
    if polarity == "bright":
        binary = cv2.threshold(roi, math.floor(threshold), 1, cv2.THRESH_BINARY)[1]
    else:
        binary = cv2.threshold(roi, math.ceil(threshold) - 1, 1, cv2.THRESH_BINARY_INV)[1]
    contours, _ = cv2.findContours(binary.astype(np.uint8, copy=False), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    return outside, inside, contours


def _settle_pass(image: np.ndarray, box: tuple[int, int, int, int], polarity: str, target: np.ndarray | None,
                 levels: tuple[float, float] | None = None):
    """One pass of `blob_in_box`: the silhouette nearest ``target`` (default: the region's centre) and
    the region re-drawn around it; (outside, inside, contour, bounding rect, new region) or None.
    With ``levels`` (outside, inside) given instead of measured, only a guess of the new region."""
    height, width = image.shape
    c0, r0, c1, r1 = (int(v) for v in box)
    if c1 - c0 < 3 or r1 - r0 < 3:
        return None
    shapes = _silhouettes(image, box, polarity, levels)
    if shapes is None or not shapes[2]:
        return None
    outside, inside, contours = shapes
    if len(contours) == 1:
        pick, (x, y, w, h) = 0, cv2.boundingRect(contours[0])
    else:
        # Plain floats: numpy scalars cost a microsecond an operation.
        ax, ay = (0.5 * (c0 + c1 - 1), 0.5 * (r0 + r1 - 1)) if target is None else (float(target[0]), float(target[1]))
        rects = [cv2.boundingRect(c) for c in contours]

        def distance(i: int) -> tuple[float, int]:
            """From the aim to a silhouette's box centre (ties to the larger one)."""
            x, y, w, h = rects[i]
            return math.hypot(c0 + x + 0.5 * (w - 1) - ax, r0 + y + 0.5 * (h - 1) - ay), -w * h

        pick = min(range(len(contours)), key=distance)
        x, y, w, h = rects[pick]
    if x == 0 or y == 0 or x + w == c1 - c0 or y + h == r1 - r0:
        # Cut by the region: reach well past it (a settled region never cuts its silhouette).
        settled = box_around((x + c0 - w // 2, y + r0 - h // 2, 2 * w, 2 * h), width, height)
    else:
        settled = box_around((x + c0, y + r0, w, h), width, height)
    return outside, inside, contours[pick], (x, y, w, h), settled


def guess_region(image: np.ndarray, box: tuple[int, int, int, int], polarity: Literal["bright", "dark"],
                 levels: tuple[float, float], near_px: np.ndarray) -> tuple[int, int, int, int] | None:
    """Where `blob_in_box` will most likely settle, from one cheap pass at known ``levels``
    (outside, inside; e.g. the sphere's in the last frame) instead of measured ones: a start
    that then often settles in one pass. Where it starts changes no blob, only the passes.

    The silhouette under ``near_px`` is traced row by row from there, which reads a few pixels a
    row; only when that point is not on a silhouette, or the silhouette meets the region's edge,
    are the region's contours found as `blob_in_box` finds them."""
    c0, r0, c1, r1 = (int(v) for v in box)
    x, y = float(near_px[0]), float(near_px[1])
    if c1 - c0 >= 3 and r1 - r0 >= 3 and math.isfinite(x) and math.isfinite(y):
        u, v = int(round(x)) - c0, int(round(y)) - r0
        threshold = 0.5 * (levels[0] + levels[1])
        if 0 <= u < c1 - c0 and 0 <= v < r1 - r0 and math.isfinite(threshold):
            bright = polarity == "bright"
            # The threshold of `_silhouettes`, as an integer: beyond it means > for bright, <= for dark.
            level = math.floor(threshold) if bright else math.ceil(threshold) - 1
            traced = _trace_extent(image[r0:r1, c0:c1], level, bright, u, v)
            if traced[2] > 0:
                x0, y0, w, h = traced
                return box_around((x0 + c0, y0 + r0, w, h), *image.shape[::-1])
    found = _settle_pass(image, box, polarity, np.asarray(near_px, dtype=np.float64), levels)
    return None if found is None else found[-1]


@numba.njit(cache=True, nogil=True)
def _trace_extent(roi, level, bright, u, v):
    """Bounding box (x, y, w, h) of the silhouette through pixel (u, v) of ``roi``, its pixels those
    beyond ``level`` (> for bright, <= for dark), traced a row at a time up and down from row v
    through the pixels within one column of the row before (so 8-connected); w = 0 when (u, v) is
    not beyond the level or the silhouette reaches the region's edge."""
    h, w = roi.shape
    fail = (0, 0, 0, 0)
    if not _beyond(roi[v, u], level, bright):
        return fail
    a, b = u, u
    row = roi[v]
    while a > 0 and _beyond(row[a - 1], level, bright):
        a -= 1
    while b < w - 1 and _beyond(row[b + 1], level, bright):
        b += 1
    x0, x1, y0, y1 = a, b, v, v
    for direction in (-1, 1):
        lo, hi, y = a, b, v + direction
        while 0 <= y < h:
            row = roi[y]
            p, q = max(lo - 1, 0), min(hi + 1, w - 1)
            while p <= q and not _beyond(row[p], level, bright):
                p += 1
            if p > q:
                break
            while not _beyond(row[q], level, bright):
                q -= 1
            while p > 0 and _beyond(row[p - 1], level, bright):
                p -= 1
            while q < w - 1 and _beyond(row[q + 1], level, bright):
                q += 1
            lo, hi = p, q
            x0, x1 = min(x0, lo), max(x1, hi)
            y0, y1 = min(y0, y), max(y1, y)
            y += direction
    if x0 == 0 or y0 == 0 or x1 == w - 1 or y1 == h - 1:
        return fail
    return (x0, y0, x1 - x0 + 1, y1 - y0 + 1)


@numba.njit(cache=True, nogil=True, inline="always")
def _beyond(value, level, bright):
    """Whether a pixel value is on the silhouette's side of an integer ``level``."""
    return value > level if bright else value <= level


def blob_in_box(image: np.ndarray, box: tuple[int, int, int, int], polarity: Literal["bright", "dark"], *,
                min_radius_px: float = 8.0, max_radius_px: float | None = None, min_solidity: float = 0.75,
                min_axis_ratio: float = 0.4, near_px: np.ndarray | None = None,
                memo: dict | None = None) -> Blob | None:
    """The sphere image in a region of an image, or None.

    Thresholds the region half-way between its outside level (the median of
    its border) and inside level, keeps the silhouette (outer contour) nearest
    the region's centre, and re-draws the region around it (`box_around`) until
    the region stays put (or, when the levels flip between regions a pixel
    apart, at the least region of that cycle); then checks size, solidity and
    roundness. A settled region is centred on its silhouette, so it settles
    there from any start that first picks that silhouette.

    Parameters
    ----------
    image : ndarray, shape (H, W), uint8 or uint16
        The whole camera image.
    box : tuple of int
        ``(c0, r0, c1, r1)``, full-resolution pixels, ends exclusive: where to start.
    polarity : {"bright", "dark"}
    min_radius_px, max_radius_px, min_solidity, min_axis_ratio
        As in `find_blobs`.
    near_px : ndarray, shape (2,), optional
        Where the sphere is expected (e.g. predicted by a tracker): the first pass
        picks the silhouette nearest this point rather than the region's centre.
    memo : dict, optional
        Passes already made on this image, shared by the calls of one search (many of
        its regions settle through the same ones).
    """
    height, width = image.shape
    max_radius_px = max_radius_px or 0.5 * min(height, width)
    target = None if near_px is None else np.asarray(near_px, dtype=np.float64)
    memo = {} if memo is None else memo

    def settle(box, target):
        if target is not None:
            return _settle_pass(image, box, polarity, target)
        key = (box, polarity)
        if key not in memo:
            memo[key] = _settle_pass(image, box, polarity, None)
        return memo[key]

    visited: list[tuple[int, int, int, int]] = []
    for _ in range(MAX_BOX_PASSES):
        found = settle(box, target)
        if found is None:
            return None
        target = None
        if found[-1] == box:
            break
        visited.append(box)
        if found[-1] in visited:
            # A cycle (a level flipping by one grey value as the region shifts by a pixel): its
            # least region ends it, the same one whichever way the cycle was entered.
            box = min(visited[visited.index(found[-1]):])
            found = settle(box, None)
            if found is None:
                return None
            break
        box = found[-1]
    else:
        log.debug("region at %s does not settle around one silhouette", box[:2])
        return None
    outside, inside, contour, (x, y, w, h), _ = found
    c0, r0, c1, r1 = box
    # The silhouette with its holes filled: a sphere's image has none.
    mask = np.zeros((r1 - r0, c1 - c0), dtype=np.uint8)
    cv2.drawContours(mask, [contour], -1, 1, thickness=cv2.FILLED)
    area = float(cv2.contourArea(contour))
    if len(contour) < 8 or area <= 0:
        return None
    hull_area = float(cv2.contourArea(cv2.convexHull(contour)))
    solidity = area / hull_area if hull_area > 0 else 0.0
    # Integer points as they are: OpenCV turns each to float as the cast would, at half the cost.
    (ex, ey), (ea, eb), _ = cv2.fitEllipseDirect(contour)
    radius = 0.25 * (ea + eb)
    axis_ratio = min(ea, eb) / max(ea, eb) if max(ea, eb) > 0 else 0.0
    if not (min_radius_px <= radius <= max_radius_px):
        log.debug("blob at %s: radius %.1f px outside [%.1f, %.1f]", (c0, r0), radius, min_radius_px, max_radius_px)
        return None
    if solidity < min_solidity or axis_ratio < min_axis_ratio:
        log.debug("blob at %s: solidity %.2f, axis ratio %.2f: not a sphere", (c0, r0), solidity, axis_ratio)
        return None
    touches = (x + c0 <= 1 or y + r0 <= 1 or x + w + c0 >= width - 1 or y + h + r0 >= height - 1)
    mx, my = _mask_centroid(mask)
    centre = np.array([mx + c0, my + r0])
    return Blob(centre_px=centre, radius_px=float(radius), box=box, mask=mask, polarity=polarity,
                inside_level=inside, outside_level=outside, solidity=solidity, touches_border=touches)
