"""Errors that reach the user as one line, never as a traceback."""

from __future__ import annotations

from pathlib import Path


class UserError(Exception):
    """Bad input from the user: a file, a key or a value; the message names it."""


class ConfigError(UserError):
    """A configuration file that cannot be used as it is."""


def output_folder(path, what: str = "") -> Path:
    """The folder ``path``, made (with its parents) when missing; a `UserError` naming it when it
    cannot be (a file of that name, a parent that is a file, no permission). ``what`` (an option
    such as ``--out``) goes before the path in the message."""
    path = Path(path)
    where = f"{what} {path}" if what else str(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except FileExistsError:
        raise UserError(f"{where}: exists and is not a folder") from None
    except OSError as exc:
        raise UserError(f"{where}: cannot be made: {exc.strerror}") from None
    return path


def writable_file(path, what: str = "") -> Path:
    """``path`` when a file may be written there: its folder exists and it is not a folder; else a
    `UserError` naming it (checked before long work whose result it is to hold)."""
    path = Path(path)
    where = f"{what} {path}" if what else str(path)
    if path.is_dir():
        raise UserError(f"{where}: is a folder, not a file")
    if not path.parent.is_dir():
        raise UserError(f"{where}: its folder {path.parent} does not exist")
    return path
