"""Camera sources: the simulated rig, recorded files, live V4L2 cameras, behind one interface.

Every source hands out *sets*: one :class:`Picture` per camera, all of the same source frame
index, paced at the source's frame rate in real time. Pictures are 4:2:0 planes in BT.601
limited range (the colour convention of OpenCV's ``I420`` conversions and of
:func:`shared.codec.composite.image_planes`), stamped with the robot's clock at capture.

Sources
-------
``"sim"`` (:class:`SimSource`)
    The simulated patient of :mod:`shared.sim` seen by the cross rig's four calibrated
    cameras, 640x480 (the rig's own calibration) at 15 frames/s. Ray casting costs
    ~0.3-1 s per 640x480 view on this 2-core machine (4x that with 2x2 supersampling), far
    from real time, so the views are rendered *once* (skin reflectance and the laser's
    irradiance, linear light, per camera; ~1.3-4 s for the four, by load) and each frame is
    derived from them exactly for the plane skin: breathing translates the skin along the
    rig's z axis, which maps every camera's base image to the moved one by a homography
    (the laser spot, which stays on the beam, by another), followed by the exposure's
    gamma, fresh sensor noise and 4:2:0 conversion. Measured: ~1.6 ms per photograph view,
    ~12 ms per measurement view; the distance measured on these frames is within 0.3 mm of
    the truth. Every ``laser_every``-th frame is a measurement slot (short exposure, the
    spot visible), where the laser fires unless the interlock (``laser_gate``) says no. The
    rig moves along its z axis (:meth:`SimSource.move_rig`, the positioning's base): the
    same homographies map the base views to the moved rig's; after a move of more than
    :data:`RERENDER_MM` the next visit frame renders the base views again (exact there).
``FOLDER`` (:class:`FolderSource`)
    ``RIG.json`` and ``camera-1.*`` .. ``camera-N.*`` (one per rig camera; y4m read natively,
    anything else through FFmpeg). Progressive 4:2:0 frames go out untouched; interlaced
    y4m (``It``/``Ib``) is de-interlaced (bob, twice the rate; motion-adaptive unless
    ``TELEMED_ROBOT_DEINTERLACE`` names another method). Recorded
    rig videos show the laser spot throughout, so every frame is a measurement frame.
``"v4l2:/dev/video0,/dev/video2,..."`` (:class:`V4L2Source`)
    One ``cv2.VideoCapture`` per device, BGR converted to 4:2:0, stamped at capture.

Denoise: :class:`PictureDenoiser` (``TELEMED_ROBOT_DENOISE=temporal``; off by default) is
the optional stage the daemon runs on every set after the source's de-interlacing; with it
on, the exact ROI is exact with respect to the denoised picture.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError
from shared.vision import y4m
from shared.vision.deinterlace import DEFAULT_METHOD, Deinterlacer, FieldOrder, check_method
from shared.vision.rig import Rig

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]
F64 = NDArray[np.float64]
Planes = tuple[U8, U8, U8]

#: BT.601 limited range, R'G'B' levels (0..255) to Y'CbCr, rows Y, Cb, Cr (OpenCV's I420).
BT601 = np.array(
    [
        [0.256788, 0.504129, 0.097906],
        [-0.148223, -0.290993, 0.439216],
        [0.439216, -0.367788, -0.071427],
    ]
)
BT601_OFFSET = np.array([16.0, 128.0, 128.0])


@dataclass(frozen=True, slots=True)
class Picture:
    """One camera's picture of one moment.

    Attributes
    ----------
    planes : (Y, U, V) tuple of uint8 arrays
        4:2:0, BT.601 limited range: Y (h, w), U and V (h/2, w/2).
    captured_at : float
        Robot clock at capture, Unix seconds.
    camera : int
        1..4 (RIG.json's camera order).
    index : int
        Source frame index: frame k of a file is k (of the de-interlaced output for
        interlaced files); the simulator and live devices count captured frames from 0.
    laser_on : bool
        A measurement frame (short exposure, laser spot visible).
    """

    planes: Planes
    captured_at: float
    camera: int
    index: int
    laser_on: bool

    @property
    def width(self) -> int:
        return int(self.planes[0].shape[1])

    @property
    def height(self) -> int:
        return int(self.planes[0].shape[0])

    def bgr(self) -> U8:
        """The picture as an (h, w, 3) uint8 BGR image (OpenCV's I420 to BGR)."""
        return planes_to_bgr(self.planes)


class FrameSource(Protocol):
    """What the daemon reads cameras through.

    Attributes
    ----------
    fps : float
        Sets per second the source delivers.
    width, height : int
        Picture size, pixels (all cameras alike).
    cameras : int
        Pictures per set.
    rig : dict
        RIG.json content the pictures belong to (for distance measurement).
    """

    fps: float
    width: int
    height: int
    cameras: int
    rig: dict[str, Any]

    async def read(self) -> list[Picture] | None:
        """The next set (one picture per camera, one index), paced at ``fps`` in real time;
        ``None`` at the end."""
        ...

    async def aclose(self) -> None:
        """Release the files or devices."""
        ...


# ---------------------------------------------------------------------------- colour


def planes_to_bgr(planes: Planes | list[U8]) -> U8:
    """(h, w, 3) uint8 BGR of 4:2:0 planes (BT.601 limited range)."""
    y, u, v = planes
    h, w = y.shape
    i420 = np.concatenate([np.ravel(y), np.ravel(u), np.ravel(v)]).reshape(h * 3 // 2, w)
    return np.asarray(cv2.cvtColor(i420, cv2.COLOR_YUV2BGR_I420), np.uint8)


def bgr_to_planes(image: U8) -> Planes:
    """4:2:0 planes (BT.601 limited range) of an even-sized (h, w, 3) uint8 BGR image."""
    h, w = image.shape[:2]
    i420 = np.asarray(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_BGR2YUV_I420))
    n = (h // 2) * (w // 2)
    rest = np.asarray(i420[h:], np.uint8).ravel()
    y: U8 = np.ascontiguousarray(i420[:h], np.uint8)
    u: U8 = rest[:n].reshape(h // 2, w // 2).copy()
    v: U8 = rest[n:].reshape(h // 2, w // 2).copy()
    return y, u, v


def _levels_to_yuv(levels: F32) -> tuple[F32, F32, F32]:
    """Float Y (h, w) and chroma (h/2, w/2) of (h, w, 3) BGR levels 0..255 (2x2 mean)."""
    bgr_matrix = np.concatenate([BT601[:, ::-1], BT601_OFFSET[:, None]], axis=1)
    yuv = cv2.transform(np.ascontiguousarray(levels, np.float32), bgr_matrix)
    h, w = levels.shape[:2]
    y, u, v = cv2.split(yuv)
    u = cv2.resize(u, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    v = cv2.resize(v, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    return np.asarray(y, np.float32), np.asarray(u, np.float32), np.asarray(v, np.float32)


def _to_u8(plane: F32) -> U8:
    """Round and clip float levels to uint8 (OpenCV saturating conversion)."""
    return np.asarray(cv2.convertScaleAbs(plane), np.uint8)


# ---------------------------------------------------------------------------- pacing


class _Pacer:
    """Real-time pacing on the source's own clock: set k is captured ``k / fps`` after the
    first read, like a camera's frame clock.

    A consumer that falls behind gets the late sets at once until it has caught up (a
    camera's buffer); one more than ``slack_s`` late restarts the clock from now instead
    of bursting.
    """

    def __init__(self, fps: float, realtime: bool, slack_s: float = 1.0) -> None:
        self.period = 1.0 / fps
        self.realtime = realtime
        self.slack_s = slack_s
        self._origin: float | None = None
        self._count = 0

    async def wait(self) -> float:
        """Wait for the next set's capture moment; its time stamp (Unix seconds)."""
        if not self.realtime:
            return time.time()
        now = time.monotonic()
        if self._origin is None:
            self._origin = now
        due = self._origin + self._count * self.period
        if due > now:
            await asyncio.sleep(due - now)
        elif now - due > max(self.slack_s, self.period):
            self._origin = now - self._count * self.period
            due = now
        self._count += 1
        return time.time() - (time.monotonic() - due)


# ---------------------------------------------------------------------------- simulator


def sim_rig(width: int = 640, height: int = 480) -> dict[str, Any]:
    """The simulated cross rig's RIG.json for pictures of ``width`` x ``height``.

    640x480 is :class:`shared.sim.cross.CrossRig` as it is; other sizes scale its focal
    length by ``width / 640`` and put the principal point at the picture's centre.
    """
    from shared.sim.cross import CrossRig

    rig = CrossRig().rig_json()
    s = width / 640.0
    for cam in rig["cameras"]:
        k = np.asarray(cam["camera_matrix"], np.float64)
        if (width, height) != (640, 480):
            k[0, 0] *= s
            k[1, 1] *= s
            k[0, 2], k[1, 2] = width / 2.0, height / 2.0
        cam["camera_matrix"] = k.tolist()
        cam["image_size"] = [width, height]
    return rig


@dataclass
class _SimView:
    """One camera's base renders and its plane-to-image map (pinhole part)."""

    camera_matrix: F64
    dist_coeffs: F64
    rotation: F64
    translation: F64
    skin: F32  # (h, w, 3) linear BGR reflectance
    laser: F32  # (h, w, 3) linear BGR laser irradiance at t = 0
    photo: tuple[F32, F32, F32]  # noise-free photo exposure, float Y, U, V levels
    wound_mask: NDArray[np.bool_]
    noise: tuple[F32, F32, F32]  # noise banks, larger than the planes


#: The simulator renders its base views again when the rig moved further than this (mm).
RERENDER_MM = 25.0


class SimSource:
    """The simulated rig filming the simulated patient (see the module docstring).

    Parameters
    ----------
    visit_seconds : float
        Length of the visit; ``round(visit_seconds * fps)`` sets, then ``None``.
    fps : float
        Sets per second.
    width, height : int
        Picture size (even); the rig's calibration follows (:func:`sim_rig`).
    laser_every : int
        Every ``laser_every``-th frame (indices ``laser_every - 1``, ``2 laser_every - 1``,
        ...) is a measurement frame; frame 0 is a photograph.
    patient : shared.sim.scene.Patient, optional
        The scene (a plane: the cheap animation is exact for planes only). Default: skin
        600 mm from the laser, slightly tilted, breathing 2 mm every 4 s.
    supersample : int
        Ray-casting samples per pixel along each axis for the base renders (1: start in
        ~1-4 s; 2 smooths the skin's pores, which alias at 640x480, for ~4x the start-up).
    seed : int
        Sensor noise.
    healing_day : float, optional
        The patient's wound that many days into its healing
        (:func:`shared.sim.scene.healing`: smaller, its periwound skin less red); None:
        the scene's wound as it is.
    realtime : bool
        Pace sets at ``fps`` (``False``: as fast as they render, for tests and batch work).
        Sets are stamped with their moment on the source's frame clock; a consumer up to
        1 s behind catches up.

    Attributes
    ----------
    truth : dict
        Ground truth of the last set read (before the first read: of frame 0):
        ``distance_mm`` (laser to skin along the beam), ``wound_area_mm2`` (true skin
        area), ``index``, ``time_s`` (scene time), ``spot_px`` (per camera, the spot's true
        pixel).
    wound_masks : list of (h, w) bool arrays
        The wound at each camera's pixel centres in the base views (after the first read).
    laser_gate : callable or None
        Asked at each measurement slot whether the laser fires (the positioning's
        interlock); None: always.
    offset_mm : float
        How far the rig moved back from where it stood at the start (positive: the skin is
        further away), mm.
    """

    def __init__(
        self,
        *,
        visit_seconds: float = 30.0,
        fps: float = 15.0,
        width: int = 640,
        height: int = 480,
        laser_every: int = 10,
        patient: Any = None,
        supersample: int = 1,
        seed: int = 0,
        realtime: bool = True,
        healing_day: float | None = None,
    ) -> None:
        from shared.sim.scene import Patient, healing

        if width % 2 or height % 2 or width < 16 or height < 16:
            raise InputError(
                f"simulated pictures must be even-sized, at least 16x16: {width}x{height}"
            )
        if not (fps > 0 and math.isfinite(fps)) or visit_seconds < 0 or laser_every < 1:
            raise InputError("the simulator needs fps > 0, visit_seconds >= 0, laser_every >= 1")
        self.patient = patient or Patient(
            shape="plane", distance_mm=600.0, tilt_deg=(6.0, -4.0), breathing_mm=2.0
        )
        if self.patient.shape != "plane":
            raise InputError("the simulated source animates plane skin only")
        if healing_day is not None:
            if not (math.isfinite(healing_day) and healing_day >= 0):
                raise InputError(f"the healing day must be >= 0, not {healing_day}")
            wound = healing(healing_day, self.patient.wound)
            self.patient = dataclasses.replace(self.patient, wound=wound)
        self.fps, self.width, self.height = float(fps), width, height
        self.rig = sim_rig(width, height)
        self.cameras = len(self.rig["cameras"])
        self.laser_every = laser_every
        self.frames = round(visit_seconds * fps)
        self.supersample = supersample
        self.wound_masks: list[NDArray[np.bool_]] = []
        self._seed = seed
        self._rng = np.random.default_rng(seed)
        self._views: list[_SimView] = []
        self._beam = np.asarray(self.rig["laser"]["direction"], np.float64)
        self._beam /= np.linalg.norm(self._beam)
        self._pacer = _Pacer(self.fps, realtime)
        self._next = 0
        self._closed = False
        self.laser_gate: Callable[[], bool] | None = None
        self.offset_mm = 0.0
        self._rendered_mm = 0.0  # the offset the base views were rendered at
        self._preview_count = 0
        self.truth: dict[str, Any] | None = self._truth(0, [])
        #: The text of the wristband code the nurse holds up to camera 1 at the bedside
        #: (:meth:`bedside_view`); None: no code in view.
        self.wristband: str | None = None

    # -- scene geometry

    def _surface(self, time_s: float, offset_mm: float) -> Any:
        """The skin at ``time_s`` seen from the rig moved back by ``offset_mm``."""
        if offset_mm == 0.0:
            return self.patient.surface(time_s)
        moved = dataclasses.replace(self.patient, distance_mm=self.patient.distance_mm + offset_mm)
        return moved.surface(time_s)

    def _spot(
        self, time_s: float, offset_mm: float | None = None
    ) -> tuple[float, tuple[float, float]]:
        """(distance along the beam, mm; the spot's surface (u, v), mm) at ``time_s``, the
        rig at ``offset_mm`` (default: where it is now)."""
        offset = self.offset_mm if offset_mm is None else offset_mm
        s, u, v = self._surface(time_s, offset).intersect(np.zeros(3), self._beam[None])
        if np.isnan(s[0]):
            raise InputError("the laser misses the simulated skin")
        return float(s[0]), (float(u[0]), float(v[0]))

    def _truth(self, index: int, spots: list[tuple[float, float]]) -> dict[str, Any]:
        t = index / self.fps
        return {
            "index": index,
            "time_s": t,
            "distance_mm": self._spot(t)[0],
            "wound_area_mm2": float(self.patient.wound.area_mm2),
            "spot_px": [list(p) for p in spots],
        }

    @staticmethod
    def _project(view: _SimView, point: F64) -> tuple[float, float]:
        """Pixel (x, y) of a (1, 3) rig-frame point in ``view`` (with lens distortion)."""
        rvec = cv2.Rodrigues(view.rotation)[0]
        px = cv2.projectPoints(
            point.reshape(1, 1, 3), rvec, view.translation, view.camera_matrix, view.dist_coeffs
        )[0].reshape(2)
        return float(px[0]), float(px[1])

    def _homography(self, view: _SimView, time_s: float, offset_mm: float) -> F64:
        """Surface (u, v, 1) mm to pinhole pixels of ``view`` at ``time_s``, the rig at
        ``offset_mm``, (3, 3)."""
        from shared.sim.render import Plane

        plane = self._surface(time_s, offset_mm)
        assert isinstance(plane, Plane)
        r, t = view.rotation, view.translation
        cols = np.stack([r @ plane.u_axis, r @ plane.v_axis, r @ plane.origin + t], axis=1)
        return np.asarray(view.camera_matrix @ cols, np.float64)

    # -- rendering

    def _prepare(self) -> None:
        """Ray-cast each camera's base views, once (two cameras at a time: NumPy releases
        the GIL in the large array operations)."""
        from concurrent.futures import ThreadPoolExecutor

        self._rendered_mm = self.offset_mm
        with ThreadPoolExecutor(max_workers=2) as pool:
            views = list(pool.map(self._base_view, self.rig["cameras"]))
        for view in views:
            view.noise = self._noise_banks(64)  # in camera order: deterministic
        self._views = views
        self.wound_masks = [v.wound_mask for v in views]

    def _base_view(self, c: dict[str, Any]) -> _SimView:
        from shared.sim.render import Camera, render
        from shared.sim.scene import PHOTO, SKIN

        surface = self._surface(0.0, self._rendered_mm)
        _, spot_uv = self._spot(0.0, self._rendered_mm)
        cam = Camera(
            np.asarray(c["camera_matrix"], np.float64),
            np.asarray(c["dist_coeffs"], np.float64),
            np.asarray(c["R"], np.float64),
            np.asarray(c["t"], np.float64),
            (self.width, self.height),
        )

        def glow(u: F64, v: F64) -> F64:
            return np.asarray(self.patient.laser(u, v, spot_uv), np.float64)

        skin = render(cam, surface, self.patient.colour, self.supersample, background=0.0)
        laser = render(cam, surface, glow, self.supersample, background=0.0)
        hit = ~np.isnan(skin.u)
        tissue = np.full(skin.u.shape, -1, np.int8)
        tissue[hit] = self.patient.wound.tissue(skin.u[hit], skin.v[hit])
        skin_f = np.asarray(skin.image, np.float32)
        empty = np.zeros((0, 0), np.float32)
        return _SimView(
            cam.camera_matrix,
            cam.dist_coeffs,
            cam.rotation,
            cam.translation,
            skin_f,
            np.asarray(laser.image, np.float32),
            _levels_to_yuv(_expose(skin_f, None, PHOTO)),
            tissue > SKIN,
            (empty, empty, empty),
        )

    def _noise_banks(self, pad: int) -> tuple[F32, F32, F32]:
        """Gaussian noise fields, ``pad`` larger than each plane: the sensor's noise (std
        :attr:`Exposure.noise_levels` per BGR channel) as it shows in Y and in 2x2-averaged
        chroma."""
        from shared.sim.scene import PHOTO

        sigma = PHOTO.noise_levels
        h, w = self.height, self.width
        out = []
        for i, (ph, pw) in enumerate(((h, w), (h // 2, w // 2), (h // 2, w // 2))):
            std = sigma * float(np.linalg.norm(BT601[i])) / (1.0 if i == 0 else 2.0)
            bank = self._rng.standard_normal((ph + pad, pw + pad), dtype=np.float32)
            out.append(np.asarray(bank * np.float32(std), np.float32))
        return out[0], out[1], out[2]

    def _noise(self, bank: F32, shape: tuple[int, int]) -> F32:
        oy = int(self._rng.integers(0, bank.shape[0] - shape[0] + 1))
        ox = int(self._rng.integers(0, bank.shape[1] - shape[1] + 1))
        return bank[oy : oy + shape[0], ox : ox + shape[1]]

    def _render(
        self, index: int, captured_at: float, *, time_s: float | None = None, slot: bool = False
    ) -> tuple[list[Picture], list[Any]]:
        """Set ``index`` at scene time ``time_s`` (default ``index / fps``); ``slot``: a
        measurement slot whatever the index."""
        from shared.sim.scene import MEASUREMENT

        t = index / self.fps if time_s is None else time_s
        slot = slot or index % self.laser_every == self.laser_every - 1
        gate = self.laser_gate
        laser_on = slot and (gate is None or gate())
        _, uv_t = self._spot(t)
        _, uv_0 = self._spot(0.0, self._rendered_mm)
        shift = np.array([[1.0, 0, uv_0[0] - uv_t[0]], [0, 1.0, uv_0[1] - uv_t[1]], [0, 0, 1.0]])
        size = (self.width, self.height)
        chroma = np.array([[0.5, 0, -0.25], [0, 0.5, -0.25], [0, 0, 1.0]])
        plane = self._surface(t, self.offset_mm)
        spot_t = plane.point(np.array([uv_t[0]]), np.array([uv_t[1]]))
        pictures, spots = [], []
        for cam, view in enumerate(self._views, start=1):
            h0 = self._homography(view, 0.0, self._rendered_mm)
            ht = self._homography(view, t, self.offset_mm)
            back = h0 @ np.linalg.inv(ht)  # moved picture's pixel -> base picture's pixel
            if laser_on:
                skin = _warp(view.skin, back, size)
                laser = _warp(view.laser, h0 @ shift @ np.linalg.inv(ht), size)
                levels = _expose(skin, laser, MEASUREMENT)
                floats = _levels_to_yuv(levels)
            else:
                cback = chroma @ back @ np.linalg.inv(chroma)
                csize = (self.width // 2, self.height // 2)
                floats = (
                    _warp(view.photo[0], back, size),
                    _warp(view.photo[1], cback, csize),
                    _warp(view.photo[2], cback, csize),
                )
            y, u, v = (
                _to_u8(np.asarray(cv2.add(f, self._noise(bank, f.shape[:2])), np.float32))
                for f, bank in zip(floats, view.noise, strict=True)
            )
            pictures.append(Picture((y, u, v), captured_at, cam, index, laser_on))
            spots.append(self._project(view, spot_t))
        return pictures, spots

    def frame(self, index: int, captured_at: float | None = None) -> list[Picture]:
        """Set ``index`` at once, unpaced (synchronous; renders the base views if needed,
        or again when the rig moved further than :data:`RERENDER_MM` since)."""
        if not self._views or abs(self.offset_mm - self._rendered_mm) > RERENDER_MM:
            self._prepare()
        pictures, spots = self._render(index, time.time() if captured_at is None else captured_at)
        self.truth = self._truth(index, spots)
        return pictures

    def preview(self) -> list[Picture]:
        """A measurement set outside the visit's frames (index -1, nothing counted): what
        the positioning looks at before capture (synchronous). The laser fires as at any
        measurement slot (``laser_gate`` permitting); the base views are warped to the
        moved rig, not rendered again."""
        if not self._views:
            self._prepare()
        t = self._preview_count / self.fps
        self._preview_count += 1
        pictures, spots = self._render(-1, time.time(), time_s=t, slot=True)
        self.truth = {**self._truth(0, spots), "index": -1, "time_s": t,
                      "distance_mm": self._spot(t)[0]}  # fmt: skip
        return pictures

    def bedside_view(self) -> list[Picture]:
        """What the cameras see at the bedside before capture, outside the visit's frames
        (index -1, laser off, nothing counted): with :attr:`wristband` set, its QR code in
        camera 1's picture (synchronous)."""
        from shared.sim.wristband import show_on_planes

        if not self._views or abs(self.offset_mm - self._rendered_mm) > RERENDER_MM:
            self._prepare()
        pictures, _ = self._render(0, time.time(), time_s=0.0)  # index 0: a photograph
        out = [dataclasses.replace(p, index=-1) for p in pictures]
        if self.wristband:
            module = max(2, min(self.width, self.height) // 120)
            planes = show_on_planes(out[0].planes, self.wristband, module)
            out[0] = dataclasses.replace(out[0], planes=planes)
        return out

    def truth_distance(self, time_s: float = 0.0) -> float:
        """The true laser-to-skin distance along the beam at scene time ``time_s`` with the
        rig where it is now, mm."""
        return self._spot(time_s)[0]

    def move_rig(self, delta_mm: float) -> None:
        """Move the rig along its z axis by ``delta_mm`` (positive: away from the skin).

        Raises
        ------
        InputError
            The move would take the laser off the skin or the rig into it.
        """
        offset = self.offset_mm + float(delta_mm)
        if not math.isfinite(offset) or self.patient.distance_mm + offset <= 50.0:
            raise InputError(f"a rig move of {delta_mm:+.1f} mm runs into the patient")
        self.offset_mm = offset

    async def read(self) -> list[Picture] | None:
        if self._closed or self._next >= self.frames:
            return None
        if not self._views:
            await asyncio.to_thread(self._prepare)
        captured_at = await self._pacer.wait()
        index = self._next
        self._next += 1
        return await asyncio.to_thread(self.frame, index, captured_at)

    def stop(self) -> None:
        """End the visit early: the next :meth:`read` returns None."""
        self._closed = True

    async def aclose(self) -> None:
        self._closed = True


def _warp(image: F32, back: F64, size: tuple[int, int]) -> F32:
    """``image`` resampled at ``back @ x`` for each output pixel x (bilinear, edges held)."""
    out = cv2.warpPerspective(
        image,
        back,
        size,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return np.asarray(out, np.float32)


def _expose(skin: F32, laser: F32 | None, exposure: Any) -> F32:
    """Sensor levels 0..255 (no noise) of linear skin reflectance and laser irradiance:
    :class:`shared.sim.scene.Exposure`'s gain, ambient light, clipping and gamma."""
    radiance = cv2.addWeighted(skin, float(exposure.gain), skin, 0.0, float(exposure.ambient))
    if laser is not None and exposure.laser > 0:
        radiance = cv2.scaleAdd(laser, float(exposure.laser), radiance)
    steps = np.asarray(cv2.multiply(np.clip(radiance, 0.0, 1.0), float(_GAMMA_STEPS - 1)))
    index = np.rint(steps).astype(np.uint16)
    return np.asarray(_gamma_table(float(exposure.gamma))[index], np.float32)


_GAMMA_STEPS = 1 << 16


@functools.lru_cache(maxsize=4)
def _gamma_table(gamma: float) -> F32:
    """``255 x^gamma`` at ``x = k / 65535``: the gamma curve as a table (the skin's
    radiance is at least the ambient light, where a step costs < 0.02 levels)."""
    x = np.arange(_GAMMA_STEPS, dtype=np.float64) / (_GAMMA_STEPS - 1)
    table = np.asarray(255.0 * x**gamma, np.float32)
    table.setflags(write=False)
    return table


# ---------------------------------------------------------------------------- files


def _camera_files(folder: Path, count: int) -> list[Path]:
    files = []
    for n in range(1, count + 1):
        found = sorted(p for p in folder.glob(f"camera-{n}.*") if p.is_file())
        if not found:
            raise InputError(f"{folder} has no camera-{n}.* video (the rig has {count} cameras)")
        if len(found) > 1:
            names = ", ".join(p.name for p in found)
            raise InputError(f"{folder} has several camera-{n} videos: {names}")
        files.append(found[0])
    return files


def load_rig(path: Path) -> dict[str, Any]:
    """RIG.json's content, validated (:class:`shared.vision.rig.Rig`); InputError if not."""
    if not path.is_file():
        raise InputError(f"no rig file {path}")
    try:
        data = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"cannot read rig file {path}: {exc}".splitlines()[0]) from None
    Rig.from_json(data)
    if not isinstance(data, dict):  # pragma: no cover - Rig.from_json refuses non-objects
        raise InputError(f"{path} must hold a JSON object")
    return data


class _Track:
    """One camera file: its frames as 4:2:0 planes, de-interlaced when the file is."""

    def __init__(
        self, path: Path, stack: contextlib.ExitStack, method: str = DEFAULT_METHOD
    ) -> None:
        from shared.vision.video import open_video

        self.path = path
        header, frames = stack.enter_context(open_video(path))
        self.header = header
        self._frames = frames
        if header.width % 2 or header.height % 2:
            raise InputError(f"{path}: {header.width}x{header.height} is not even-sized")
        self.interlaced = header.interlacing in ("t", "b")
        self.rate = header.rate[0] / header.rate[1] * (2 if self.interlaced else 1)
        self._engines: list[Deinterlacer] = []
        if self.interlaced:
            order: FieldOrder = "bff" if header.interlacing == "b" else "tff"
            self._engines = [Deinterlacer(method, order) for _ in range(3)]
        self._ready: list[Planes] = []
        self._ended = False

    def _planes(self, raw: list[y4m.Plane]) -> Planes:
        cs = self.header.colourspace
        h, w = self.header.height, self.header.width
        if cs == "mono":
            grey = np.full((h // 2, w // 2), 128, np.uint8)
            return raw[0], grey, grey.copy()
        if cs == "444":
            half = [
                np.asarray(cv2.resize(p, (w // 2, h // 2), interpolation=cv2.INTER_AREA), np.uint8)
                for p in raw[1:]
            ]
            return raw[0], half[0], half[1]
        return raw[0], raw[1], raw[2]

    def next(self) -> Planes | None:
        """The next (progressive) frame, or None at the end."""
        while not self._ready:
            if self._ended:
                return None
            raw = next(self._frames, None)
            if raw is None:
                self._ended = True
                if self._engines:
                    outs = [e.flush() for e in self._engines]
                    self._ready.extend(_sets(outs))
                continue
            planes = self._planes(raw)
            if not self._engines:
                return planes
            outs = [e.push(p) for e, p in zip(self._engines, planes, strict=True)]
            self._ready.extend(_sets(outs))
        return self._ready.pop(0)


def _sets(outs: list[list[U8]]) -> list[Planes]:
    """Per-plane de-interlacer outputs regrouped into pictures (Y, U, V)."""
    return [(y, u, v) for y, u, v in zip(*outs, strict=True)]


class FolderSource:
    """Recorded rig videos: ``RIG.json`` and ``camera-1.*`` .. ``camera-N.*`` in a folder.

    Parameters
    ----------
    folder : Path
    fps : float, optional
        Pace at this rate instead of the files' own (after de-interlacing).
    realtime : bool
        Pace at all (``False``: as fast as the files decode).
    laser_on : bool
        Mark every frame a measurement frame (the recorded rig videos show the spot
        throughout).
    deinterlace : str
        The de-interlacer of interlaced files (:data:`shared.vision.deinterlace.METHODS`;
        ``TELEMED_ROBOT_DEINTERLACE``), the vision default ``motion-adaptive`` unless set.

    Raises
    ------
    InputError
        No or a bad RIG.json, a missing, ambiguous or unreadable camera file, cameras of
        unequal sizes or rates, or sizes that differ from RIG.json's.
    """

    def __init__(
        self,
        folder: Path,
        *,
        fps: float | None = None,
        realtime: bool = True,
        laser_on: bool = True,
        deinterlace: str = DEFAULT_METHOD,
    ) -> None:
        check_method(deinterlace)
        if not folder.is_dir():
            raise InputError(f"{folder} is not a folder of camera videos")
        self.rig = load_rig(folder / "RIG.json")
        self.cameras = len(self.rig["cameras"])
        files = _camera_files(folder, self.cameras)
        self._stack = contextlib.ExitStack()
        try:
            self._tracks = [_Track(p, self._stack, deinterlace) for p in files]
            first = self._tracks[0]
            self.width, self.height = first.header.width, first.header.height
            for track, cam in zip(self._tracks, self.rig["cameras"], strict=True):
                size = (track.header.width, track.header.height)
                if size != (self.width, self.height):
                    raise InputError(
                        f"camera videos differ in size: {first.path.name} is "
                        f"{self.width}x{self.height}, {track.path.name} is {size[0]}x{size[1]}"
                    )
                if abs(track.rate - first.rate) > 1e-6 * first.rate:
                    raise InputError(
                        f"camera videos differ in frame rate: {first.path.name} "
                        f"{first.rate:g}/s, {track.path.name} {track.rate:g}/s"
                    )
                if tuple(int(x) for x in cam["image_size"]) != size:
                    raise InputError(
                        f"{track.path.name} is {size[0]}x{size[1]} but RIG.json calibrated "
                        f"camera {cam.get('name', '?')} for {cam['image_size'][0]}x"
                        f"{cam['image_size'][1]}"
                    )
        except BaseException:
            self._stack.close()
            raise
        self.fps = float(fps) if fps else first.rate
        self.interlaced = first.interlaced
        self.laser_on = laser_on
        self._pacer = _Pacer(self.fps, realtime)
        self._next = 0
        self._done = False
        self._peeked: list[Picture] | None = None

    def bedside_view(self) -> list[Picture] | None:
        """The files' first set, shown before capture (a wristband code may be in view);
        it stays the visit's frame 0. None once the visit's frames are read."""
        if self._next == 0 and not self._done:
            self._peeked = self._read(time.time())
        return self._peeked

    def _read(self, captured_at: float) -> list[Picture] | None:
        got = [t.next() for t in self._tracks]
        if any(p is None for p in got):
            self._done = True
            return None
        index = self._next
        self._next += 1
        return [
            Picture(p, captured_at, cam, index, self.laser_on)
            for cam, p in enumerate(got, start=1)
            if p is not None
        ]

    async def read(self) -> list[Picture] | None:
        if self._done:
            return None
        captured_at = await self._pacer.wait()
        if self._peeked is not None:  # the set shown at the bedside: frame 0, stamped now
            first, self._peeked = self._peeked, None
            return [dataclasses.replace(p, captured_at=captured_at) for p in first]
        return await asyncio.to_thread(self._read, captured_at)

    def stop(self) -> None:
        """End early: the next :meth:`read` returns None."""
        self._done = True

    async def aclose(self) -> None:
        self._done = True
        self._stack.close()


# ---------------------------------------------------------------------------- V4L2


class V4L2Source:
    """Live cameras through OpenCV's V4L2 back end (one device per rig camera).

    Parameters
    ----------
    devices : list of str
        ``/dev/videoN`` paths (or indices), in RIG.json's camera order.
    rig : dict
        RIG.json content for these cameras.
    fps : float, optional
        Frame rate asked of the devices (default: what they report, else 15).
    visit_seconds : float
        Sets to deliver: ``round(visit_seconds * fps)``.
    """

    def __init__(
        self,
        devices: list[str],
        rig: dict[str, Any],
        *,
        fps: float | None = None,
        visit_seconds: float = 30.0,
    ) -> None:
        if len(devices) != len(rig["cameras"]):
            raise InputError(f"{len(devices)} devices for a rig of {len(rig['cameras'])} cameras")
        self.rig, self.cameras = rig, len(devices)
        self._caps: list[Any] = []
        try:
            for dev in devices:
                cap = cv2.VideoCapture(int(dev) if dev.isdigit() else dev, cv2.CAP_V4L2)
                if not cap.isOpened():
                    raise InputError(f"cannot open camera device {dev}")
                self._caps.append(cap)
                if fps:
                    cap.set(cv2.CAP_PROP_FPS, float(fps))
            sizes = {
                (int(c.get(cv2.CAP_PROP_FRAME_WIDTH)), int(c.get(cv2.CAP_PROP_FRAME_HEIGHT)))
                for c in self._caps
            }
            if len(sizes) != 1:
                raise InputError(f"the camera devices deliver unequal sizes: {sorted(sizes)}")
            self.width, self.height = sizes.pop()
            if self.width % 2 or self.height % 2:
                raise InputError(f"camera size {self.width}x{self.height} is not even")
            reported = float(self._caps[0].get(cv2.CAP_PROP_FPS) or 0.0)
        except BaseException:
            for cap in self._caps:
                cap.release()
            raise
        self.fps = float(fps or reported or 15.0)
        self.frames = round(visit_seconds * self.fps)
        self._next = 0

    def bedside_view(self) -> list[Picture] | None:
        """One set outside the visit's frames (index -1, not counted): what the cameras
        see at the bedside before capture."""
        return self._grab(-1) if self._caps else None

    def _read(self) -> list[Picture] | None:
        index = self._next
        self._next += 1
        return self._grab(index)

    def _grab(self, index: int) -> list[Picture] | None:
        if not all(cap.grab() for cap in self._caps):  # grab all first: near-simultaneous
            return None
        captured_at = time.time()
        out = []
        for cam, cap in enumerate(self._caps, start=1):
            ok, image = cap.retrieve()
            if not ok or image is None or image.shape[:2] != (self.height, self.width):
                return None
            out.append(Picture(bgr_to_planes(image), captured_at, cam, index, False))
        return out

    async def read(self) -> list[Picture] | None:
        if self._next >= self.frames or not self._caps:
            return None
        return await asyncio.to_thread(self._read)

    def stop(self) -> None:
        """End the visit early: the next :meth:`read` returns None."""
        self.frames = 0

    async def aclose(self) -> None:
        caps, self._caps = self._caps, []
        for cap in caps:
            cap.release()


# ---------------------------------------------------------------------------- denoise


#: ``TELEMED_ROBOT_DENOISE``: off, or a method of :mod:`shared.vision.denoise`.
DENOISE_SETTINGS = ("off", "temporal")


class PictureDenoiser:
    """The capture path's optional temporal denoise stage, after the source's
    de-interlacing (capture -> de-interlace -> denoise -> distance -> ROI -> encode).

    One :class:`shared.vision.denoise.TemporalDenoiser` per camera and exposure: the
    simulator's measurement frames (short exposure, the laser spot) are filtered against the
    camera's previous measurement frame, its photographs against the previous photograph.
    A scene cut resets a filter (the filter's own test); a source that restarts (a
    camera's picture index going back) resets the camera's filters; :meth:`reset` all.

    The exact-ROI (lossless) layer codes what it is handed: with this stage on, the
    "exact" ROI is exact with respect to the denoised picture, not the sensor's.

    Parameters
    ----------
    method : str
        A method of :data:`shared.vision.denoise.METHODS`.
    """

    def __init__(self, method: str = "temporal") -> None:
        from shared.vision.denoise import TemporalDenoiser

        TemporalDenoiser(method)  # an unknown method refused now
        self.method = method
        self._filters: dict[tuple[int, bool], TemporalDenoiser] = {}
        self._last_index: dict[int, int] = {}

    def reset(self) -> None:
        """Forget every camera's past (a source restarting)."""
        self._filters.clear()
        self._last_index.clear()

    def __call__(self, picture: Picture) -> Picture:
        """``picture`` with its planes denoised (the other fields as they were). Cameras
        are independent: one thread per camera may call at once."""
        from shared.vision.denoise import TemporalDenoiser

        last = self._last_index.get(picture.camera)
        if last is not None and picture.index <= last:  # the source started again
            for key in [k for k in self._filters if k[0] == picture.camera]:
                self._filters[key].reset()
        self._last_index[picture.camera] = picture.index
        key = (picture.camera, picture.laser_on)
        engine = self._filters.get(key)
        if engine is None:
            engine = self._filters[key] = TemporalDenoiser(self.method)
        y, u, v = engine(picture.planes)
        return dataclasses.replace(picture, planes=(y, u, v))


def denoise_stage(setting: str) -> PictureDenoiser | None:
    """The stage ``TELEMED_ROBOT_DENOISE`` asks for (None: ``off``)."""
    if setting == "off":
        return None
    if setting not in DENOISE_SETTINGS:
        raise InputError(
            f"unknown denoise setting {setting!r}; use {' or '.join(DENOISE_SETTINGS)}"
        )
    return PictureDenoiser(setting)


# ---------------------------------------------------------------------------- factory


def open_source(
    spec: str,
    *,
    visit_seconds: float = 30.0,
    fps: float | None = None,
    realtime: bool = True,
    rig: Path | None = None,
    healing_day: float | None = None,
    deinterlace: str = DEFAULT_METHOD,
) -> FrameSource:
    """Open the camera source ``spec`` names.

    Parameters
    ----------
    spec : str
        ``"sim"``, a folder (RIG.json + camera-N.*), ``"v4l2:DEV,DEV,..."``, or
        ``"synthetic:BITRATE[:FPS]"`` (load generation: :mod:`robot_client.synthetic`).
    visit_seconds : float
        Length of a simulated or live visit (files play to their end).
    fps : float, optional
        Frame rate (simulator default 15; files: their own; devices: theirs).
    realtime : bool
        Pace sets in real time (simulator and files; devices pace themselves).
    rig : Path, optional
        RIG.json of live devices (required for ``v4l2:``).
    healing_day : float, optional
        The simulator's wound that many days into its healing (:class:`SimSource`).
    deinterlace : str
        How interlaced files are de-interlaced (:class:`FolderSource`).

    Raises
    ------
    InputError
        The spec or what it names is unusable (one line says why).
    """
    if spec == "sim":
        return SimSource(visit_seconds=visit_seconds, fps=fps or 15.0, realtime=realtime,
                         healing_day=healing_day)  # fmt: skip
    if spec.startswith("synthetic:"):
        from robot_client.synthetic import open_synthetic

        return open_synthetic(spec, visit_seconds=visit_seconds, fps=fps, realtime=realtime)
    if spec.startswith("v4l2:"):
        devices = [d for d in spec[len("v4l2:") :].split(",") if d]
        if not devices:
            raise InputError("v4l2: names no devices (v4l2:/dev/video0,/dev/video2,...)")
        if rig is None:
            raise InputError("live v4l2 cameras need their RIG.json (rig=PATH)")
        return V4L2Source(devices, load_rig(rig), fps=fps, visit_seconds=visit_seconds)
    path = Path(spec)
    if path.is_dir():
        return FolderSource(path, fps=fps, realtime=realtime, deinterlace=deinterlace)
    raise InputError(
        f"unknown camera source {spec!r}: 'sim', a folder, v4l2:DEV,... or synthetic:BITRATE"
    )
