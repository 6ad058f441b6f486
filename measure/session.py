"""Measurement sessions: track every frame, take points on a trigger, keep them crash-safe.

A session runs the per-frame stage on every frame of a source (`measure.sources`): the probe is
followed from frame to frame (`probe.track.ProbeTracker`: only the regions its last pose
predicts, the views at once; a full search on the first frame and whenever a sphere is lost,
with two cameras the same tip as a search of every frame), or searched for in every frame. It asks its
trigger (`measure.triggers`) what to do, and takes a point from a frame with a pose: the tip
centre, its covariance, the frame, the time, the fit residual, the feature label and the stylus
direction. The point is appended to ``DIR/points.csv`` and
flushed and ``fsync``-ed before anything else happens, then logged to the rerun recording
(flushed as well) and only then reported as taken: a session killed at any moment, even with
SIGKILL, loses no point it reported. ``resume`` continues a session folder: numbering goes on
from the CSV and the new run's recording is a new file, ``session-2.rrd``, ``session-3.rrd``, ...
(the first one is ``session.rrd``), which begins with every earlier point (logged static) so
that the newest file alone holds the whole session; all files share one recording id and
the viewer merges them.

Session folder::

    session.json     format, recording id, probe, the runs
    points.csv       one row per point (columns: POINT_COLUMNS)
    session.rrd      run 1; session-2.rrd etc. for resumed runs

The stylus direction is the unit vector from the tip centre to the centroid of the probe's
spheres, world frame: the side the probe came from, which a plane's tip compensation needs.
"""

from __future__ import annotations

import collections
import csv
import io
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from calibration.probe_file import ProbeGeometry
from calibration.rig import Rig
from measure.errors import UserError, output_folder
from measure.rerun_log import LogOptions, SessionLog
from measure.triggers import (DEFAULT_FEATURE, BadCommand, Command, Feature, Quit, SetFeature, TakePoint,
                              Trigger)
from probe.pose import PoseOptions, ProbePose
from probe.track import Mode, Parallel, ProbeTracker

log = logging.getLogger(__name__)

SESSION_FORMAT = "spherecmm-session/1"
POINTS_FILE = "points.csv"
SESSION_FILE = "session.json"
#: Columns of points.csv, in order. Coordinates are the world frame of the rig, mm; the
#: covariance is the tip's (mm^2); the stylus is a unit vector (tip -> probe body, world).
POINT_COLUMNS = (
    "point", "feature", "kind", "side", "trigger", "run", "frame", "time_s",
    "x_mm", "y_mm", "z_mm",
    "cov_xx_mm2", "cov_xy_mm2", "cov_xz_mm2", "cov_yy_mm2", "cov_yz_mm2", "cov_zz_mm2",
    "rms_mm", "spheres", "stylus_x", "stylus_y", "stylus_z",
)
_COV_INDEX = ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))


@dataclass(frozen=True, eq=False)
class TakenPoint:
    """One measurement point.

    Parameters
    ----------
    point : int
        Its number in the session, from 1.
    feature, kind, side : str
        The label it was taken with (`measure.triggers.Feature`).
    trigger : str
        What took it: ``enter``, ``stdin``, ``dwell``, ``serial`` or ``script``.
    run : int
        Which run of the session (1, then 2 after the first resume, ...).
    frame : int
        The source's frame number in that run.
    time_s : float
        The frame's capture timestamp, s (epoch for live and recorded sources, simulated
        seconds for the sim rig).
    tip_world_mm : ndarray, shape (3,)
        Tip-ball centre, world frame, mm.
    cov_tip_world_mm2 : ndarray, shape (3, 3)
        Its covariance, mm^2.
    rms_mm : float
        The pose fit's residual in that frame (`probe.pose.ProbePose.rms_mm`), mm.
    spheres : int
        Spheres used for the pose.
    stylus_world : ndarray, shape (3,)
        Unit vector from the tip centre toward the probe body, world frame.
    """

    point: int
    feature: str
    kind: str
    side: str
    trigger: str
    run: int
    frame: int
    time_s: float
    tip_world_mm: np.ndarray
    cov_tip_world_mm2: np.ndarray
    rms_mm: float
    spheres: int
    stylus_world: np.ndarray

    def __post_init__(self) -> None:
        tip = np.array(self.tip_world_mm, dtype=np.float64).reshape(3)
        cov = np.array(self.cov_tip_world_mm2, dtype=np.float64).reshape(3, 3)
        stylus = np.array(self.stylus_world, dtype=np.float64).reshape(3)
        for name, value in (("tip_world_mm", tip), ("cov_tip_world_mm2", cov), ("stylus_world", stylus)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def same_as(self, other: "TakenPoint") -> bool:
        """Whether every field is identical (floats bit for bit)."""
        return (point_to_row(self) == point_to_row(other))


def _f(value: float) -> str:
    return repr(float(value))


def point_to_row(p: TakenPoint) -> list[str]:
    """The CSV row of a point (floats as Python's shortest exact repr: they read back bit for bit)."""
    cov = [p.cov_tip_world_mm2[i, j] for i, j in _COV_INDEX]
    return [str(p.point), p.feature, p.kind, p.side, p.trigger, str(p.run), str(p.frame), _f(p.time_s),
            *(_f(v) for v in p.tip_world_mm), *(_f(v) for v in cov), _f(p.rms_mm), str(p.spheres),
            *(_f(v) for v in p.stylus_world)]


def point_from_row(row: dict[str, str]) -> TakenPoint:
    """A point from a CSV row (a dict keyed by `POINT_COLUMNS`)."""
    cov = np.zeros((3, 3))
    for (i, j), name in zip(_COV_INDEX, POINT_COLUMNS[11:17]):
        cov[i, j] = cov[j, i] = float(row[name])
    return TakenPoint(
        point=int(row["point"]), feature=row["feature"], kind=row["kind"], side=row["side"],
        trigger=row["trigger"], run=int(row["run"]), frame=int(row["frame"]), time_s=float(row["time_s"]),
        tip_world_mm=np.array([float(row["x_mm"]), float(row["y_mm"]), float(row["z_mm"])]),
        cov_tip_world_mm2=cov, rms_mm=float(row["rms_mm"]), spheres=int(row["spheres"]),
        stylus_world=np.array([float(row["stylus_x"]), float(row["stylus_y"]), float(row["stylus_z"])]))


def read_points_csv(path: str | Path) -> list[TakenPoint]:
    """Every complete row of a points.csv.

    A last line without its newline (the writer was killed in the middle of it: the point was
    never reported) is skipped with a warning. Bad content is a `UserError` naming the line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise UserError(f"{path}: no such points file") from None
    if text and not text.endswith("\n"):
        log.warning("%s: last line is incomplete (the session was killed while writing it); skipped", path)
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    if reader.fieldnames is None:
        return []
    if tuple(reader.fieldnames) != POINT_COLUMNS:
        raise UserError(f"{path}: not a spherecmm points file (columns {reader.fieldnames})")
    out = []
    for line, row in enumerate(reader, start=2):
        try:
            out.append(point_from_row(row))
        except (TypeError, ValueError, KeyError) as exc:
            raise UserError(f"{path}: line {line}: {exc}") from None
    return out


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


class PointFile:
    """points.csv, appended one durable row at a time.

    ``append`` returns only after the row is written, flushed and ``fsync``-ed. Opening an
    existing file cuts off an incomplete last line first (never reported as taken).
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.exists():
            with open(self.path, "x", encoding="utf-8", newline="") as fh:
                csv.writer(fh, lineterminator="\n").writerow(POINT_COLUMNS)
                fh.flush()
                os.fsync(fh.fileno())
            _fsync_dir(self.path.parent)
        else:
            data = self.path.read_bytes()
            if data and not data.endswith(b"\n"):
                with open(self.path, "r+b") as fh:
                    fh.truncate(data.rfind(b"\n") + 1)
                    fh.flush()
                    os.fsync(fh.fileno())
        self._fh = open(self.path, "a", encoding="utf-8", newline="")
        self._writer = csv.writer(self._fh, lineterminator="\n")

    def append(self, point: TakenPoint) -> None:
        self._writer.writerow(point_to_row(point))
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def stylus_world(probe: ProbeGeometry, world_from_probe: np.ndarray) -> np.ndarray:
    """Unit vector from the tip centre to the centroid of the spheres, world frame."""
    v = world_from_probe[:3, :3] @ (probe.sphere_centres_probe_mm.mean(axis=0) - probe.tip_probe_mm)
    return v / np.linalg.norm(v)


@dataclass(frozen=True, eq=False)
class FrameReport:
    """What the status line shows after a frame."""

    frame: int
    time_s: float
    status: str
    reason: str
    spheres_seen: tuple[int, ...]
    spheres_used: int
    rms_mm: float
    tip_world_mm: np.ndarray | None
    rate_hz: float
    points: int
    feature: Feature
    mode: Mode = "searched"
    frame_ms: float = float("nan")


@dataclass(frozen=True, eq=False)
class SessionSummary:
    """How a run of a session ended: ``posed_frames`` gave a pose; ``searched_frames`` were
    searched in full (the others were tracked from the last frame's pose)."""

    out_dir: Path
    run: int
    recording: Path
    points_csv: Path
    points: tuple[TakenPoint, ...]
    new_points: int
    frames: int
    posed_frames: int
    searched_frames: int
    elapsed_s: float
    ended_by: str


def recording_name(run: int) -> str:
    """``session.rrd`` for run 1, ``session-<run>.rrd`` after."""
    return "session.rrd" if run == 1 else f"session-{run}.rrd"


def _write_json_atomic(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=2)
        fh.write("\n")
        fh.flush()
        os.fsync(fh.fileno())
    tmp.replace(path)
    _fsync_dir(path.parent)


class Session:
    """One run of a measurement session in ``out_dir``.

    Parameters
    ----------
    rig : Rig
    probe : ProbeGeometry
    out_dir : Path
        The session folder (created). Without ``resume`` it must not hold a session yet.
    trigger : Trigger
        What takes points (`measure.triggers`).
    feature : Feature
        The current feature at the start.
    label_from_source : bool
        Label a point with the frame's scripted touch when it has one (the simulated rig).
    resume : bool
        Continue the session in ``out_dir``.
    wall_clock : bool
        Frame timestamps are epoch seconds (live, recorded) rather than simulated seconds.
    connect : str, optional
        Also stream the recording to a viewer (``HOST:PORT``).
    pose_options : PoseOptions
    log_options : LogOptions
    on_reply : callable(str), optional
        Receives each answer to the operator (a point taken, a feature switched, an error).
    on_frame : callable(FrameReport), optional
        Receives a report after each frame (the live status line).
    tracking : bool
        Follow the probe from frame to frame (the default), or search every frame in full.
    parallel : {"processes", "none", "threads"}
        How the tracker runs the views (see `probe.track.ProbeTracker`).
    """

    def __init__(self, rig: Rig, probe: ProbeGeometry, out_dir: str | Path, *, trigger: Trigger,
                 feature: Feature = DEFAULT_FEATURE, label_from_source: bool = True, resume: bool = False,
                 wall_clock: bool = True, connect: str | None = None,
                 pose_options: PoseOptions = PoseOptions(), log_options: LogOptions = LogOptions(),
                 on_reply: Callable[[str], None] | None = None,
                 on_frame: Callable[[FrameReport], None] | None = None,
                 tracking: bool = True, parallel: Parallel = "processes"):
        if len(rig) < 2:
            raise UserError("a session needs a rig of two or more cameras")
        self.rig, self.probe, self.trigger = rig, probe, trigger
        self.feature = feature
        self.label_from_source = label_from_source
        self.pose_options = pose_options
        self.on_reply = on_reply or (lambda text: log.info("%s", text))
        self.on_frame = on_frame
        self.out_dir = Path(out_dir)
        if not resume:
            output_folder(self.out_dir)
        points_path = self.out_dir / POINTS_FILE
        meta_path = self.out_dir / SESSION_FILE
        previous: list[TakenPoint] = []
        if resume:
            if not points_path.exists() or not meta_path.exists():
                raise UserError(f"{self.out_dir}: no session to resume (no {POINTS_FILE} / {SESSION_FILE})")
            meta = self._read_meta(meta_path)
            if meta.get("probe", {}).get("name") != probe.name or \
                    meta.get("probe", {}).get("tip_diameter_mm") != probe.tip_diameter_mm:
                raise UserError(f"{self.out_dir}: the session was measured with probe "
                                f"{meta.get('probe', {}).get('name')!r} "
                                f"(tip {meta.get('probe', {}).get('tip_diameter_mm')} mm); resume it with that probe")
            previous = read_points_csv(points_path)
            self.run = max([r["run"] for r in meta.get("runs", [])] + [p.run for p in previous] + [0]) + 1
        else:
            if points_path.exists() or meta_path.exists():
                raise UserError(f"{self.out_dir}: already holds a session; use --resume to continue it "
                                f"or choose another --out")
            meta = {"format": SESSION_FORMAT, "recording_id": str(uuid.uuid4()),
                    "probe": {"name": probe.name, "tip_diameter_mm": probe.tip_diameter_mm,
                              "tip_probe_mm": probe.tip_probe_mm.tolist()},
                    "cameras": list(rig.names), "runs": []}
            self.run = 1
        self.recording = self.out_dir / recording_name(self.run)
        meta["runs"].append({"run": self.run, "recording": self.recording.name,
                             "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        self.points: list[TakenPoint] = list(previous)
        self._next_point = max([p.point for p in previous] + [0]) + 1
        self._points_file = PointFile(points_path)
        _write_json_atomic(meta_path, meta)
        self.log = SessionLog(self.recording, rig=rig, probe=probe, recording_id=meta["recording_id"],
                              run=self.run, wall_clock=wall_clock, connect=connect, options=log_options)
        for p in previous:
            self.log.log_point(p, restored=True)
        if previous:
            self.log.log_event(f"run {self.run}: resumed after {len(previous)} points")
        self._pending: collections.deque[Command] = collections.deque()
        self._quit: str | None = None
        self._frames = 0
        self._posed = 0
        self._last_wall: float | None = None
        self._rate_hz = float("nan")
        self._searched = 0
        self._started = time.perf_counter()
        self._new_points = 0
        self._closed = False
        self._tracking = tracking
        # Last, so that nothing above can fail with view processes started.
        self._tracker = ProbeTracker(rig, probe, options=pose_options, parallel=parallel)

    @staticmethod
    def _read_meta(path: Path) -> dict:
        try:
            meta = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise UserError(f"{path}: unreadable session file: {exc}") from None
        if not isinstance(meta, dict) or meta.get("format") != SESSION_FORMAT:
            raise UserError(f"{path}: not a spherecmm session file")
        return meta

    # ------------------------------------------------------------------ the per-frame step
    @property
    def quit_reason(self) -> str | None:
        """Why the session should stop (None while it runs)."""
        return self._quit

    def process(self, frame) -> TakenPoint | None:
        """Track one frame, apply the commands that are due, log it; the point taken, if any."""
        now = time.perf_counter()
        if self._last_wall is not None:
            dt = now - self._last_wall
            if dt > 0:
                inst = 1.0 / dt
                self._rate_hz = inst if not np.isfinite(self._rate_hz) else 0.8 * self._rate_hz + 0.2 * inst
        self._last_wall = now
        if not self._tracking:
            self._tracker.reset()  # the next frame is searched in full
        pose, info = self._tracker.track(frame.images)
        per_view, mode, frame_ms = info.views, info.mode, info.total_ms
        self._searched += mode == "searched"
        self._frames += 1
        self._posed += bool(pose)
        tip = pose.tip_world_mm if pose else None
        self._pending.extend(self.trigger.poll(frame.timestamp_s, tip))
        self.log.set_frame(frame.index, frame.timestamp_s)
        taken = None
        while self._pending and self._quit is None:
            command = self._pending.popleft()
            if isinstance(command, SetFeature):
                self.feature = command.feature
                self.on_reply(f"feature {command.feature.describe()}")
                self.log.log_event(f"feature {command.feature.describe()}")
            elif isinstance(command, BadCommand):
                self.on_reply(f"error: {command.line!r}: {command.reason}")
            elif isinstance(command, Quit):
                self._quit = command.reason
            elif isinstance(command, TakePoint):
                if pose:
                    taken = self._take(frame, pose, command.trigger)
                else:
                    self.on_reply(f"no point: frame {frame.index}: {pose.status}: {pose.reason}")
                break
        self.log.log_frame(frame, pose, per_view, rate_hz=self._rate_hz, frame_ms=frame_ms,
                           point_taken=taken is not None)
        if self.on_frame is not None:
            self.on_frame(FrameReport(
                frame=frame.index, time_s=frame.timestamp_s, status=pose.status, reason=pose.reason,
                spheres_seen=tuple(len(r.spheres) for r in per_view), spheres_used=len(pose.spheres),
                rms_mm=pose.rms_mm, tip_world_mm=tip, rate_hz=self._rate_hz, points=len(self.points),
                feature=self.feature, mode=mode, frame_ms=frame_ms))
        return taken

    def _take(self, frame, pose: ProbePose, trigger: str) -> TakenPoint:
        feature = self.feature
        if self.label_from_source and getattr(frame, "touch", None) is not None:
            feature = frame.touch.feature
        cov = pose.cov_tip_world_mm2 if pose.cov_tip_world_mm2 is not None else np.full((3, 3), np.nan)
        point = TakenPoint(
            point=self._next_point, feature=feature.name, kind=feature.kind, side=feature.side, trigger=trigger,
            run=self.run, frame=int(frame.index), time_s=float(frame.timestamp_s),
            tip_world_mm=pose.tip_world_mm, cov_tip_world_mm2=cov, rms_mm=float(pose.rms_mm),
            spheres=len(pose.spheres), stylus_world=stylus_world(self.probe, pose.world_from_probe))
        self._points_file.append(point)        # durable first,
        self._next_point += 1
        self.points.append(point)
        self._new_points += 1
        self.log.log_point(point)              # then in the recording (flushed),
        tip = point.tip_world_mm
        sd_um = np.sqrt(np.diag(cov)) * 1000
        self.on_reply(f"point {point.point}: {feature.describe()} at {tip[0]:.4f} {tip[1]:.4f} {tip[2]:.4f} mm "
                      f"(1-sigma {sd_um[0]:.1f} {sd_um[1]:.1f} {sd_um[2]:.1f} um), frame {frame.index}, "
                      f"rms {point.rms_mm * 1000:.1f} um")  # then reported.
        return point

    # ------------------------------------------------------------------ running
    def run_source(self, source: Iterable, *, max_frames: int | None = None) -> SessionSummary:
        """Process frames until the source ends, ``max_frames`` are done or the trigger says quit."""
        ended_by = "end of source"
        self.trigger.start()
        iterator = iter(source)
        try:
            while True:
                if max_frames is not None and self._frames >= max_frames:
                    ended_by = f"{max_frames} frames"
                    break
                try:
                    frame = next(iterator)
                except StopIteration:
                    break
                self.process(frame)
                if self._quit is not None:
                    ended_by = self._quit
                    break
        except KeyboardInterrupt:
            ended_by = "interrupted"
        finally:
            close = getattr(iterator, "close", None)
            if close is not None:
                close()
            self.close()
        return self.summary(ended_by)

    def summary(self, ended_by: str = "") -> SessionSummary:
        return SessionSummary(
            out_dir=self.out_dir, run=self.run, recording=self.recording, points_csv=self.out_dir / POINTS_FILE,
            points=tuple(self.points), new_points=self._new_points, frames=self._frames,
            posed_frames=self._posed, searched_frames=self._searched, elapsed_s=time.perf_counter() - self._started,
            ended_by=ended_by)

    def close(self) -> None:
        """Stop the trigger, close points.csv and the recording (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self.trigger.close()
        finally:
            try:
                self._points_file.close()
                self.log.close()
            finally:
                self._tracker.close()

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --------------------------------------------------------------------------- the demo
def default_probe_path() -> Path:
    """``configs/probe.toml`` of the source tree."""
    return Path(__file__).resolve().parents[1] / "configs" / "probe.toml"


@dataclass(frozen=True, eq=False)
class DemoSession:
    """What `run_demo_session` wrote and found.

    ``files`` maps a short name to each file written (``recording``, ``points_csv``, ``rig``,
    ``mesh``, ``session_json`` and the review's ``review_points_csv``, ``points_ply``,
    ``features_json``, ``report``, ``deviations_csv``, ``deviations_ply``, ``deviations_png``).
    ``features`` are the review's fitted features (tip compensated, `measure.cmd_review.FeatureResult`);
    ``truth_errors`` compares them with the simulated part (`truth_errors`). ``tip_sigma_mm``
    is the tracker's mean 1-sigma tip uncertainty per coordinate over the points, the scale the
    errors should be judged by.
    """

    session_dir: Path
    review_dir: Path
    files: dict[str, Path]
    points: tuple[TakenPoint, ...]
    touches: int
    frames: int
    searched_frames: int
    features: tuple
    relations: tuple
    truth_errors: dict[str, dict[str, float]]
    tip_sigma_mm: float
    mesh_rms_mm: float
    elapsed_s: float

    def describe(self) -> str:
        """A few lines for the terminal: the points, the fitted features against the truth, the files."""
        lines = [f"Simulated probing session: {len(self.points)} points ({self.touches} scripted touches, dwell "
                 f"trigger) in {self.frames} frames ({self.searched_frames} searched in full, the others "
                 f"followed from the last), {self.elapsed_s:.0f} s; tracker 1-sigma "
                 f"{self.tip_sigma_mm * 1000:.1f} um per coordinate",
                 "feature  kind      points  fitted (tip compensated)                  error vs the simulated part"]
        for f in self.features:
            err = self.truth_errors.get(f.name, {})
            errs = ", ".join(f"{k.replace('_mm', '').replace('_deg', '')} "
                             + (f"{v * 1000:+.1f} um" if k.endswith("_mm") else f"{v:.4f} deg")
                             for k, v in err.items())
            fit = f.fit
            if not fit:
                what = f"fit failed: {fit}"
            elif f.kind == "plane":
                what = f"flatness {fit.form_error_mm * 1000:.1f} um"
            elif f.kind == "sphere":
                what = f"diameter {2 * fit.radius_mm:.4f} mm, sphericity {fit.form_error_mm * 1000:.1f} um"
            elif f.kind == "cylinder":
                what = f"diameter {2 * fit.radius_mm:.4f} mm, cylindricity {fit.form_error_mm * 1000:.1f} um"
            else:
                what = f"rms {fit.rms_mm * 1000:.1f} um"
            lines.append(f"{f.name:8s} {f.kind:9s} {len(f.points):6d}  {what:40s}  {errs}")
        for r in self.relations:
            parts = ([f"distance {r.distance_mm:.4f} mm"] if r.distance_mm is not None else []) + \
                    ([f"angle {r.angle_deg:.4f} deg"] if r.angle_deg is not None else [])
            lines.append(f"  {r.a} - {r.b}: {', '.join(parts)}")
        if np.isfinite(self.mesh_rms_mm):
            lines.append(f"mesh (part.stl): RMS deviation {self.mesh_rms_mm * 1000:.1f} um over {len(self.points)} points")
        lines.append(f"recording {self.files['recording']} (view: rerun {self.files['recording']}); "
                     f"review in {self.review_dir}/")
        return "\n".join(lines)


def truth_errors(features, part) -> dict[str, dict[str, float]]:
    """Fitted (compensated) features against the simulated part's surfaces.

    Plane: ``normal_deg`` (angle between normals), ``offset_mm`` (the fitted plane's point from
    the true plane, along the true normal). Sphere: ``centre_mm`` (distance), ``radius_mm``
    (fitted - true). Cylinder: ``axis_deg``, ``axis_offset_mm`` (the fitted axis point from the
    true axis), ``radius_mm``.
    """
    out: dict[str, dict[str, float]] = {}
    by_name = {f.name: f for f in features}
    plane, sphere, cyl = part.plane, part.sphere, part.cylinder
    f = by_name.get(plane.name)
    if f is not None and f.fit:
        n = f.fit.normal
        out[plane.name] = {
            "normal_deg": float(np.degrees(np.arctan2(np.linalg.norm(np.cross(n, plane.normal_world)),
                                                      abs(n @ plane.normal_world)))),
            "offset_mm": float((f.fit.point_mm - plane.point_world_mm) @ plane.normal_world)}
    f = by_name.get(sphere.name)
    if f is not None and f.fit:
        out[sphere.name] = {"centre_mm": float(np.linalg.norm(f.fit.centre_mm - sphere.centre_world_mm)),
                            "radius_mm": float(f.fit.radius_mm - sphere.radius_mm)}
    f = by_name.get(cyl.name)
    if f is not None and f.fit:
        a = f.fit.axis_direction
        w = f.fit.axis_point_mm - cyl.axis_point_world_mm
        out[cyl.name] = {
            "axis_deg": float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, cyl.axis_world)),
                                                    abs(a @ cyl.axis_world)))),
            "axis_offset_mm": float(np.linalg.norm(w - (w @ cyl.axis_world) * cyl.axis_world)),
            "radius_mm": float(f.fit.radius_mm - cyl.radius_mm)}
    return out


_DEMO_FILES = ("session.json", "points.csv", "rig.toml", "part.stl")
_REVIEW_FILES = ("points.csv", "points.ply", "features.json", "report.txt", "deviations.csv", "deviations.ply",
                 "deviations.png")


def _remove_demo_outputs(folder: Path) -> None:
    """Remove an earlier demo's files (by name only), so that the demo can be run again."""
    if not folder.is_dir():
        return
    paths = [folder / n for n in _DEMO_FILES] + list(folder.glob("session*.rrd")) + \
        [folder / "review" / n for n in _REVIEW_FILES]
    for path in paths:
        if path.is_file():
            path.unlink()


def run_demo_session(out_dir: str | Path, *, rng: np.random.Generator,
                     progress: Callable[[str], None] | None = None,
                     probe: ProbeGeometry | None = None) -> DemoSession:
    """A short simulated probing session of the demo part, then its review.

    The built-in simulated rig (`measure.part.simulated_rig`, 1280 x 1024) watches the probe
    touch the plane (4 points), the ball (5) and the shaft (6) of the simulated part; a dwell
    trigger takes the points and the scripted touches label them (46 frames at 5 Hz). The
    recording is then read back (`measure.recording.read_recording`), the features fitted with
    tip compensation, registered to the part's mesh and compared with the part's true geometry.
    About 20 s on 2 cores.

    Writes the session folder ``out_dir`` (rig.toml, part.stl in the world frame, session.json,
    points.csv, session.rrd) and ``out_dir/review`` (the `measure.cmd_review` outputs:
    points.csv, points.ply, features.json, report.txt, deviations.csv, deviations.ply,
    deviations.png).

    Parameters
    ----------
    out_dir : Path
        The session folder; created if needed; an earlier demo's files in it are replaced.
    rng : numpy.random.Generator
        The stylus orientations, the image noise and the mesh sample.
    progress : callable(str), optional
        Receives a line of progress now and then.
    probe : ProbeGeometry, optional
        Default: ``configs/probe.toml``.

    Returns
    -------
    DemoSession
        Where everything is, the points, the fitted features and their errors; ``describe()``
        gives a summary for the terminal.
    """
    from calibration.probe_file import load_probe
    from calibration.rig import write_rig
    from measure import cmd_review
    from measure.part import demo_part, demo_touches, part_mesh, probing_script, simulated_rig, write_stl
    from measure.recording import read_recording
    from measure.sources import SimSource
    from measure.triggers import DwellTrigger

    started = time.perf_counter()
    session_dir = Path(out_dir)
    _remove_demo_outputs(session_dir)
    session_dir.mkdir(parents=True, exist_ok=True)
    probe = probe if probe is not None else load_probe(default_probe_path())
    rig = simulated_rig()
    write_rig(session_dir / "rig.toml", rig)
    part = demo_part(rig, probe)
    touches = demo_touches(part, probe.tip_diameter_mm / 2)
    script = probing_script(rig, probe, touches, rng=rng, frame_rate_hz=5.0, hold_frames=2, move_frames=1)
    vertices, triangles = part_mesh(part, frame="world")
    write_stl(session_dir / "part.stl", vertices, triangles, name="spherecmm demo part (world frame)")
    source = SimSource(rig, probe, script, rng=rng)
    trigger = DwellTrigger(radius_mm=0.3, time_s=script.hold_s)
    total = len(script)

    def on_frame(report: FrameReport) -> None:
        done = report.frame + 1
        if progress is not None and (done % 10 == 0 or done == total):
            progress(f"  session: frame {done}/{total}, {report.points} points")

    session = Session(rig, probe, session_dir, trigger=trigger, label_from_source=True, wall_clock=False,
                      log_options=LogOptions(image_every=1, jpeg_quality=70), on_frame=on_frame)
    summary = session.run_source(source)
    if progress is not None:
        progress(f"  review: {summary.recording.name} read back, fitting and registering to part.stl")
    recording = read_recording(session_dir)
    review = cmd_review.review_recording(recording, tip_compensation=True,
                                         mesh_path=session_dir / "part.stl", mesh_align="identity", rng=rng)
    review_dir = session_dir / "review"
    written = cmd_review.write_review(review_dir, review)
    cov = np.array([p.cov_tip_world_mm2 for p in recording.points])
    tip_sigma = float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2) / 3)))
    files = {"recording": summary.recording, "points_csv": summary.points_csv, "rig": session_dir / "rig.toml",
             "mesh": session_dir / "part.stl", "session_json": session_dir / SESSION_FILE, **written}
    return DemoSession(
        session_dir=session_dir, review_dir=review_dir, files=files, points=recording.points,
        touches=len(touches), frames=summary.frames, searched_frames=summary.searched_frames,
        features=review.features, relations=review.relations,
        truth_errors=truth_errors(review.features, part), tip_sigma_mm=tip_sigma,
        mesh_rms_mm=review.mesh.rms_mm if review.mesh is not None else float("nan"),
        elapsed_s=time.perf_counter() - started)
