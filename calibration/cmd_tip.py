"""``spherecmm calibrate tip``: pivot calibration of the stylus tip from recorded poses.

Examples
--------
::

    spherecmm calibrate tip --poses ../shared/data/pivot-scikit-surgerycore/PivotCalibration
    spherecmm calibrate tip --poses sweep.csv --method algebraic --json
    spherecmm calibrate tip --poses sweep/ --probe configs/probe.toml --write
"""

from __future__ import annotations

import json
import logging
import math
import sys
from pathlib import Path

import numpy as np

from calibration.poses import PoseSet, read_poses
from calibration.probe_file import load_probe, write_tip
from calibration.tip import DEFAULT_THRESHOLD_MM, METHODS, PivotError, TipCalibration, calibrate_tip
from measure.argtypes import number
from measure.errors import UserError

log = logging.getLogger(__name__)

WORST_SHOWN = 5


def register(subparsers) -> None:
    """Add ``tip`` to the ``spherecmm calibrate`` sub-commands."""
    p = subparsers.add_parser(
        "tip",
        help="pivot calibration: the stylus tip in the probe frame",
        description="Pivot calibration: find the stylus tip centre in the probe frame (and the pivot "
                    "point in the world frame) from probe poses recorded while turning the probe "
                    "about its tip.",
    )
    # The source of poses. Frame-based calibration (tracked camera frames) will add a
    # mutually exclusive option here that yields the same (N, 4, 4) world_from_probe stack.
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--poses", type=Path, metavar="PATH",
                        help="a folder of 4x4 text files (world_from_probe, mm; sorted by name), "
                             "one such file, or a CSV of 16 numbers a row (row-major 4x4)")
    source.add_argument("--sequence", type=Path, metavar="DIR",
                        help="tracked frames: a recorded sequence (one folder per camera); needs --rig and --probe")
    p.add_argument("--rig", type=Path, metavar="RIG.toml", help="rig file, for --sequence")
    p.add_argument("--method", choices=METHODS, default="robust",
                   help="robust: RANSAC then least squares on the inliers (default); "
                        "algebraic: one-step least squares; sphere: sphere fit to the probe origin")
    p.add_argument("--threshold", type=number(float, "a number of mm"), metavar="MM", default=None,
                   help=f"inlier distance for --method robust, mm (default {DEFAULT_THRESHOLD_MM:g})")
    p.add_argument("--probe", type=Path, metavar="PROBE.toml",
                   help="probe file: compare its tip with the calibrated one")
    p.add_argument("--write", action="store_true",
                   help="write the calibrated tip into --probe (everything else in the file is kept)")
    p.add_argument("--json", action="store_true",
                   help="print one JSON object instead of the report")
    p.set_defaults(func=run)


def _poses(args) -> PoseSet:
    """The poses to calibrate from: recorded poses, or the probe tracked in recorded frames."""
    if args.poses is not None:
        return read_poses(args.poses)
    if args.rig is None or args.probe is None:
        raise UserError("--sequence needs --rig RIG.toml and --probe PROBE.toml")
    from calibration.rig import load_rig
    from measure.sources import SequenceSource
    from probe.pose import track_frame

    rig = load_rig(args.rig)
    probe = load_probe(args.probe)
    source = SequenceSource(args.sequence, rig)
    poses, labels, skipped = [], [], 0
    for frame in source:
        pose, _ = track_frame(rig, frame.images, probe)
        if pose:
            poses.append(pose.world_from_probe)
            labels.append(f"frame {frame.index}")
        else:
            skipped += 1
            log.info("frame %d: %s: %s", frame.index, pose.status, pose.reason)
        print(f"\rtracked {frame.index + 1}/{len(source)} frames", end="", file=sys.stderr, flush=True)
    print(file=sys.stderr)
    if skipped:
        log.warning("%d of %d frames gave no pose and are left out", skipped, len(source))
    if not poses:
        raise UserError(f"{args.sequence}: the probe was not tracked in any frame")
    return PoseSet(world_from_probe=np.array(poses), labels=tuple(labels), source=Path(args.sequence))


def run(args) -> int:
    if args.write and args.probe is None:
        raise UserError("--write needs --probe PROBE.toml (the file to write the tip into)")
    if args.threshold is not None and args.method != "robust":
        raise UserError(f"--threshold applies to --method robust only, not {args.method}")
    probe = load_probe(args.probe) if args.probe is not None else None  # fail early on a bad file
    poses = _poses(args)
    threshold = DEFAULT_THRESHOLD_MM if args.threshold is None else args.threshold
    try:
        result = calibrate_tip(poses.world_from_probe, method=args.method, threshold_mm=threshold)
    except PivotError as exc:
        raise UserError(f"{poses.source}: pivot calibration refused: {exc}") from None

    written = None
    if args.write:
        n = len(poses)
        note = (f"pivot calibration ({result.method}): {result.poses_used} of {n} poses, "
                f"rms_3d_mm {result.rms_3d_mm:.4f}, from {poses.source.name}")
        written = write_tip(args.probe, result.tip_probe_mm, comment=note)
        log.info("wrote the tip into %s", args.probe)

    if args.json:
        print(json.dumps({
            "tip_probe_mm": [float(x) for x in result.tip_probe_mm],
            "pivot_world_mm": [float(x) for x in result.pivot_world_mm],
            "rms_3d_mm": result.rms_3d_mm,
            "rms_per_axis_mm": result.rms_per_axis_mm,
            "poses_used": result.poses_used,
            "poses_dropped": result.poses_dropped,
        }))
    else:
        sys.stdout.write(format_report(result, poses, probe_tip_mm=None if probe is None else probe.tip_probe_mm,
                                       probe_path=args.probe, written=written is not None))
    return 0


def _vec(v: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:.3f}" for x in v) + "]"


def format_report(result: TipCalibration, poses: PoseSet, *, probe_tip_mm: np.ndarray | None = None,
                  probe_path: Path | None = None, written: bool = False) -> str:
    """The human-readable report of a tip calibration."""
    n = len(poses)
    head = f"pivot calibration ({result.method}"
    if result.threshold_mm is not None:
        head += f", threshold {result.threshold_mm:g} mm, {result.trials} RANSAC trials"
    head += f"): {result.poses_used} of {n} poses used, {result.poses_dropped} dropped"
    used = result.distances_mm[result.inliers]
    lines = [
        head,
        f"  tip in probe frame     tip_probe_mm     {_vec(result.tip_probe_mm)} mm"
        f"  (1-sigma {_vec(np.sqrt(np.diag(result.cov_tip_probe_mm2)))})",
        f"  pivot in world frame   pivot_world_mm   {_vec(result.pivot_world_mm)} mm",
        f"  RMS 3-D distance       rms_3d_mm        {result.rms_3d_mm:.3f} mm"
        f"  sqrt(sum |r_i|^2 / N), N = {result.poses_used}",
        f"  RMS per coordinate     rms_per_axis_mm  {result.rms_per_axis_mm:.3f} mm"
        f"  sqrt(sum |r_i|^2 / (3 N))",
        f"  residual distance      max {used.max():.3f} mm, median {np.median(used):.3f} mm (poses used)",
        f"  rotation spread        {math.degrees(result.rotation_spread_rad):.1f} deg from the mean rotation;"
        f" singular-value ratio {result.singular_ratio:.3f}",
    ]
    worst = np.argsort(-np.where(result.inliers, result.distances_mm, -np.inf))[:min(WORST_SHOWN, result.poses_used)]
    lines.append("  worst poses used       " + ", ".join(
        f"{poses.labels[i]} {result.distances_mm[i]:.3f} mm" for i in worst))
    if result.poses_dropped:
        dropped = np.flatnonzero(~result.inliers)
        far = dropped[np.argsort(-result.distances_mm[dropped])][:WORST_SHOWN]
        lines.append("  farthest dropped       " + ", ".join(
            f"{poses.labels[i]} {result.distances_mm[i]:.3f} mm" for i in far))
    if probe_tip_mm is not None:
        delta = result.tip_probe_mm - probe_tip_mm
        lines.append(f"  tip in {probe_path}: {_vec(probe_tip_mm)} mm; calibrated minus file "
                     f"{_vec(delta)} mm, |d| = {np.linalg.norm(delta):.3f} mm")
    if written:
        lines.append(f"  wrote tip_probe_mm into {probe_path}")
    return "\n".join(lines) + "\n"
