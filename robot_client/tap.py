"""The acceptance tap: the robot's own copy of a few exact-ROI input pictures.

An end-to-end check of "the ROI is bit-exact from the robot's cameras to the physician's
exported frame" needs the pixels the robot's encoder was handed. With
``TELEMED_ROBOT_TAP_DIR`` set (:class:`robot_client.config.RobotSettings`'s ``tap_dir``;
off by default, and off in production: the files are pictures of the patient, PHI, written
unencrypted), the daemon keeps the first :data:`PER_CAMERA` pictures of each camera whose
ROI was coded exactly (the lossless layer) and writes them, once the visit's id is known, as

    TAP/VISIT_ID/camera-N/FRAMEINDEX.y4m

one-frame YUV4MPEG2 (4:2:0, the planes exactly; :func:`shared.codec.frames.to_y4m`), the
index being the unit's (the source's frame index: the manifests' ``index``, ``telemed
physician frame --index K``). Files are mode 0600, folders 0700. Taking a picture is a copy of
its planes (only until a camera has its :data:`PER_CAMERA`); writing is the caller's, off the
capture path (:meth:`Tap.write` in a thread of its own).
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

#: Exact pictures kept per camera and visit.
PER_CAMERA = 2

Planes = tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]


def _mkdir(path: Path) -> None:
    """``path`` and its missing parents, each made mode 0700 (whatever the umask)."""
    missing = []
    p = path
    while not p.exists():
        missing.append(p)
        p = p.parent
    for d in reversed(missing):
        d.mkdir(mode=0o700, exist_ok=True)
        os.chmod(d, 0o700)


class Tap:
    """One visit's tap.

    Parameters
    ----------
    root : Path
        The tap folder (``TELEMED_ROBOT_TAP_DIR``).
    fps : float
        The cameras' frame rate (the files' header).
    per_camera : int
        Exact pictures kept per camera.
    """

    def __init__(self, root: Path, fps: float, per_camera: int = PER_CAMERA) -> None:
        self.root = Path(root)
        self.fps = fps
        self.per_camera = per_camera
        self._lock = threading.Lock()
        self._taken: dict[int, int] = {}
        self._pending: list[tuple[int, int, Planes]] = []

    def wants(self, camera: int) -> bool:
        """Whether camera ``camera`` still has pictures to give (cheap; any thread)."""
        return self._taken.get(camera, 0) < self.per_camera

    @property
    def pending(self) -> bool:
        return bool(self._pending)

    def take(self, camera: int, index: int, planes: Planes) -> None:
        """Keep ``planes`` (the caller's copy, not touched afterwards) of camera ``camera``'s
        exact picture ``index``, unless the camera has its :attr:`per_camera` already."""
        with self._lock:
            if self._taken.get(camera, 0) >= self.per_camera:
                return
            self._taken[camera] = self._taken.get(camera, 0) + 1
            self._pending.append((camera, index, planes))

    def write(self, visit_id: str) -> list[Path]:
        """Write the pictures taken so far under ``root/visit_id`` (blocking: a thread's).

        A camera folder that already holds :attr:`per_camera` pictures (the daemon restarted
        mid-visit) gets no more. Returns the files written.
        """
        from shared.codec.frames import to_y4m

        with self._lock:
            pending, self._pending = self._pending, []
        written = []
        for camera, index, planes in pending:
            folder = self.root / visit_id / f"camera-{camera}"
            _mkdir(folder)
            if len(list(folder.glob("*.y4m"))) >= self.per_camera:
                continue
            path = folder / f"{index}.y4m"
            tmp = folder / f".{index}.y4m.part"
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            with os.fdopen(fd, "wb") as fh:
                fh.write(to_y4m(list(planes), self.fps))
            os.chmod(tmp, 0o600)
            os.replace(tmp, path)
            written.append(path)
        return written
