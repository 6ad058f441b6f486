"""The `spherecmm` command: one sub-command per job, errors as one line."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

from measure.errors import UserError

# Modules that each add one top-level sub-command through ``register(subparsers)``.
COMMAND_MODULES = (
    "measure.cmd_locate",
    "measure.cmd_track",
    "measure.cmd_paper",
    "measure.cmd_stage",
    "measure.cmd_bench",
    "measure.cmd_verify",
    "measure.cmd_demo",
    "measure.cmd_session",
    "measure.cmd_review",
)
# Modules that each add one ``spherecmm calibrate <what>`` through ``register(subparsers)``.
CALIBRATE_MODULES = (
    "calibration.cmd_cameras",
    "calibration.cmd_probe",
    "calibration.cmd_tip",
)


def _present(name: str):
    try:
        return importlib.import_module(name)
    except ModuleNotFoundError as exc:
        if exc.name == name:
            return None
        raise


class _Parser(argparse.ArgumentParser):
    """argparse, its errors one line (the usage is what ``--help`` is for); sub-commands' parsers
    are of this class too."""

    def error(self, message: str):
        self.exit(2, f"spherecmm: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="spherecmm",
        description="Hand-held spherical-probe optical CMM.",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log progress and details")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMAND_MODULES:
        module = _present(name)
        if module is not None:
            module.register(sub)
    calibrate = sub.add_parser("calibrate", help="calibrate the cameras, the probe or the tip")
    calibrate_sub = calibrate.add_subparsers(dest="what", metavar="WHAT", required=True)
    for name in CALIBRATE_MODULES:
        module = _present(name)
        if module is not None:
            module.register(calibrate_sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a usage error already said in one line
        return int(exc.code or 0)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
    )
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"spherecmm: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("spherecmm: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    sys.exit(main())
