"""The per-frame probe stage, probe geometry calibration and tip calibration from tracked frames.

Ground truth comes from rendered frames of a probe in known poses on the small
rig of conftest (1200 x 900 cameras). Bounds on rendered cases are tied to the
uncertainty the tracker itself reports.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.probe_file import ProbeGeometry, load_probe, write_probe
from calibration.probe_geometry import ProbeCalibrationError, SphereObservations, calibrate_layout
from calibration.rig import write_rig
from conftest import REPO, make_rig
from measure.cli import main
from measure.simulate import facing_pose, pivot_poses, probe_spheres, random_poses, write_sequence
from probe.pose import PoseOptions, fit_rigid, track_frame
from probe.render import RenderSettings, Sphere, render_rig

PROBE = load_probe(REPO / "configs" / "probe.toml")
RIG = make_rig()
EXACT_MM = 1e-9
# Tip errors may reach this many of the tracker's own 1-sigma (3-D) without the test failing.
SIGMAS = 5.0


def _pose(z=380.0, tilt=20.0, azimuth=40.0, spin=10.0, x=10.0, y=-5.0) -> np.ndarray:
    return facing_pose(np.array([x, y, z]), np.radians(tilt), np.radians(azimuth), np.radians(spin))


def _render(pose, *, extra=(), drop=(), seed=0, settings=RenderSettings(noise_dn=1.5)):
    spheres = [s for k, s in enumerate(probe_spheres(PROBE, pose)) if k not in drop] + list(extra)
    return [r.image for r in render_rig(RIG, spheres, settings=settings, rng=np.random.default_rng(seed))]


def _tip(pose):
    return pose[:3, :3] @ PROBE.tip_probe_mm + pose[:3, 3]


def _sigma_3d(result) -> float:
    return float(np.sqrt(np.trace(result.cov_tip_world_mm2)))


# ----------------------------------------------------------------------------- rigid fit
def test_fit_rigid_is_exact():
    rng = np.random.default_rng(1)
    pose = _pose()
    model = rng.normal(size=(6, 3)) * 30
    measured = model @ pose[:3, :3].T + pose[:3, 3]
    assert np.abs(fit_rigid(model, measured) - pose).max() < EXACT_MM
    weights = rng.uniform(0.5, 2.0, 6)
    assert np.abs(fit_rigid(model, measured, weights) - pose).max() < EXACT_MM


def test_fit_rigid_never_reflects():
    model = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
    mirrored = model * [1, 1, -1]
    assert np.linalg.det(fit_rigid(model, mirrored)[:3, :3]) > 0


@pytest.mark.parametrize("shape", [(2, 3), (4, 2)])
def test_fit_rigid_bad_shapes(shape):
    with pytest.raises(ValueError, match="shape|N>=3"):
        fit_rigid(np.zeros(shape), np.zeros(shape))


# ------------------------------------------------------------------------ per-frame stage
@pytest.fixture(scope="module")
def frame():
    pose = _pose()
    return pose, _render(pose)


def test_tip_on_a_rendered_frame(frame):
    pose, images = frame
    result, per_view = track_frame(RIG, images, PROBE)
    assert result.status == "ok" and result
    assert [s.index for s in result.spheres] == [0, 1, 2, 3, 4]
    err = np.linalg.norm(result.tip_world_mm - _tip(pose))
    assert err < SIGMAS * _sigma_3d(result)
    assert err < 0.05
    assert np.abs(result.world_from_probe[3] - [0, 0, 0, 1]).max() == 0
    assert result.rms_mm < 0.02


def test_one_sphere_hidden_still_gives_the_tip(frame):
    pose, _ = frame
    result, _ = track_frame(RIG, _render(pose, drop=(2,)), PROBE)
    assert result.status == "ok"
    assert [s.index for s in result.spheres] == [0, 1, 3, 4]
    assert np.linalg.norm(result.tip_world_mm - _tip(pose)) < SIGMAS * _sigma_3d(result)


def test_a_stray_reflection_is_left_out(frame):
    pose, images = frame
    clean, _ = track_frame(RIG, images, PROBE)
    stray = Sphere(pose[:3, 3] + np.array([-70.0, 45.0, -30.0]), 5.0)
    result, per_view = track_frame(RIG, _render(pose, extra=(stray,)), PROBE)
    assert sum(len(v.spheres) for v in per_view) == 12          # the stray is located in both views...
    assert [s.index for s in result.spheres] == [0, 1, 2, 3, 4]  # ...and left out of the probe
    assert np.linalg.norm(result.tip_world_mm - clean.tip_world_mm) < 1e-6


def test_two_spheres_are_too_few(frame):
    pose, _ = frame
    result, _ = track_frame(RIG, _render(pose, drop=(0, 1, 2)), PROBE)
    assert result.status == "too few spheres" and not result
    assert result.tip_world_mm is None and result.reason


def test_residual_gate(frame):
    _, images = frame
    result, _ = track_frame(RIG, images, PROBE, options=PoseOptions(max_rms_mm=1e-7))
    assert result.status == "residual over limit"
    assert result.tip_world_mm is None and "residual" in result.reason


def test_a_symmetric_layout_is_ambiguous():
    # Three equal spheres on an equilateral triangle: every rotation of the labels fits.
    side = 40.0
    tri = np.array([[0, 0, 0], [side, 0, 0], [side / 2, side * np.sqrt(3) / 2, 0]])
    probe = ProbeGeometry("sym", tri, np.full(3, 12.0), np.array([20.0, 10.0, -100.0]), 2.0)
    pose = _pose(tilt=10)
    spheres = probe_spheres(probe, pose)
    images = [r.image for r in render_rig(RIG, spheres, settings=RenderSettings(noise_dn=1.0),
                                          rng=np.random.default_rng(3))]
    result, _ = track_frame(RIG, images, probe)
    assert result.status == "ambiguous"
    assert result.tip_world_mm is None


def test_tracking_needs_two_views(frame):
    _, images = frame
    with pytest.raises(ValueError, match="2 or more"):
        track_frame(RIG, images[:1], PROBE)


def test_tip_covariance_matches_the_scatter():
    """Over noise seeds the tip scatters as the reported covariance says (within a factor)."""
    pose = _pose(z=350, tilt=15)
    tips, sigmas = [], []
    for seed in range(8):
        result, _ = track_frame(RIG, _render(pose, seed=100 + seed, settings=RenderSettings(noise_dn=3.0)), PROBE)
        assert result
        tips.append(result.tip_world_mm)
        sigmas.append(_sigma_3d(result))
    tips = np.array(tips)
    scatter = np.sqrt(np.sum(np.var(tips, axis=0, ddof=1)))
    assert 0.3 < scatter / np.mean(sigmas) < 3.0


# ------------------------------------------------------------------------------ CLI track
@pytest.fixture(scope="module")
def files(tmp_path_factory):
    root = tmp_path_factory.mktemp("track")
    rig_path = root / "rig.toml"
    write_rig(rig_path, RIG)
    rng = np.random.default_rng(5)
    poses = random_poses(3, RIG, PROBE, rng=rng, distance_mm=(320, 420), max_tilt_deg=30)
    write_sequence(root / "seq", RIG, PROBE, poses, rng=rng)
    return root, rig_path, poses


def test_track_one_frame_json(files, capsys):
    root, rig_path, poses = files
    images = [str(root / "seq" / cam.name / "00000.png") for cam in RIG]
    assert main(["track", str(rig_path), str(REPO / "configs" / "probe.toml"), *images, "--json"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    obj = json.loads(out[0])
    assert set(obj) >= {"status", "tip_mm", "tip_cov_mm2", "world_from_probe", "spheres", "rms_mm"}
    assert obj["status"] == "ok"
    assert np.array(obj["world_from_probe"]).shape == (4, 4)
    assert np.array(obj["tip_cov_mm2"]).shape == (3, 3)
    assert {s["index"] for s in obj["spheres"]} == {0, 1, 2, 3, 4}
    assert np.linalg.norm(np.array(obj["tip_mm"]) - _tip(poses[0])) < 0.05


def test_track_sequence_prints_a_line_per_frame(files, capsys):
    root, rig_path, poses = files
    assert main(["track", str(rig_path), str(REPO / "configs" / "probe.toml"), "--sequence",
                 str(root / "seq"), "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()]
    assert [x["frame"] for x in lines] == [0, 1, 2]
    truth = json.loads((root / "seq" / "truth.json").read_text())["tip_world_mm"]
    for line, tip in zip(lines, truth):
        assert line["status"] == "ok"
        assert np.linalg.norm(np.subtract(line["tip_mm"], tip)) < 0.05


@pytest.mark.parametrize("case", ["one image", "no such sequence", "mismatched counts"])
def test_track_bad_input_is_one_line(files, capsys, case):
    root, rig_path, _ = files
    probe = str(REPO / "configs" / "probe.toml")
    if case == "one image":
        argv = ["track", str(rig_path), probe, str(root / "seq" / "left" / "00000.png")]
    elif case == "no such sequence":
        argv = ["track", str(rig_path), probe, "--sequence", str(root / "nothing")]
    else:
        bad = root / "bad"
        for cam, n in zip(RIG, (2, 1)):
            (bad / cam.name).mkdir(parents=True, exist_ok=True)
            for k in range(n):
                (bad / cam.name / f"{k:05d}.png").write_bytes((root / "seq" / cam.name / f"{k:05d}.png").read_bytes())
        argv = ["track", str(rig_path), probe, "--sequence", str(bad)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("spherecmm: error:")


# ----------------------------------------------------------------- probe geometry calibration
def _perturbed_probe(rng) -> ProbeGeometry:
    return ProbeGeometry(PROBE.name, PROBE.sphere_centres_probe_mm + rng.normal(scale=0.3, size=(5, 3)),
                         PROBE.sphere_diameters_mm + rng.normal(scale=0.02, size=5),
                         PROBE.tip_probe_mm + np.array([0.2, -0.3, 0.4]), PROBE.tip_diameter_mm)


@pytest.fixture(scope="module")
def calibration_sequences(tmp_path_factory):
    root = tmp_path_factory.mktemp("probecal")
    rng = np.random.default_rng(21)
    true = _perturbed_probe(rng)
    write_probe(root / "true.toml", true)
    rig_path = root / "rig.toml"
    write_rig(rig_path, RIG)
    write_sequence(root / "poses", RIG, true, random_poses(10, RIG, true, rng=rng, distance_mm=(320, 420)),
                   rng=rng, settings=RenderSettings(noise_dn=1.0))
    write_sequence(root / "pivot", RIG, true, pivot_poses(12, true, np.array([40.0, 0.0, 480.0]), rng=rng),
                   rng=rng, settings=RenderSettings(noise_dn=1.0))
    return root, rig_path, true


def test_probe_layout_from_tracked_frames(calibration_sequences, capsys):
    root, rig_path, true = calibration_sequences
    out = root / "calibrated.toml"
    assert main(["calibrate", "probe", "--rig", str(rig_path), "--probe", str(REPO / "configs" / "probe.toml"),
                 "--sequence", str(root / "poses"), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    found = load_probe(out)
    # The layout is defined up to a rigid motion (the gauge is the nominal frame).
    align = fit_rigid(found.sphere_centres_probe_mm, true.sphere_centres_probe_mm)
    moved = found.sphere_centres_probe_mm @ align[:3, :3].T + align[:3, 3]
    err = np.linalg.norm(moved - true.sphere_centres_probe_mm, axis=1)
    assert err.max() < 0.01
    assert np.abs(found.sphere_diameters_mm - true.sphere_diameters_mm).max() < 0.01
    assert found.sphere_uncertainty_mm is not None and np.all(found.sphere_uncertainty_mm < 0.01)
    assert report["frames_used"] == 10
    # The nominal was 0.3 mm off per axis; the calibration moved the spheres by about that.
    assert np.all(np.array(report["change_from_nominal_mm"]) > 0.05)


def test_probe_calibration_refuses_too_few_frames():
    obs = SphereObservations(np.full((3, 5, 3), np.nan), np.full((3, 5), np.nan), 0)
    with pytest.raises(ProbeCalibrationError, match="frames"):
        calibrate_layout(obs, PROBE)


def test_probe_calibration_refuses_a_sphere_never_seen():
    rng = np.random.default_rng(2)
    poses = random_poses(6, RIG, PROBE, rng=rng)
    centres = np.array([PROBE.sphere_centres_probe_mm @ p[:3, :3].T + p[:3, 3] for p in poses])
    centres[:, 4] = np.nan
    obs = SphereObservations(centres, np.full((6, 5), 12.0), 0)
    with pytest.raises(ProbeCalibrationError, match="sphere 4"):
        calibrate_layout(obs, PROBE)


def test_probe_calibration_is_exact_on_exact_observations():
    rng = np.random.default_rng(4)
    true = _perturbed_probe(rng)
    poses = random_poses(8, RIG, true, rng=rng)
    centres = np.array([true.sphere_centres_probe_mm @ p[:3, :3].T + p[:3, 3] for p in poses])
    centres[0, 1] = np.nan  # a sphere missing in one frame is fine
    obs = SphereObservations(centres, np.tile(true.sphere_diameters_mm, (8, 1)), 0)
    result = calibrate_layout(obs, PROBE)
    align = fit_rigid(result.sphere_centres_probe_mm, true.sphere_centres_probe_mm)
    moved = result.sphere_centres_probe_mm @ align[:3, :3].T + align[:3, 3]
    assert np.abs(moved - true.sphere_centres_probe_mm).max() < 1e-8
    assert result.rms_mm < 1e-8


# -------------------------------------------------------------------- tip from tracked frames
def test_tip_calibration_from_tracked_frames(calibration_sequences, capsys):
    root, rig_path, true = calibration_sequences
    assert main(["calibrate", "tip", "--sequence", str(root / "pivot"), "--rig", str(rig_path),
                 "--probe", str(root / "true.toml"), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert np.linalg.norm(np.array(report["tip_probe_mm"]) - true.tip_probe_mm) < 0.05
    assert np.linalg.norm(np.array(report["pivot_world_mm"]) - [40.0, 0.0, 480.0]) < 0.05
    assert report["poses_used"] + report["poses_dropped"] == 12


def test_tip_calibration_from_frames_needs_rig_and_probe(calibration_sequences, capsys):
    root, _, _ = calibration_sequences
    assert main(["calibrate", "tip", "--sequence", str(root / "pivot")]) == 2
    assert "--rig" in capsys.readouterr().err
