"""`spherecmm verify-stage`: the paper's stage experiment (section 4) on a stage and a rig."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from calibration.rig import load_rig, write_rig
from measure import paper
from measure.cmd_paper import plot_stage_tracks
from measure.argtypes import number, seed
from measure.errors import UserError, output_folder
from measure.verify import RecordedStops, SimulatedBall, check_path, run_verification, table, write_rerun


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify-stage", help="step a stage, locate the ball at each stop, report D1 and D2 per centre method",
        description="Home the stage, step it N times by S mm, capture a synchronised set of images at each stop, "
                    "locate the ball by every centre method and report D1 and D2 (Geng et al. 2019, eq. 12-13). "
                    "Without hardware: --stage STAGE.toml --emulate (the simulated rig renders the ball where the "
                    "emulated stage put it). Offline: --frames DIR --step MM.")
    p.add_argument("--stage", metavar="STAGE.toml", help="stage file")
    p.add_argument("--port", help="serial port (default: the stage file's)")
    p.add_argument("--emulate", action="store_true", help="run the stage's protocol emulator on a pseudo-terminal")
    p.add_argument("--rig", metavar="RIG.toml", help="rig file (default for the simulated rig: the paper-like rig)")
    p.add_argument("--source", default="sim", help="sim (simulated rig) or camera:I,J (live cameras)")
    p.add_argument("--frames", metavar="DIR", help="offline: a recorded sequence, one frame per stop")
    p.add_argument("--steps", type=number(int, "a whole number"), default=paper.STAGE_STEPS)
    p.add_argument("--step", type=number(float, "a number of mm", negative=True), default=paper.STAGE_STEP_MM,
                   metavar="MM")
    p.add_argument("--start", type=number(float, "a number of mm", negative=True), default=0.0, metavar="MM",
                   help="stage position of the first stop")
    p.add_argument("--seed", type=seed, default=0, help="image noise of the simulated rig")
    p.add_argument("--out", default="verify-out", metavar="DIR")
    p.add_argument("--json", action="store_true", help="print report.json's content instead of the table")
    p.set_defaults(func=run)


def _progress(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def simulated_ball(rig, *, start_mm: float, step_mm: float, seed: int, true_position=None) -> SimulatedBall:
    """The paper's ball path (Table 2) carried by the stage, for the simulated rig."""
    start = np.array(paper.PAPER_PATH_START_WORLD_MM)
    end = np.array(paper.PAPER_PATH_END_WORLD_MM)
    direction = (end - start) / np.linalg.norm(end - start) * np.sign(step_mm)
    return SimulatedBall(rig, start, direction, origin_mm=start_mm, rng=np.random.default_rng(seed),
                         true_position=true_position)


def verify(*, config, rig, source_spec: str, out: Path, steps: int, step_mm: float, start_mm: float = 0.0,
           seed: int = 0, port: str | None = None, emulate: bool = False, frames_dir: str | None = None):
    """Run the verification and write report.json, the plots and the rerun recording into ``out``.

    Returns the `VerificationResult` and the files written.
    """
    if frames_dir is None and source_spec != "sim" and not source_spec.startswith("camera:"):
        raise UserError(f"--source {source_spec!r}: expected sim or camera:I,J")
    output_folder(out)
    kept: list = []
    emulator = stage = None
    try:
        if frames_dir is not None:
            from measure.sources import SequenceSource

            frames = list(SequenceSource(frames_dir, rig))
            if len(frames) < 2:
                raise UserError(f"{frames_dir}: {len(frames)} frame(s); a verification needs two stops or more")
            steps, source, truth = len(frames) - 1, RecordedStops(frames), None
        else:
            from measure.stage import make_emulator, open_stage

            check_path(config, start_mm=start_mm, steps=steps, step_mm=step_mm)
            if emulate:
                emulator = make_emulator(config)
                port = emulator.start()
            stage = open_stage(config, port=port)
            if source_spec == "sim":
                ball = simulated_ball(rig, start_mm=start_mm, step_mm=step_mm, seed=seed,
                                      true_position=emulator.position_mm if emulator is not None else None)
                source, truth = ball, (lambda: ball.truths)
            else:
                from measure.sources import camera_source

                source, truth = _LiveStops(camera_source(source_spec, rig)), None
        result = run_verification(rig, source, stage=stage, steps=steps, step_mm=step_mm, start_mm=start_mm,
                                  truth=truth, on_stop=lambda i, pos, images, located: kept.append(images),
                                  progress=_progress)
    finally:
        if stage is not None:
            stage.close()
        if emulator is not None:
            emulator.stop()
    summary = result.summary()
    ok, verdict = result.acceptance()
    summary["acceptance"] = {"ok": ok, "text": verdict}
    files = [out / "report.json", out / "rig.toml", out / "verify.png", out / "verify_quarter_rim.png",
             out / "verify.rrd"]
    files[0].write_text(json.dumps(_clean(summary), indent=1))
    write_rig(files[1], rig)
    plot_stage_tracks(files[2], result.full, f"stage verification: {steps} steps of {step_mm:g} mm, full rim")
    plot_stage_tracks(files[3], result.quarter,
                      f"stage verification: {steps} steps of {step_mm:g} mm, a quarter of each rim removed")
    write_rerun(files[4], rig, result, kept)
    return result, files


def run(args: argparse.Namespace) -> int:
    if args.step == 0:
        raise UserError("--step must not be 0 mm")
    config = None
    if args.frames:
        if args.rig is None:
            raise UserError("--frames needs --rig RIG.toml (the rig the sequence was recorded with)")
    elif args.stage is None:
        raise UserError("give --stage STAGE.toml (add --emulate to run without hardware) or --frames DIR")
    else:
        from measure.stage import load_stage_config

        config = load_stage_config(args.stage)
        if args.source.startswith("camera:") and args.rig is None:
            raise UserError("live cameras need --rig RIG.toml")
    rig = load_rig(args.rig) if args.rig else paper.stage_rig()
    result, files = verify(config=config, rig=rig, source_spec=args.source, out=Path(args.out), steps=args.steps,
                           step_mm=args.step, start_mm=args.start, seed=args.seed, port=args.port,
                           emulate=args.emulate, frames_dir=args.frames)
    ok, verdict = result.acceptance()
    if args.json:
        print(json.dumps(json.loads(files[0].read_text())))
    else:
        steps = len(result.stage_positions_mm) - 1
        print(f"stage verification: {steps} steps of {args.step:g} mm in {result.seconds:.0f} s")
        print(table(result))
        print(("PASS  " if ok else "FAIL  ") + verdict)
        print("wrote " + ", ".join(str(f) for f in files))
    return 0


class _LiveStops:
    """Live cameras: the next synchronised frame after the stage has stopped."""

    def __init__(self, live):
        self._frames = iter(live)

    def capture(self, stop: int, stage_position_mm: float):
        return tuple(next(self._frames).images)


def _clean(value):
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
