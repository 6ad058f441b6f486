"""Where synchronised frames come from: a recorded sequence, the simulated rig, live cameras.

Every source is an iterable of `Frame` (one image per camera of the rig, in rig order) with a
frame number and a capture timestamp, so that a session runs the same on all of them:

- `SequenceSource` (``seq:DIR``): a recorded sequence on disk, one sub-folder per camera;
- `SimSource` (``sim``): the built-in simulated rig rendering the probe along a scripted probing
  path over the simulated part (`measure.part`); its frames carry the scripted touch (feature
  label and kind), so that a simulated session can label its points itself;
- `CameraSource` (``camera:0,1``): live cameras through OpenCV's ``VideoCapture``. It is thin and
  untested here (no cameras on the build machines): grab every camera, then retrieve, convert to
  grey and check the size against the rig. Real hardware triggering is the camera driver's job.

`open_source` turns the ``--source`` text into one of them. ``wall_clock`` tells whether
``timestamp_s`` is seconds since the epoch (live and recorded) or simulated seconds from the
start.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Iterator

import numpy as np

from calibration.rig import Rig
from measure.errors import UserError
from measure.images import quiet_stderr, read_image
from probe.shared import SharedPool

if TYPE_CHECKING:
    from calibration.probe_file import ProbeGeometry
    from measure.part import ProbingScript, Touch
    from probe.render import RenderSettings

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".pgm", ".bmp", ".jpg", ".jpeg")


@dataclass(frozen=True, eq=False)
class Frame:
    """One synchronised set of images, one per camera in rig order.

    ``touch`` is the scripted contact of a simulated frame (None elsewhere and between
    touches); ``world_from_probe_true`` the simulated frame's true pose.
    """

    index: int
    timestamp_s: float
    images: tuple[np.ndarray, ...]
    names: tuple[str, ...] = ()
    touch: "Touch | None" = None
    world_from_probe_true: np.ndarray | None = None


class SequenceSource:
    """A recorded sequence: one sub-folder per camera, named as in the rig, images sorted by name.

    Every camera folder must hold the same number of images; frame ``n`` is the
    ``n``-th image of each, by name. Timestamps are the wall-clock time each frame is read.
    """

    wall_clock = True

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


class SimSource:
    """The simulated rig: the probe rendered along a scripted probing path.

    Frame ``n`` is captured at ``n / script.frame_rate_hz`` simulated seconds. Consecutive
    frames with the same pose (a hold) share one noise-free rendering and differ only in their
    read noise, drawn from ``rng``, so a hold costs little more than tracking it.

    Parameters
    ----------
    rig : Rig
        The cameras to simulate.
    probe : ProbeGeometry
    script : ProbingScript
        The path (`measure.part.probing_script`).
    rng : numpy.random.Generator
        Source of the image noise.
    settings : RenderSettings, optional
        Levels, blur and noise (8-bit output).
    loop : bool
        Start the path again after its end (frame numbers and times keep counting).
    """

    wall_clock = False

    def __init__(self, rig: Rig, probe: "ProbeGeometry", script: "ProbingScript", *, rng: np.random.Generator,
                 settings: "RenderSettings | None" = None, loop: bool = False):
        from probe.render import RenderSettings

        self.rig = rig
        self.probe = probe
        self.script = script
        self.rng = rng
        self.settings = settings or RenderSettings()
        if self.settings.bit_depth != 8:
            raise ValueError("SimSource renders 8-bit images")
        self.loop = loop

    def __len__(self) -> int:
        return len(self.script)

    def _clean(self, world_from_probe: np.ndarray) -> list[np.ndarray]:
        from measure.simulate import render_probe

        # Noise-free at 16 bit: the 8-bit level is value / 257, to well under 0.01 DN.
        clean = dataclasses.replace(self.settings, bit_depth=16, noise_dn=0.0)
        return [img.astype(np.float32) / np.float32(257.0)
                for img in render_probe(self.rig, self.probe, world_from_probe, settings=clean)]

    def _noisy(self, clean: list[np.ndarray]) -> tuple[np.ndarray, ...]:
        out = []
        for img in clean:
            noisy = img + self.rng.standard_normal(img.shape, dtype=np.float32) * np.float32(self.settings.noise_dn)
            out.append(np.clip(np.rint(noisy), 0, 255).astype(np.uint8))
        return tuple(out)

    def __iter__(self) -> Iterator[Frame]:
        n = 0
        period = 1.0 / self.script.frame_rate_hz
        while True:
            last_pose, clean = None, None
            for step in self.script.frames:
                if last_pose is None or not np.array_equal(step.world_from_probe, last_pose):
                    clean = self._clean(step.world_from_probe)
                    last_pose = step.world_from_probe
                yield Frame(index=n, timestamp_s=n * period, images=self._noisy(clean),
                            names=tuple(f"sim{n:05d}" for _ in self.rig.cameras), touch=step.touch,
                            world_from_probe_true=step.world_from_probe)
                n += 1
            if not self.loop:
                return


class CameraSource:
    """Live cameras through OpenCV ``VideoCapture``, one device index per rig camera (rig order).

    Untestable on machines without cameras, and kept thin: each frame grabs every camera first
    (so the exposures are as close in time as USB allows), then retrieves, converts to 8-bit
    grey and checks the size against the rig. Timestamps are the wall-clock time of the grab.
    For metrology, cameras should be hardware-triggered; this source does not configure that.
    The grey images are written into shared memory (`probe.shared.SharedPool`), where the
    tracker's view processes read them without the copy any other image costs them.
    """

    wall_clock = True

    def __init__(self, devices: list[int], rig: Rig):
        import cv2

        if len(devices) != len(rig):
            raise UserError(f"camera source: {len(devices)} devices given for a rig of {len(rig)} cameras")
        self.rig = rig
        self._captures = []
        for dev, cam in zip(devices, rig.cameras):
            # The back-ends' own warnings on a missing device would come before the one line below.
            with quiet_stderr():
                cap = cv2.VideoCapture(dev)
            if not cap.isOpened():
                self.close()
                raise UserError(f"camera {dev} (for {cam.name!r}): cannot be opened")
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, cam.width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cam.height)
            self._captures.append(cap)
        self._pool = SharedPool()

    def __iter__(self) -> Iterator[Frame]:
        import cv2

        n = 0
        try:
            while True:
                stamp = time.time()
                if not all(cap.grab() for cap in self._captures):
                    log.warning("a camera stopped delivering frames")
                    return
                images = []
                for cap, cam in zip(self._captures, self.rig.cameras):
                    ok, raw = cap.retrieve()
                    if not ok:
                        return
                    if raw.shape[:2] != (cam.height, cam.width):
                        raise UserError(f"camera {cam.name!r} delivers {raw.shape[1]}x{raw.shape[0]} px, "
                                        f"the rig says {cam.width}x{cam.height}")
                    image = self._pool.take((cam.height, cam.width), raw.dtype)
                    if raw.ndim == 3:
                        cv2.cvtColor(raw, cv2.COLOR_BGR2GRAY, dst=image)
                    else:
                        np.copyto(image, raw)
                    images.append(image)
                yield Frame(index=n, timestamp_s=stamp, images=tuple(images))
                n += 1
        finally:
            self.close()

    def close(self) -> None:
        for cap in self._captures:
            cap.release()
        self._captures = []


def open_source(spec: str, rig: Rig, probe: "ProbeGeometry", *, rng: np.random.Generator,
                loop_sim: bool = False):
    """The frame source named by ``--source``: ``sim``, ``seq:DIR`` or ``camera:0,1``.

    ``sim`` probes the demo part (`measure.part.demo_part`) placed in front of ``rig``.
    """
    if spec == "sim":
        from measure.part import demo_part, demo_touches, probing_script

        part = demo_part(rig, probe)
        try:
            script = probing_script(rig, probe, demo_touches(part, probe.tip_diameter_mm / 2), rng=rng)
        except ValueError as exc:
            raise UserError(f"--source sim: the simulated part is out of this rig's view ({exc})") from None
        return SimSource(rig, probe, script, rng=rng, loop=loop_sim)
    if spec.startswith("seq:"):
        if not spec[4:]:
            raise UserError("--source seq:DIR needs a folder")
        return SequenceSource(spec[4:], rig)
    if spec.startswith("camera:"):
        return camera_source(spec, rig)
    raise UserError(f"--source {spec!r}: expected sim, seq:DIR or camera:0,1")


def camera_source(spec: str, rig: Rig) -> "CameraSource":
    """The live cameras of ``--source camera:I,J`` (OpenCV device numbers, rig order)."""
    try:
        devices = [int(t) for t in spec[len("camera:"):].split(",")]
    except ValueError:
        raise UserError(f"--source {spec!r}: expected camera:INDEX,INDEX (OpenCV device numbers)") from None
    return CameraSource(devices, rig)
