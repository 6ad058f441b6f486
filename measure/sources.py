"""Where synchronised frames come from: a recorded sequence on disk (and, in sessions, live or simulated rigs)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np

from calibration.rig import Rig
from measure.errors import UserError
from measure.images import read_image

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".bmp", ".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class Frame:
    """One synchronised set of images, one per camera in rig order."""

    index: int
    timestamp_s: float
    images: tuple[np.ndarray, ...]
    names: tuple[str, ...] = ()


class SequenceSource:
    """A recorded sequence: one sub-folder per camera, named as in the rig, images sorted by name.

    Every camera folder must hold the same number of images; frame ``n`` is the
    ``n``-th image of each, by name.
    """

    def __init__(self, folder: str | Path, rig: Rig):
        self.folder = Path(folder)
        self.rig = rig
        if not self.folder.is_dir():
            raise UserError(f"{self.folder}: no such sequence folder")
        self.paths: list[list[Path]] = []
        for cam in rig.cameras:
            sub = self.folder / cam.name
            if not sub.is_dir():
                raise UserError(f"{self.folder}: no folder {cam.name!r} for camera {cam.name!r}")
            files = sorted(p for p in sub.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not files:
                raise UserError(f"{sub}: no images")
            self.paths.append(files)
        counts = {len(p) for p in self.paths}
        if len(counts) != 1:
            detail = ", ".join(f"{cam.name}: {len(p)}" for cam, p in zip(rig.cameras, self.paths))
            raise UserError(f"{self.folder}: cameras have different numbers of images ({detail})")

    def __len__(self) -> int:
        return len(self.paths[0])

    def __iter__(self) -> Iterator[Frame]:
        for n in range(len(self)):
            paths = [p[n] for p in self.paths]
            images = tuple(read_image(path, cam) for path, cam in zip(paths, self.rig.cameras))
            yield Frame(index=n, timestamp_s=time.time(), images=images, names=tuple(p.name for p in paths))
