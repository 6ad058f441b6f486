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
from concurrent.futures import Executor
from dataclasses import dataclass, field
from typing import Literal, Sequence

import numpy as np

from calibration.camera import Camera
from calibration.probe_file import ProbeGeometry
from calibration.rig import Rig
from probe.detect import Workspace
from probe.locate import ImageResult, SphereImage, locate_in_image
from probe.stereo import pair_agreement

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
    """One probe sphere used in a frame: its index in the probe file, its located centre and the
    sphere images (by camera name) it came from."""

    index: int
    centre_world_mm: np.ndarray
    residual_mm: float
    views: dict[str, SphereImage] = field(default_factory=dict)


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


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) of a rotation vector (3,), rad (Rodrigues; first order near zero)."""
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


def sphere_pair(cam_a: Camera, cam_b: Camera, si: SphereImage, sj: SphereImage, *, epipolar_tol_px: float = 3.0,
                size_tol: float = 0.05) -> tuple[np.ndarray, float] | None:
    """Whether sphere images in two views can be one sphere: its centre (the midpoint of the two
    centre rays) and diameter, mm, or None. The test of `candidates_from_views`."""
    ray_a, ray_b = si.fit.axis_cam @ cam_a.rotation, sj.fit.axis_cam @ cam_b.rotation
    agree = pair_agreement(cam_a, cam_b, ray_a, ray_b, si.centre_px, sj.centre_px, si.radius_px(cam_a),
                           sj.radius_px(cam_b), tol_a_px=epipolar_tol_px, tol_b_px=epipolar_tol_px,
                           size_tol=size_tol)
    if agree is None:
        return None
    centre = agree[0]
    dia = 0.5 * sum(2 * np.linalg.norm(centre - c.centre_world_mm) * np.sin(v.fit.half_angle_rad)
                    for c, v in ((cam_a, si), (cam_b, sj)))
    return centre, float(dia)


def candidates_from_views(rig: Rig, per_view: Sequence[ImageResult], *, epipolar_tol_px: float = 3.0,
                          size_tol: float = 0.05) -> list[Candidate]:
    """Every pair of sphere images, from every pair of views, that could be one sphere.

    Unlike `probe.stereo.match_views`, nothing is decided here: ambiguous pairs
    all become candidates, and the probe's layout chooses among them. A
    candidate's centre is the midpoint of its two centre rays (a start for the
    rim fit of `pose_from_assignment`).
    """
    out = []
    cams = rig.cameras[: len(per_view)]
    for a, b in itertools.combinations(range(len(per_view)), 2):
        va, vb = per_view[a].spheres, per_view[b].spheres
        for i, si in enumerate(va):
            for j, sj in enumerate(vb):
                pair = sphere_pair(cams[a], cams[b], si, sj, epipolar_tol_px=epipolar_tol_px, size_tol=size_tol)
                if pair is None:
                    continue
                out.append(Candidate(pair[0], pair[1], {cams[a].name: si, cams[b].name: sj},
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


@dataclass(frozen=True, eq=False)
class _RimRays:
    """The rim rays of several spheres in all their views, concatenated sphere by sphere.

    ``rays_world`` (N, 3) unit; each ray belongs to one term (a sphere in a view): ``term`` (N,)
    its index, ``term_origin_world_mm`` (T, 3) the camera centre, ``term_focal_px`` (T,),
    ``term_sphere`` (T,) the sphere's index (0..S-1). ``sphere`` (N,) is each ray's sphere and
    ``starts`` (S,) where each sphere's rays begin.
    """

    rays_world: np.ndarray
    term: np.ndarray
    term_origin_world_mm: np.ndarray
    term_focal_px: np.ndarray
    term_sphere: np.ndarray
    sphere: np.ndarray
    starts: np.ndarray

    @classmethod
    def of(cls, rig: Rig, views: Sequence[dict[str, SphereImage]]) -> "_RimRays":
        rays, origins, focals, spheres, counts = [], [], [], [], []
        for s, sphere_views in enumerate(views):
            for name, view in sphere_views.items():
                cam = rig.camera(name)
                rays.append(view.rays_cam[view.fit.inliers] @ cam.rotation)
                origins.append(cam.centre_world_mm)
                focals.append(cam.focal_px)
                spheres.append(s)
                counts.append(len(rays[-1]))
        term = np.repeat(np.arange(len(counts)), counts)
        term_sphere = np.array(spheres)
        sphere = term_sphere[term]
        return cls(np.concatenate(rays), term, np.array(origins), np.array(focals), term_sphere, sphere,
                   np.searchsorted(sphere, np.arange(len(views))))

    def residuals(self, centres_world_mm: np.ndarray, radii_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`probe.stereo.rim_residuals` of every ray (N,) px and d residual / d centre (N, 3) px/mm,
        for sphere centres (S, 3) and radii (S,)."""
        # What depends on the sphere and camera only, once per term.
        v = centres_world_mm[self.term_sphere] - self.term_origin_world_mm
        length = np.sqrt(np.einsum("ij,ij->i", v, v))
        ratio = radii_mm[self.term_sphere] / length
        theta = np.arcsin(ratio)
        # d theta/dC = -R / (L^2 cos theta) a, folded with the focal length.
        k_theta = self.term_focal_px * ratio / (length * np.sqrt(1.0 - ratio * ratio))
        a = (v / length[:, None])[self.term]
        focal = self.term_focal_px[self.term]
        cos = np.einsum("ij,ij->i", self.rays_world, a)
        across = self.rays_world - cos[:, None] * a
        sin = np.sqrt(np.einsum("ij,ij->i", across, across))
        resid = focal * (np.arctan2(sin, cos) - theta[self.term])
        # d angle/dC = -(u - cos a) / (L sin).
        d_angle = across * (-focal / (length[self.term] * np.maximum(sin, 1e-12)))[:, None]
        return resid, d_angle + a * k_theta[self.term][:, None]


def _sphere_centres(rim: _RimRays, seeds_world_mm: np.ndarray, radii_mm: np.ndarray,
                    iterations: int = 30) -> tuple[np.ndarray, np.ndarray]:
    """Each sphere's centre fitted to its own rim rays with a known radius (Gauss-Newton, all spheres at
    once, as `probe.stereo.fit_sphere_to_rims` one at a time); returns centres (S, 3) and their
    covariances (S, 3, 3), mm."""
    centres = np.array(seeds_world_mm, dtype=np.float64)
    for _ in range(iterations):
        r, jac = rim.residuals(centres, radii_mm)
        jtj = np.add.reduceat(np.einsum("ni,nj->nij", jac, jac), rim.starts, axis=0)
        jtr = np.add.reduceat(jac * r[:, None], rim.starts, axis=0)
        delta = -np.linalg.solve(jtj, jtr[:, :, None])[:, :, 0]
        centres += delta
        if np.max(np.abs(delta)) < 1e-13 * (1 + np.max(np.abs(centres))):
            break
    # The covariance from the last step's system: the step was below rounding.
    counts = np.diff(np.append(rim.starts, len(r)))
    variance = np.add.reduceat(r * r, rim.starts) / np.maximum(counts - 3, 1)
    return centres, np.linalg.inv(jtj) * variance[:, None, None]


def _refine(rim: _RimRays, model_index: np.ndarray, probe: ProbeGeometry, world_from_probe: np.ndarray,
            iterations: int = 15) -> tuple[np.ndarray, np.ndarray, float]:
    """Pose of least rim residual over all spheres and views; returns pose, 6x6 covariance, rim RMS px.

    The covariance is over (rotation vector, translation), left perturbation, rad and mm.
    """
    model = probe.sphere_centres_probe_mm[model_index]
    radii = 0.5 * probe.sphere_diameters_mm[model_index]
    pose = world_from_probe.copy()

    def evaluate(p):
        arms = model @ p[:3, :3].T
        r, d_c = rim.residuals(arms + p[:3, 3], radii)
        # Left perturbation: C' = exp([w]) R p + t + dt, so dC/dw = -[R p]x, dC/dt = I.
        return r, np.hstack([np.cross(arms[rim.sphere], d_c), d_c])

    for _ in range(iterations):
        r, jac = evaluate(pose)
        jtj = jac.T @ jac
        delta = -np.linalg.solve(jtj, r @ jac)
        pose = pose.copy()
        pose[:3, :3] = rotation_from_vector(delta[:3]) @ pose[:3, :3]
        pose[:3, 3] += delta[3:]
        if np.max(np.abs(delta)) < 1e-13:
            break
    # The covariance and RMS from the last step's system: the step was below rounding.
    dof = max(len(r) - 6, 1)
    cov = np.linalg.inv(jtj) * float(r @ r) / dof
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
    return pose_from_assignment(rig, [candidates[i] for i in assign], [assign[i] for i in assign], probe,
                                options=options)


def pose_from_assignment(rig: Rig, candidates: Sequence[Candidate], model_index: Sequence[int],
                         probe: ProbeGeometry, *, options: PoseOptions = PoseOptions()) -> ProbePose:
    """The pose and tip from candidates already assigned to probe spheres (``model_index[k]`` is the
    probe sphere of ``candidates[k]``): each sphere's centre from its rims, the weighted rigid fit of
    those, then the refinement on all rims at once. The tracker (`probe.track`) ends here too.
    """
    mod = np.asarray(model_index, dtype=int)
    model = probe.sphere_centres_probe_mm
    radii = 0.5 * probe.sphere_diameters_mm
    rim = _RimRays.of(rig, [c.views for c in candidates])
    # Each used sphere's own centre: its rims in all its views, with the probe file's diameter.
    measured, covs = _sphere_centres(rim, np.array([c.centre_world_mm for c in candidates]), radii[mod])
    weights = 1.0 / np.trace(covs, axis1=1, axis2=2)
    pose = fit_rigid(model[mod], measured, weights if np.all(np.isfinite(weights) & (weights > 0)) else None)
    cov_pose, rim_rms = None, float("nan")
    if options.refine:
        pose, cov_pose, rim_rms = _refine(rim, mod, probe, pose)
    resid = np.linalg.norm(_apply(pose, model[mod]) - measured, axis=1)
    rms = float(np.sqrt(np.mean(resid**2)))
    used = tuple(sorted((SphereUse(int(j), c, float(r), dict(cand.views))
                         for j, c, r, cand in zip(mod, measured, resid, candidates)), key=lambda u: u.index))
    tip = _apply(pose, probe.tip_probe_mm[None])[0]
    cov_tip = _tip_covariance(pose, cov_pose, probe.tip_probe_mm) if cov_pose is not None else np.full((3, 3), np.nan)
    if rms > options.max_rms_mm:
        return ProbePose("residual over limit", f"fit residual {rms:.4f} mm > {options.max_rms_mm} mm",
                         spheres=used, rms_mm=rms, rim_rms_px=rim_rms)
    return ProbePose("ok", "", world_from_probe=pose, cov_pose=cov_pose, tip_world_mm=tip,
                     cov_tip_world_mm2=cov_tip, spheres=used, rms_mm=rms, rim_rms_px=rim_rms)


def track_frame(rig: Rig, images: Sequence[np.ndarray], probe: ProbeGeometry, *,
                options: PoseOptions = PoseOptions(), min_radius_px: float = 8.0,
                rng: np.random.Generator | None = None, pool: Executor | None = None,
                workspaces: Sequence[Workspace] | None = None) -> tuple[ProbePose, tuple[ImageResult, ...]]:
    """The per-frame stage: locate spheres in every view, then the probe's pose and tip.

    With a ``pool`` the views are located in parallel (OpenCV and most of numpy release the GIL);
    ``workspaces`` (one per camera) hold buffers reused from frame to frame. A shared ``rng`` is
    drawn from in view order, so it runs the views one after the other.
    """
    if len(images) < 2 or len(images) > len(rig):
        raise ValueError(f"tracking needs one image per camera of a rig of 2 or more; got {len(images)} "
                         f"images for {len(rig)} cameras")
    spaces = list(workspaces) if workspaces is not None else [None] * len(images)

    def locate(k: int) -> ImageResult:
        return locate_in_image(rig.cameras[k], images[k], method="best", min_radius_px=min_radius_px, rng=rng,
                               workspace=spaces[k])

    if pool is not None and rng is None:
        per_view = tuple(pool.map(locate, range(len(images))))
    else:
        per_view = tuple(locate(k) for k in range(len(images)))
    return solve_probe_pose(rig, candidates_from_views(rig, per_view), probe, options=options), per_view
