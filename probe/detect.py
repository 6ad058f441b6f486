"""Finding sphere images: bright or dark blobs of plausible size and roundness.

The search runs on a decimated copy of the image (area averaging), so that no
full-resolution pass touches the whole frame; each candidate is then checked
at full resolution inside its own region of interest, where the local levels
inside and outside the sphere set the threshold.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

log = logging.getLogger(__name__)

Polarity = Literal["bright", "dark", "auto"]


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


def _decimation(min_radius_px: float) -> int:
    # Keep the smallest sphere at least about 3 px in radius after decimation.
    return int(np.clip(np.floor(min_radius_px / 3.0), 1, 8))


def find_blobs(image: np.ndarray, *, polarity: Polarity = "auto", min_radius_px: float = 8.0,
               max_radius_px: float | None = None, min_solidity: float = 0.75,
               min_axis_ratio: float = 0.4) -> list[Blob]:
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

    Returns
    -------
    list of Blob
        Sorted by position (row, then column).
    """
    if image.ndim != 2:
        raise ValueError(f"image must be 2-D grey, got shape {image.shape}")
    height, width = image.shape
    full_scale = 255.0 if image.dtype == np.uint8 else 65535.0
    max_radius_px = max_radius_px or 0.5 * min(height, width)
    factor = _decimation(min_radius_px)
    small = cv2.resize(image.astype(np.float32), (width // factor, height // factor),
                       interpolation=cv2.INTER_AREA) if factor > 1 else image.astype(np.float32)
    bg = float(np.median(small))
    noise = 1.4826 * float(np.median(np.abs(small - bg))) + 1e-6
    polarities = ("bright", "dark") if polarity == "auto" else (polarity,)
    blobs: list[Blob] = []
    min_area = 0.4 * np.pi * (min_radius_px / factor) ** 2
    max_area = 1.2 * np.pi * (max_radius_px / factor) ** 2
    step = max(6.0 * noise, 0.04 * full_scale)
    for pol in polarities:
        sign = 1.0 if pol == "bright" else -1.0
        # Work on "brightness above background" so both polarities share one path.
        lifted = sign * (small - bg)

        def search(x0: int, y0: int, x1: int, y1: int, level: float, depth: int) -> list[Blob]:
            """Blobs in a box at a level; each component is first split at half its own height,
            so a sphere merged with dimmer clutter (an occluder, a reflection) comes out alone."""
            found: list[Blob] = []
            sub = lifted[y0:y1, x0:x1]
            count, labels, stats, _ = cv2.connectedComponentsWithStats((sub > level).astype(np.uint8), connectivity=8)
            for label in range(1, count):
                x, y, w, h, area = stats[label]
                if area < min_area:
                    continue
                inner: list[Blob] = []
                if depth < 3:
                    values = sub[y:y + h, x:x + w][labels[y:y + h, x:x + w] == label]
                    higher = 0.5 * float(np.percentile(values, 95))
                    if higher > level + step:
                        inner = search(x0 + x, y0 + y, x0 + x + w, y0 + y + h, higher, depth + 1)
                        # The split only counts if it removed a real part of the component.
                        split_area = sum(np.pi * (b.radius_px / factor) ** 2 for b in inner)
                        if inner and split_area > 0.7 * area:
                            inner = []
                if inner:
                    found += inner
                    continue
                if area <= max_area:
                    cx, cy = x0 + x, y0 + y
                    margin = int(0.25 * max(w, h) * factor) + 12
                    box = (max(cx * factor - margin, 0), max(cy * factor - margin, 0),
                           min((cx + w) * factor + margin, width), min((cy + h) * factor + margin, height))
                    blob = _check(image, box, pol, min_radius_px, max_radius_px, min_solidity, min_axis_ratio)
                    if blob is not None:
                        found.append(blob)
            return found

        blobs += search(0, 0, lifted.shape[1], lifted.shape[0], step, 0)
    blobs.sort(key=lambda b: (b.centre_px[1], b.centre_px[0]))
    return blobs


def _check(image: np.ndarray, box, polarity, min_radius_px, max_radius_px, min_solidity,
           min_axis_ratio) -> Blob | None:
    c0, r0, c1, r1 = box
    roi = image[r0:r1, c0:c1].astype(np.float32)
    border = np.concatenate([roi[0], roi[-1], roi[:, 0], roi[:, -1]])
    outside = float(np.median(border))
    inner = roi[roi > outside] if polarity == "bright" else roi[roi < outside]
    if inner.size == 0:
        return None
    inside = float(np.percentile(inner, 90 if polarity == "bright" else 10))
    threshold = 0.5 * (inside + outside)
    mask = (roi > threshold) if polarity == "bright" else (roi < threshold)
    mask = mask.astype(np.uint8)
    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    if count < 2:
        return None
    label = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    mask = (labels == label).astype(np.uint8)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=cv2.contourArea)
    area = float(cv2.contourArea(contour))
    if len(contour) < 8 or area <= 0:
        return None
    hull_area = float(cv2.contourArea(cv2.convexHull(contour)))
    solidity = area / hull_area if hull_area > 0 else 0.0
    (ex, ey), (ea, eb), _ = cv2.fitEllipseDirect(contour.astype(np.float32))
    radius = 0.25 * (ea + eb)
    axis_ratio = min(ea, eb) / max(ea, eb) if max(ea, eb) > 0 else 0.0
    if not (min_radius_px <= radius <= max_radius_px):
        log.debug("blob at %s: radius %.1f px outside [%.1f, %.1f]", (c0, r0), radius, min_radius_px, max_radius_px)
        return None
    if solidity < min_solidity or axis_ratio < min_axis_ratio:
        log.debug("blob at %s: solidity %.2f, axis ratio %.2f: not a sphere", (c0, r0), solidity, axis_ratio)
        return None
    x, y, w, h = cv2.boundingRect(contour)
    touches = (x + c0 <= 1 or y + r0 <= 1 or x + w + c0 >= image.shape[1] - 1 or y + h + r0 >= image.shape[0] - 1)
    moments = cv2.moments(mask, binaryImage=True)
    centre = np.array([moments["m10"] / moments["m00"] + c0, moments["m01"] / moments["m00"] + r0])
    return Blob(centre_px=centre, radius_px=float(radius), box=box, mask=mask, polarity=polarity,
                inside_level=inside, outside_level=outside, solidity=solidity, touches_border=touches)
