"""The probe's pose and its tip, from the spheres located in one frame.

1. Assignment: which located sphere is which sphere of the probe. Triplets of
   located centres are matched to triplets of the probe's spheres by their
   pairwise distances and sizes; each consistent triplet gives a pose, which
   collects every other located sphere that falls on a probe sphere. The
   hypothesis with most spheres (then least residual) wins; a different
   assignment that explains as many spheres about as well is "ambiguous".
   Stray blobs (reflections, other balls) fit no hypothesis and stay out.
2. ``world_from_probe`` by weighted least squares (Umeyama without scale,
   weights from each centre's covariance).
3. Refinement against the rim rays of all spheres in all views at once: the
   six pose parameters minimise the rim residuals of `probe.stereo.rim_residuals`
   with each sphere's centre ``C_j = R p_j + t`` and its diameter from the probe file.
4. The tip ``R p_tip + t`` and its covariance from the pose's.

References
----------
S. Umeyama, "Least-squares estimation of transformation parameters between
two point patterns", IEEE TPAMI 13(4) (1991) 376-380, doi:10.1109/34.88573.
"""

from __future__ import annotations

import itertools
import logging
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from calibration.probe_file import ProbeGeometry
from calibration.rig import Rig
from probe.locate import ImageResult, SphereImage, locate_in_image
from probe.stereo import fit_sphere_to_rims, match_views, rim_residuals, triangulate

log = logging.getLogger(__name__)

Status = Literal["ok", "too few spheres", "ambiguous", "residual over limit"]


@dataclass(frozen=True)
class PoseOptions:
    """Gates and tolerances of the per-frame pose.

    ``distance_tol_mm`` is how far a located pairwise distance may be from the
    probe's; ``diameter_tol_mm`` the same for sizes; ``max_rms_mm`` the gate on
    the fit residual; ``min_spheres`` the least number of spheres for a pose.
    """

    distance_tol_mm: float = 0.4
    diameter_tol_mm: float = 0.6
    max_rms_mm: float = 0.05
    min_spheres: int = 3
    refine: bool = True


@dataclass(frozen=True, eq=False)
class SphereUse:
    """One probe sphere used in a frame: its index in the probe file and its located centre."""

    index: int
    centre_world_mm: np.ndarray
    residual_mm: float


@dataclass(frozen=True, eq=False)
class ProbePose:
    """The probe in one frame.

    ``rms_mm`` is sqrt(sum_j |C_j - (R p_j + t)|^2 / n) over the spheres used,
    with ``C_j`` the located centres. ``tip_world_mm`` and ``world_from_probe``
    are None unless ``status == "ok"``.
    """

    status: Status
    reason: str
    world_from_probe: np.ndarray | None = None
    cov_pose: np.ndarray | None = None
    tip_world_mm: np.ndarray | None = None
    cov_tip_world_mm2: np.ndarray | None = None
    spheres: tuple[SphereUse, ...] = ()
    rms_mm: float = float("nan")
    rim_rms_px: float = float("nan")

    def __bool__(self) -> bool:
        return self.status == "ok"


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])


def _rodrigues(w: np.ndarray) -> np.ndarray:
    angle = np.linalg.norm(w)
    if angle < 1e-15:
        return np.eye(3) + _skew(w)
    k = _skew(w / angle)
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


def fit_rigid(model_mm: np.ndarray, measured_mm: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """``world_from_probe`` (4, 4) minimising sum w_i |measured_i - (R model_i + t)|^2.

    Parameters
    ----------
    model_mm : ndarray, shape (N, 3)
        Points in the probe frame.
    measured_mm : ndarray, shape (N, 3)
        The same points in the world frame.
    weights : ndarray, shape (N,), optional
    """
    model_mm = np.asarray(model_mm, dtype=np.float64)
    measured_mm = np.asarray(measured_mm, dtype=np.float64)
    if model_mm.shape != measured_mm.shape or model_mm.ndim != 2 or model_mm.shape[1] != 3 or len(model_mm) < 3:
        raise ValueError(f"need matching (N>=3, 3) point sets, got {model_mm.shape} and {measured_mm.shape}")
    w = np.ones(len(model_mm)) if weights is None else np.asarray(weights, dtype=np.float64)
    w = w / w.sum()
    mu_m = w @ model_mm
    mu_d = w @ measured_mm
    cov = (measured_mm - mu_d).T @ ((model_mm - mu_m) * w[:, None])
    u, _, vt = np.linalg.svd(cov)
    d = np.sign(np.linalg.det(u @ vt))
    rot = u @ np.diag([1, 1, d]) @ vt
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = mu_d - rot @ mu_m
    return out


def _apply(world_from_probe: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ world_from_probe[:3, :3].T + world_from_probe[:3, 3]


@dataclass(frozen=True, eq=False)
class Candidate:
    """A possible sphere: a pair (or more) of sphere images that agree, triangulated.

    ``keys`` are the (view index, sphere image index) it uses; two candidates
    sharing a key cannot both be real.
    """

    centre_world_mm: np.ndarray
    diameter_mm: float
    views: dict[str, SphereImage]
    keys: frozenset[tuple[int, int]]


def candidates_from_views(rig: Rig, per_view: Sequence[ImageResult], *, epipolar_tol_px: float = 3.0,
                          size_tol: float = 0.05) -> list[Candidate]:
    """Every pair of sphere images, from every pair of views, that could be one sphere.

    Unlike `probe.stereo.match_views`, nothing is decided here: ambiguous pairs
    all become candidates, and the probe's layout chooses among them.
    """
    out = []
    cams = rig.cameras[: len(per_view)]
    for a, b in itertools.combinations(range(len(per_view)), 2):
        va, vb = per_view[a].spheres, per_view[b].spheres
        for i, si in enumerate(va):
            for j, sj in enumerate(vb):
                pair = (cams[a], cams[b])
                result = match_views(pair, [[si.centre_px], [sj.centre_px]],
                                     [[si.radius_px(pair[0])], [sj.radius_px(pair[1])]],
                                     epipolar_tol_px=epipolar_tol_px, epipolar_tol_fraction=0.0, size_tol=size_tol)
                if not result.matches:
                    continue
                tri = triangulate(pair, [si.centre_px, sj.centre_px], [si.fit.cov_centre_px2, sj.fit.cov_centre_px2])
                dia = float(np.mean([2 * np.linalg.norm(tri.centre_world_mm - c.centre_world_mm) * np.sin(s.fit.half_angle_rad)
                                     for c, s in zip(pair, (si, sj))]))
                out.append(Candidate(tri.centre_world_mm, dia, {cams[a].name: si, cams[b].name: sj},
                                     frozenset({(a, i), (b, j)})))
    return out


def assign_spheres(candidates: Sequence[Candidate], probe: ProbeGeometry,
                options: PoseOptions) -> list[tuple[float, dict[int, int]]]:
    """Consistent assignments {candidate index: probe index} with their RMS, from triplet seeds.

    An interpretation tree over triplets: two candidates must be as far apart as
    two probe spheres, a third as far from both as a third sphere; the triplet's
    pose then collects every other candidate lying on a probe sphere, never two
    candidates that share a sphere image.
    """
    model = probe.sphere_centres_probe_mm
    centres = np.array([c.centre_world_mm for c in candidates])
    diameters = np.array([c.diameter_mm for c in candidates])
    n_loc, n_mod = len(centres), len(model)
    d_loc = np.linalg.norm(centres[:, None] - centres[None], axis=2)
    d_mod = np.linalg.norm(model[:, None] - model[None], axis=2)
    size_ok = np.ones((n_loc, n_mod), dtype=bool)
    known = np.isfinite(diameters)
    size_ok[known] = np.abs(diameters[known, None] - probe.sphere_diameters_mm[None]) <= options.diameter_tol_mm
    tol = options.distance_tol_mm
    found: dict[tuple, tuple[float, dict[int, int]]] = {}

    def disjoint(*idx):
        keys = [candidates[k].keys for k in idx]
        return all(not (keys[x] & keys[y]) for x, y in itertools.combinations(range(len(keys)), 2))

    for a, b in itertools.combinations(range(n_loc), 2):
        if not disjoint(a, b):
            continue
        pairs = np.argwhere(np.abs(d_mod - d_loc[a, b]) <= tol)
        for p, q in pairs:
            if p == q or not (size_ok[a, p] and size_ok[b, q]):
                continue
            for c in range(n_loc):
                if c in (a, b) or not disjoint(a, b, c):
                    continue
                for r in range(n_mod):
                    if r in (p, q) or not size_ok[c, r]:
                        continue
                    if abs(d_loc[a, c] - d_mod[p, r]) > tol or abs(d_loc[b, c] - d_mod[q, r]) > tol:
                        continue
                    pose = fit_rigid(model[[p, q, r]], centres[[a, b, c]])
                    predicted = _apply(pose, model)
                    dist = np.linalg.norm(predicted[None] - centres[:, None], axis=2)
                    assign: dict[int, int] = {}
                    used_keys: set = set()
                    for k, j in sorted(np.argwhere((dist <= tol) & size_ok).tolist(), key=lambda kj: dist[kj[0], kj[1]]):
                        if k in assign or j in assign.values() or candidates[k].keys & used_keys:
                            continue
                        assign[k] = j
                        used_keys |= candidates[k].keys
                    key = tuple(sorted(assign.items()))
                    if len(assign) < 3 or key in found:
                        continue
                    loc = np.array(list(assign.keys()))
                    mod = np.array(list(assign.values()))
                    fit = fit_rigid(model[mod], centres[loc])
                    rms = float(np.sqrt(np.mean(np.sum((_apply(fit, model[mod]) - centres[loc]) ** 2, axis=1))))
                    found[key] = (rms, assign)
    return sorted(found.values(), key=lambda h: (-len(h[1]), h[0]))


def _refine(rig: Rig, views: Sequence[dict[str, SphereImage]], model_index: Sequence[int],
            probe: ProbeGeometry, world_from_probe: np.ndarray,
            iterations: int = 15) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of least rim residual over all spheres and views; returns pose, 6x6 covariance, rim RMS px.

    The covariance is over (rotation vector, translation), left perturbation, rad and mm.
    """
    terms = []
    for sphere_views, j in zip(views, model_index):
        for name, view in sphere_views.items():
            cam = rig.camera(name)
            rays = view.rays_cam[view.fit.inliers] @ cam.rotation
            terms.append((j, rays, cam.centre_world_mm, cam.focal_px))
    model = probe.sphere_centres_probe_mm
    radii = 0.5 * probe.sphere_diameters_mm
    pose = world_from_probe.copy()

    def evaluate(p):
        res, jac = [], []
        for j, rays, origin, f in terms:
            arm = p[:3, :3] @ model[j]
            r, d_c, _ = rim_residuals(rays, origin, f, arm + p[:3, 3], radii[j])
            # Left perturbation: C' = exp([w]) R p + t + dt, so dC/dw = -[R p]x, dC/dt = I.
            res.append(r)
            jac.append(np.column_stack([d_c @ -_skew(arm), d_c]))
        return np.concatenate(res), np.concatenate(jac)

    for _ in range(iterations):
        r, jac = evaluate(pose)
        delta = np.linalg.lstsq(jac, -r, rcond=None)[0]
        pose = pose.copy()
        pose[:3, :3] = _rodrigues(delta[:3]) @ pose[:3, :3]
        pose[:3, 3] += delta[3:]
        if np.max(np.abs(delta)) < 1e-13:
            break
    r, jac = evaluate(pose)
    dof = max(len(r) - 6, 1)
    cov = np.linalg.inv(jac.T @ jac) * float(r @ r) / dof
    return pose, cov, float(np.sqrt(np.mean(r**2)))


def _tip_covariance(world_from_probe: np.ndarray, cov_pose: np.ndarray, tip_probe_mm: np.ndarray) -> np.ndarray:
    arm = world_from_probe[:3, :3] @ tip_probe_mm
    jac = np.column_stack([-_skew(arm), np.eye(3)])
    return jac @ cov_pose @ jac.T


def solve_probe_pose(rig: Rig, candidates: Sequence[Candidate], probe: ProbeGeometry, *,
                     options: PoseOptions = PoseOptions()) -> ProbePose:
    """Assign candidate spheres to the probe, solve its pose, refine it on the rims and give the tip.

    Parameters
    ----------
    rig : Rig
        The cameras (for the rim refinement).
    candidates : sequence of Candidate
        Possible spheres of one frame (`candidates_from_views`), world frame.
    probe : ProbeGeometry
        The probe's sphere layout and tip, probe frame.
    options : PoseOptions
        Tolerances and gates.
    """
    if len(candidates) < options.min_spheres:
        return ProbePose("too few spheres", f"{len(candidates)} spheres located, {options.min_spheres} needed")
    hyps = assign_spheres(candidates, probe, options)
    if not hyps or len(hyps[0][1]) < options.min_spheres:
        return ProbePose("too few spheres", f"no {options.min_spheres} located spheres match the probe's layout")
    rms, assign = hyps[0]
    for other_rms, other in hyps[1:]:
        if len(other) == len(assign) and other != assign and other_rms < 3 * rms + options.distance_tol_mm / 4:
            return ProbePose("ambiguous", f"two assignments of {len(assign)} spheres fit the probe "
                                          f"(RMS {rms:.3f} and {other_rms:.3f} mm)")
    loc = list(assign.keys())
    mod = np.array([assign[i] for i in loc])
    model = probe.sphere_centres_probe_mm
    radii = 0.5 * probe.sphere_diameters_mm
    # Each used sphere's own centre: its rims in all its views, with the probe file's diameter.
    located = []
    for i, j in zip(loc, mod):
        views = candidates[i].views
        cams = [rig.camera(name) for name in views]
        rays = [v.rays_cam[v.fit.inliers] @ cam.rotation for v, cam in zip(views.values(), cams)]
        located.append(fit_sphere_to_rims(cams, rays, centre_world_mm=candidates[i].centre_world_mm,
                                          radius_mm=radii[j], fit_radius=False))
    measured = np.array([r.centre_world_mm for r in located])
    weights = np.array([1.0 / np.trace(r.cov_centre_world_mm2) for r in located])
    pose = fit_rigid(model[mod], measured, weights if np.all(np.isfinite(weights) & (weights > 0)) else None)
    cov_pose, rim_rms = None, float("nan")
    if options.refine:
        pose, cov_pose, rim_rms = _refine(rig, [candidates[i].views for i in loc], mod, probe, pose)
    resid = np.linalg.norm(_apply(pose, model[mod]) - measured, axis=1)
    rms = float(np.sqrt(np.mean(resid**2)))
    used = tuple(sorted((SphereUse(int(j), c, float(r)) for j, c, r in zip(mod, measured, resid)),
                        key=lambda u: u.index))
    tip = _apply(pose, probe.tip_probe_mm[None])[0]
    cov_tip = _tip_covariance(pose, cov_pose, probe.tip_probe_mm) if cov_pose is not None else np.full((3, 3), np.nan)
    if rms > options.max_rms_mm:
        return ProbePose("residual over limit", f"fit residual {rms:.4f} mm > {options.max_rms_mm} mm",
                         spheres=used, rms_mm=rms, rim_rms_px=rim_rms)
    return ProbePose("ok", "", world_from_probe=pose, cov_pose=cov_pose, tip_world_mm=tip,
                     cov_tip_world_mm2=cov_tip, spheres=used, rms_mm=rms, rim_rms_px=rim_rms)


def track_frame(rig: Rig, images: Sequence[np.ndarray], probe: ProbeGeometry, *,
                options: PoseOptions = PoseOptions(), min_radius_px: float = 8.0,
                rng: np.random.Generator | None = None) -> tuple[ProbePose, tuple[ImageResult, ...]]:
    """The per-frame stage: locate spheres in every view, then the probe's pose and tip."""
    if len(images) < 2 or len(images) > len(rig):
        raise ValueError(f"tracking needs one image per camera of a rig of 2 or more; got {len(images)} "
                         f"images for {len(rig)} cameras")
    per_view = tuple(locate_in_image(cam, img, method="best", min_radius_px=min_radius_px, rng=rng)
                     for cam, img in zip(rig.cameras, images))
    return solve_probe_pose(rig, candidates_from_views(rig, per_view), probe, options=options), per_view
