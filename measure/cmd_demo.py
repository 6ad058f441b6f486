"""`spherecmm demo`: the product on its built-in simulated rig, with no hardware (what `make demo` runs).

1. The verification experiment (the paper's section 4): an emulated Zaber stage
   on a pseudo-terminal steps a 40 mm ball 10 x 10 mm; the simulated rig renders
   it where the stage put it; every centre method locates it; D1/D2 are printed.
2. A short simulated probing session: a few points on a plane, a sphere and a
   cylinder of a simulated part, recorded to rerun and points.csv.
3. The review of that recording: the fitted features.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from measure import paper
from measure.argtypes import seed
from measure.cmd_verify import verify
from measure.stage import EmulatorSettings, StageConfig
from measure.verify import table

# The demo's stage: a 150 mm Zaber stage, emulated quickly (the stage's speed is not what is shown).
DEMO_STAGE = StageConfig(protocol="zaber", mm_per_unit=0.000047625, travel_min_mm=0.0, travel_max_mm=150.0,
                         timeout_s=1.0, motion_timeout_s=30.0, emulator=EmulatorSettings(speed_mm_per_s=100.0),
                         source="<demo stage: emulated Zaber X-LSM150A>")


def register(sub: argparse._SubParsersAction) -> None:
    d = sub.add_parser("demo", help="the whole product on the simulated rig, no hardware (what `make demo` runs)",
                       description=__doc__.split("\n\n")[1])
    d.add_argument("--out", default="demo-out", metavar="DIR", help="folder for the outputs (created)")
    d.add_argument("--seed", type=seed, default=0, help="seed of the image noise")
    d.add_argument("--skip-session", action="store_true", help="only the verification experiment")
    d.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    started = time.perf_counter()
    print("1/3 verification experiment: emulated stage + simulated rig, 10 steps of 10 mm", file=sys.stderr)
    result, files = verify(config=DEMO_STAGE, rig=paper.stage_rig(), source_spec="sim", out=out / "verify",
                           steps=paper.STAGE_STEPS, step_mm=paper.STAGE_STEP_MM, seed=args.seed, emulate=True)
    ok, verdict = result.acceptance()
    print(f"Stage verification (paper section 4): {paper.STAGE_STEPS} steps of {paper.STAGE_STEP_MM:g} mm, "
          f"40 mm ball at 230-270 mm, every centre method on the same images")
    print(table(result))
    print(f"paper (Table 2): ellipse D1 mean 10.049 mm, D2 0.488 mm; the paper's method 10.007 mm, 0.068 mm; "
          f"with 1/4 of the edge removed 10.010 mm, 0.101 mm")
    print(("PASS  " if ok else "FAIL  ") + verdict)
    print("wrote " + ", ".join(str(f) for f in files))
    status = 0 if ok else 1
    if not args.skip_session:
        try:
            from measure.session import run_demo_session
        except ImportError:
            run_demo_session = None
        if run_demo_session is None:
            print("(the probing session is not part of this build)", file=sys.stderr)
        else:
            print("2/3 simulated probing session, 3/3 review", file=sys.stderr)
            report = run_demo_session(out / "session", rng=np.random.default_rng(args.seed + 1),
                                      progress=lambda text: print(text, file=sys.stderr, flush=True))
            print(report.describe() if hasattr(report, "describe") else report)
    print(f"demo finished in {time.perf_counter() - started:.0f} s; outputs in {out}/")
    return status
