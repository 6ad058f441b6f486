"""`spherecmm locate`: sphere centres in one set of images, and `spherecmm render` to make such images."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from calibration.rig import load_rig
from measure.argtypes import number, seed
from measure.errors import UserError
from measure.images import read_image, write_image
from probe.centre import METHODS
from probe.frame import locate_spheres


# Largest blur sigma, px, and coordinate or diameter, mm, that `render` takes.
MAX_BLUR_PX = 50.0
MAX_SCENE_MM = 1e6


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("locate", help="locate sphere centres in images from a calibrated rig",
                       description="Locate every sphere in one image per camera (rig order). One image: "
                                   "monocular, a 3-D centre needs --diameter.")
    p.add_argument("rig", help="rig file (TOML)")
    p.add_argument("images", nargs="+", help="one image per camera, in the rig's camera order")
    p.add_argument("--method", choices=METHODS, default="best", help="centre estimator (default: best)")
    p.add_argument("--diameter", type=number(float, "a number of mm"), metavar="MM",
                   help="sphere diameter, mm (else measured from two views)")
    p.add_argument("--polarity", choices=("auto", "bright", "dark"), default="auto")
    p.add_argument("--min-radius", type=number(float, "a number of px"), default=8.0, metavar="PX",
                   help="smallest sphere image radius, px")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=run)

    r = sub.add_parser("render", help="render spheres as the rig's cameras see them (for trials and tests)")
    r.add_argument("rig", help="rig file (TOML)")
    r.add_argument("--sphere", action="append", required=True, metavar="X,Y,Z,D",
                   help="sphere centre (world, mm) and diameter (mm); repeatable")
    r.add_argument("--out", required=True, help="folder for <camera>.png")
    r.add_argument("--bits", type=int, choices=(8, 16), default=8)
    # A blur wider than a sphere's image only smears it; far wider takes minutes.
    r.add_argument("--blur", type=number(float, "a number of px", zero=True, high=MAX_BLUR_PX), default=0.9,
                   metavar="PX", help="optical blur sigma, px (default 0.9)")
    r.add_argument("--noise", type=number(float, "a number of DN", zero=True), default=2.0, metavar="DN",
                   help="read noise sigma, digital numbers (default 2)")
    r.add_argument("--dark", action="store_true", help="dark spheres on a bright background")
    r.add_argument("--seed", type=seed, default=0)
    r.set_defaults(func=run_render)


def _finite(values) -> list | None:
    out = [float(v) for v in np.ravel(values)]
    return None if not all(math.isfinite(v) for v in out) else out


def _pair(values: list | None) -> str:
    return "(      n/a,       n/a)" if values is None else f"({values[0]:9.3f}, {values[1]:9.3f})"


def run(args: argparse.Namespace) -> int:
    rig = load_rig(args.rig)
    if len(args.images) > len(rig):
        raise UserError(f"{len(args.images)} images given, but {args.rig} has {len(rig)} cameras")
    images = [read_image(path, cam) for path, cam in zip(args.images, rig.cameras)]
    frame = locate_spheres(rig, images, method=args.method, diameter_mm=args.diameter,
                           polarity=args.polarity, min_radius_px=args.min_radius)
    spheres = []
    for s in frame.spheres:
        spheres.append({
            "center_mm": _finite(s.centre_world_mm) if s.centre_world_mm is not None else None,
            "diameter_mm": s.diameter_mm,
            "reprojection_rms_px": s.reprojection_rms_px,
            "views": {name: {
                "center_px": _finite(v.fit.centre_px),
                "ellipse_center_px": _finite(v.ellipse_centre_px),
                "edge_points": len(v.edges),
                "inliers": v.fit.inlier_count,
            } for name, v in s.views.items()},
        })
    notes = list(frame.ambiguous)
    for cam, view in zip(rig.cameras, frame.per_view):
        notes += [f"{cam.name}: blob at ({r.centre_px[0]:.0f}, {r.centre_px[1]:.0f}) left out: {r.reason}"
                  for r in view.rejected]
    if args.json:
        out = {"spheres": spheres}
        if notes:
            out["notes"] = notes
        json.dump(out, sys.stdout)
        sys.stdout.write("\n")
        return 0
    if not spheres:
        print(f"no sphere found ({args.method} method, {len(images)} image(s))")
    for n, s in enumerate(spheres):
        c = s["center_mm"]
        where = "(no 3-D centre: one view needs --diameter)" if c is None else \
            f"centre {c[0]:10.4f} {c[1]:10.4f} {c[2]:10.4f} mm"
        dia = "" if s["diameter_mm"] is None else f"  diameter {s['diameter_mm']:.4f} mm"
        print(f"sphere {n}: {where}{dia}  reprojection rms {s['reprojection_rms_px']:.4f} px")
        for name, v in s["views"].items():
            print(f"  {name:>8}: centre {_pair(v['center_px'])} px  ellipse centre {_pair(v['ellipse_center_px'])} px  "
                  f"{v['inliers']}/{v['edge_points']} edge points")
    for note in notes:
        print(f"note: {note}")
    return 0


def run_render(args: argparse.Namespace) -> int:
    from probe.render import RenderSettings, Sphere, render_rig

    rig = load_rig(args.rig)
    spheres = []
    for text in args.sphere:
        try:
            x, y, z, d = (float(v) for v in text.split(","))
        except ValueError:
            raise UserError(f"--sphere {text!r}: expected X,Y,Z,D in mm") from None
        if not all(map(math.isfinite, (x, y, z, d))) or d <= 0:
            raise UserError(f"--sphere {text!r}: needs finite numbers and a positive diameter")
        if max(abs(x), abs(y), abs(z), d) > MAX_SCENE_MM:
            raise UserError(f"--sphere {text!r}: centre and diameter must be within {MAX_SCENE_MM:g} mm")
        for cam in rig.cameras:
            centre_cam = cam.to_cam(np.array([[x, y, z]]))[0]
            if np.linalg.norm(centre_cam) <= 0.5 * d:
                raise UserError(f"--sphere {text!r}: camera {cam.name!r} is inside the sphere")
            if centre_cam[2] <= 0:
                raise UserError(f"--sphere {text!r}: behind camera {cam.name!r}")
        spheres.append(Sphere(np.array([x, y, z]), d))
    settings = RenderSettings(bit_depth=args.bits, blur_sigma_px=args.blur, noise_dn=args.noise,
                              **({"background": 0.85, "foreground": 0.12} if args.dark else {}))
    rng = np.random.default_rng(args.seed)
    out = Path(args.out)
    for cam, rendering in zip(rig.cameras, render_rig(rig, spheres, settings=settings, rng=rng)):
        path = out / f"{cam.name}.png"
        write_image(path, rendering.image)
        for sphere, truth in zip(spheres, rendering.truths):
            print(f"{path}: sphere at {sphere.centre_world_mm.tolist()} mm: true centre image "
                  f"({truth.centre_px[0]:.4f}, {truth.centre_px[1]:.4f}) px, ellipse centre "
                  f"({truth.ellipse_centre_px[0]:.4f}, {truth.ellipse_centre_px[1]:.4f}) px")
    return 0
