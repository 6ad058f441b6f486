"""Sub-pixel rim edges: on the true rim, normals outward, scatter tied to noise over contrast."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from conftest import rim_distance_px, true_cone
from probe.detect import Blob, find_blobs
from probe.edges import _window_half, rim_edges
from probe.render import RenderSettings, Sphere, render_view

# Blur-free partial-area edges are exact up to the 16 x 16 supersampled coverage.
EDGE_EXACT_TOL_PX = 0.005
# Single points near 45 degrees (where the sums switch from columns to rows) are the worst.
EDGE_EXACT_MAX_PX = 0.05
# Blurred rims (0.6-1.5 px), after the blur correction.
EDGE_BLURRED_TOL_PX = 0.005
# Edge scatter relative to the partial-area prediction noise * sqrt(2 m + 1) / contrast.
SCATTER_RATIO_BOUNDS = (0.7, 1.5)
# The mid-level crossing along the normal is a coarser, independent estimate of the same edge.
CROSS_METHOD_MEDIAN_PX = 0.03
CROSS_METHOD_MAX_PX = 0.1

MID_SPHERE = Sphere(np.array([30.0, -20.0, 300.0]), 24.0)      # r about 56 px
SMALL_SPHERE = Sphere(np.array([3.3, -2.1, 300.0]), 8.0)       # r about 19 px


def _edges(camera, sphere, settings, rng=None):
    rendering = render_view(camera, [sphere], settings=settings, rng=rng)
    blobs = find_blobs(rendering.image)
    assert len(blobs) == 1
    edges = rim_edges(rendering.image, blobs[0])
    axis, half = true_cone(camera.to_cam(sphere.centre_world_mm)[0], sphere.diameter_mm / 2)
    return rendering, blobs[0], edges, rim_distance_px(camera, edges.points_px, axis, half)


@pytest.fixture(scope="module")
def blur_free(small_camera):
    return _edges(small_camera, MID_SPHERE, RenderSettings(blur_sigma_px=0.0, noise_dn=0.0, bit_depth=16))


@pytest.fixture(scope="module")
def blurred(small_camera):
    return _edges(small_camera, MID_SPHERE, RenderSettings(noise_dn=0.0, bit_depth=16))


def test_blur_free_edges_lie_on_the_true_rim(blur_free):
    _, _, edges, dist = blur_free
    assert len(edges) > 200
    assert np.median(np.abs(dist)) < EDGE_EXACT_TOL_PX
    assert np.abs(dist).max() < EDGE_EXACT_MAX_PX


def test_blurred_edges_lie_on_the_true_rim(blurred):
    _, _, edges, dist = blurred
    assert len(edges) > 200
    assert np.median(np.abs(dist)) < EDGE_BLURRED_TOL_PX


@pytest.mark.parametrize("fixture", ["blur_free", "blurred"])
def test_normals_point_outward(request, fixture):
    rendering, _, edges, _ = request.getfixturevalue(fixture)
    outward = edges.points_px - rendering.truths[0].centre_px
    outward /= np.linalg.norm(outward, axis=1, keepdims=True)
    dots = np.sum(edges.normals_px * outward, axis=1)
    assert np.all(dots > 0)
    assert np.median(dots) > 0.99
    assert np.abs(np.linalg.norm(edges.normals_px, axis=1) - 1).max() < 1e-12


def test_edges_cover_the_whole_rim(blurred):
    rendering, _, edges, _ = blurred
    d = edges.points_px - rendering.truths[0].centre_px
    angles = np.arctan2(d[:, 1], d[:, 0])
    counts, _ = np.histogram(angles, bins=36, range=(-np.pi, np.pi))
    assert counts.min() >= 3


def test_contrast_is_the_step(blurred):
    _, blob, edges, _ = blurred
    step = abs(blob.inside_level - blob.outside_level)
    assert np.median(edges.contrast) == pytest.approx(step, rel=0.02)


def test_cross_method_mid_level_crossing(small_camera, blurred):
    """An independent estimate: where the profile along the normal crosses the mid level."""
    rendering, blob, edges, _ = blurred
    image = rendering.image.astype(np.float64)
    t = np.linspace(-4, 4, 161)
    pts = edges.points_px[:, None, :] + t[None, :, None] * edges.normals_px[:, None, :]
    profile = map_coordinates(image, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=3).reshape(len(edges), -1)
    mid = 0.5 * (blob.inside_level + blob.outside_level)
    offsets = []
    for row in profile:
        sign = np.sign(row - mid)
        k = np.flatnonzero(sign[:-1] != sign[1:])
        k = k[np.argmin(np.abs(t[k]))]
        offsets.append(t[k] + (mid - row[k]) / (row[k + 1] - row[k]) * (t[k + 1] - t[k]))
    offsets = np.abs(np.array(offsets))
    assert np.median(offsets) < CROSS_METHOD_MEDIAN_PX
    assert offsets.max() < CROSS_METHOD_MAX_PX


def test_edges_unbiased_at_the_largest_tolerated_blur(small_camera):
    _, _, _, dist = _edges(small_camera, SMALL_SPHERE, RenderSettings(noise_dn=0.0, blur_sigma_px=1.5, bit_depth=16))
    assert abs(np.median(dist)) < EDGE_BLURRED_TOL_PX


def test_blur_does_not_bias_the_rim(small_camera):
    """The blur correction holds over the tolerated range, and a sharp image stays exact.

    16 bit: noise-free 8-bit quantisation without dither biases the tails of the
    edge profile by itself (about 0.015 px inward); see the dithered test below.
    """
    medians = []
    for sigma in (0.0, 0.6, 0.9, 1.2, 1.5):
        _, _, _, dist = _edges(small_camera, SMALL_SPHERE,
                               RenderSettings(noise_dn=0.0, blur_sigma_px=sigma, bit_depth=16))
        medians.append(float(np.median(dist)))
    assert abs(medians[0]) < EDGE_EXACT_TOL_PX
    assert max(abs(m) for m in medians) < EDGE_BLURRED_TOL_PX


def test_eight_bit_with_sensor_noise_is_unbiased(small_camera):
    """Real 8-bit images carry at least ~1 DN of noise, which dithers the quantisation."""
    medians = []
    for seed in range(4):
        _, _, _, dist = _edges(small_camera, MID_SPHERE, RenderSettings(noise_dn=1.0, blur_sigma_px=1.2),
                               rng=np.random.default_rng(seed))
        medians.append(float(np.median(dist)))
    assert abs(np.mean(medians)) < EDGE_BLURRED_TOL_PX


@pytest.mark.parametrize("noise_dn", [2.0, 5.0])
def test_noisy_scatter_is_tied_to_noise_over_contrast(small_camera, noise_dn):
    settings = RenderSettings(noise_dn=noise_dn)
    contrast = (settings.foreground - settings.background) * settings.full_scale
    window = 2 * _window_half(1.5) + 1
    predicted_px = noise_dn * np.sqrt(window) / contrast
    dists, outward_ok = [], []
    for seed in range(6):
        rendering, _, edges, dist = _edges(small_camera, MID_SPHERE, settings, rng=np.random.default_rng(seed))
        dists.append(dist)
        outward = edges.points_px - rendering.truths[0].centre_px
        outward_ok.append(np.sum(edges.normals_px * outward, axis=1) > 0)
    dist = np.concatenate(dists)
    robust_std = 1.4826 * np.median(np.abs(dist - np.median(dist)))
    low, high = SCATTER_RATIO_BOUNDS
    assert low * predicted_px < robust_std < high * predicted_px
    assert abs(np.median(dist)) < EDGE_BLURRED_TOL_PX + 3 * robust_std / np.sqrt(len(dist))
    assert np.all(np.concatenate(outward_ok))


def test_flat_image_gives_no_edge_points():
    image = np.full((200, 200), 40, dtype=np.uint8)
    mask = np.zeros((60, 60), dtype=np.uint8)
    mask[20:40, 20:40] = 1
    blob = Blob(centre_px=np.array([100.0, 100.0]), radius_px=10.0, box=(70, 70, 130, 130), mask=mask,
                polarity="bright", inside_level=200.0, outside_level=40.0, solidity=1.0, touches_border=False)
    edges = rim_edges(image, blob)
    assert len(edges) == 0
    assert edges.points_px.shape == (0, 2) and edges.normals_px.shape == (0, 2)


def test_subset_keeps_fields_aligned(blurred):
    _, _, edges, _ = blurred
    keep = np.arange(len(edges)) % 3 == 0
    sub = edges.subset(keep)
    assert len(sub) == keep.sum()
    assert np.array_equal(sub.points_px, edges.points_px[keep])
    assert np.array_equal(sub.normals_px, edges.normals_px[keep])
    assert np.array_equal(sub.contrast, edges.contrast[keep])
