"""What the robot does with each set of pictures: encode per camera, measure, choose the ROI.

Encoding
    :class:`CameraEncoder` wraps :class:`shared.codec.composite.CompositeEncoder` for one
    camera. The lossy layer defaults to libx264 (``veryfast``, zero latency, so no B
    pictures: units come out one per picture, in display order; a key picture every
    second). Measured per 640x480 sim picture on this (shared, loaded) 2-core machine:
    x264 ``veryfast`` 1.7-4.5 ms (``ultrafast`` 1.3-1.5 ms for ~25-200 % more bytes), the
    seed's coder 150-230 ms (not real time for four cameras; selectable). The exact ROI
    (the lossless layer, ~8 ms for a dilated wound of ~3,700 px, ~32 ms for the fallback
    ellipse, ~20 ms per picture all in with the mask) costs several lossy pictures, so it
    rides on every ``exact_every``-th picture only (default: the GOP length, i.e. the
    regular key pictures; 2.3-3 ms per picture on average then) and on forced key
    pictures; picture 0 always carries it. The other pictures are coded lossy, unmasked.
    The daemon sets the schedule from ``TELEMED_ROBOT_EXACT_FPS`` (default 5 exact
    pictures per second per camera, the cameras' schedules shifted apart by
    ``exact_offset``) and the preset from ``TELEMED_ROBOT_X264_PRESET`` (``superfast``).

    Rate adaptation (the daemon's, on by default): with ``adaptive_bitrate`` the x264 layer
    is capped at a target bit rate (constant rate factor ``qp + 1`` below the cap: cheap
    pictures cost about what QP 27 gave, costly ones the cap), and
    :meth:`CameraEncoder.set_bitrate` moves the cap from the next key picture on
    (:mod:`shared.codec.x264`: the encoder reopens there). The exact ROI is never reduced.
    The seed's coder does not adapt.

    libx264 releases the GIL, and so do the lossless layer's numba kernels (``nogil``):
    the daemon encodes a set's four pictures in two worker threads. ``telemed bench robot``
    measures the whole pipeline (four cameras from files, per stage CPU) on this machine.
    :class:`SetEncoder` encodes a set's pictures one after the other (tests, tools).

Distance
    :func:`measure_distance`: the laser spot per view (sub-pixel), the camera's ray, the
    beam point nearest it, and the tolerance interval (``calibrated`` with the rig's error
    model, else ``student-t``), as ``telemed vision measure`` does.

ROI
    :func:`default_roi`: the wound segmentation network's mask, dilated a little, or a
    centred ellipse of a quarter of the picture where it finds nothing;
    :func:`roi_from_polygon` for a physician's redraw.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from robot_client.sources import Picture, planes_to_bgr
from shared.codec.composite import Codec, CompositeEncoder, CompositeUnit
from shared.codec.layers import LossyLayer
from shared.codec.masks import polygon_mask
from shared.errors import InputError
from shared.vision.rig import Rig

Mask = NDArray[np.bool_]


@dataclass(frozen=True, slots=True)
class EncodedUnit:
    """One coded picture of one camera stream.

    Attributes
    ----------
    stream : str
        ``"camera-N"``.
    index : int
        Source frame index of the picture the unit codes.
    data : bytes
        The composite unit exactly as the encoder produced it.
    key : bool
        A key unit (a decoder can start here).
    captured_at : float
        The picture's capture time, Unix seconds (robot clock).
    """

    stream: str
    index: int
    data: bytes
    key: bool
    captured_at: float


@dataclass
class EncoderStats:
    """Running totals of one :class:`CameraEncoder`.

    Attributes
    ----------
    pictures, exact_pictures, key_units : int
        Pictures taken, those that carried the exact ROI, key units produced.
    lossless_bytes, lossy_bytes : int
        Bytes of each layer (the lossless layer counts the mask too).
    """

    pictures: int = 0
    exact_pictures: int = 0
    key_units: int = 0
    lossless_bytes: int = 0
    lossy_bytes: int = 0


class CameraEncoder:
    """One camera's composite encoder.

    Parameters
    ----------
    camera : int
        1..4; the stream is ``"camera-N"``.
    width, height : int
        Picture size, pixels (even).
    fps : float
        Frame rate (rate control and timestamps of the lossy layer).
    codec : "x264" or "seed"
        The lossy layer: libx264 (default, real time) or the seed's coder (~150 ms per
        640x480 picture here: not real time for four cameras).
    preset : str
        The x264 preset.
    gop : int, optional
        Pictures from one key picture to the next (default: one second's worth).
    exact_every : int, optional
        Carry the exact ROI on every ``exact_every``-th picture (counting from 0 and again
        from each forced key picture, where the lossy GOP restarts; default: ``gop``, so on
        the regular key pictures) and on forced key pictures.
    exact_offset : int
        Shift of that schedule (``0 <= exact_offset < exact_every``): the pictures
        ``exact_offset``, ``exact_offset + exact_every``, ... after the start or a forced key
        picture (which carry it anyway). A rig's cameras take different shifts so that
        their exact pictures, the costly ones, fall on different sets.
    qp : int
        Lossy QP (constant QP when ``bitrate`` is None).
    bitrate : float, optional
        Target bit/s of the lossy layer.
    bframes : int
        B pictures of the seed coder (0: units in display order); x264 uses none.
    adaptive_bitrate : float, optional
        x264 only: start the lossy layer capped at this bit rate, at the constant rate factor
        ``qp + 1`` below the cap (about the bits of QP ``qp``; :meth:`set_bitrate` moves the
        cap at run time: the rate adaptation), instead of constant QP ``qp``.
    vbv_s : float
        With ``adaptive_bitrate``: x264's VBV buffer, seconds of the cap.
    """

    def __init__(
        self,
        camera: int,
        width: int,
        height: int,
        fps: float,
        *,
        codec: Codec = "x264",
        preset: str = "veryfast",
        gop: int | None = None,
        exact_every: int | None = None,
        exact_offset: int = 0,
        qp: int = 27,
        bitrate: float | None = None,
        bframes: int = 0,
        adaptive_bitrate: float | None = None,
        vbv_s: float = 0.5,
    ) -> None:
        if not 1 <= camera <= 99:
            raise InputError(f"camera number {camera} is outside 1..99")
        if not (fps > 0 and math.isfinite(fps)):
            raise InputError(f"frame rate {fps} must be positive")
        self.camera = camera
        self.codec: Codec = codec
        self.stream = f"camera-{camera}"
        self.width, self.height = width, height
        self.gop = gop or max(1, round(fps))
        self.exact_every = exact_every or self.gop
        if self.gop < 1 or self.exact_every < 1:
            raise InputError("gop and exact_every must be at least 1")
        if not 0 <= exact_offset < self.exact_every:
            raise InputError(f"exact_offset {exact_offset} is outside 0..{self.exact_every - 1}")
        self.exact_offset = exact_offset
        self._enc = CompositeEncoder(
            width, height, codec=codec, qp=qp, gop=self.gop, bitrate=bitrate, fps=fps,
            preset=preset, bframes=bframes,
        )  # fmt: skip
        # from picture 0, a key picture
        if adaptive_bitrate is not None and not self.lossy_layer.set_bitrate(
            adaptive_bitrate, vbv_s=vbv_s
        ):
            raise InputError("an adaptive bit rate needs the x264 layer")
        self._fps = fps
        self._recent: deque[int] = deque(maxlen=self.gop)  # lossy bytes of the last units
        self._waiting: dict[int, tuple[int, float]] = {}  # encoder frame -> (index, time)
        self._key_pending = False
        self._last_index: int | None = None
        self._phase = 0
        self.stats = EncoderStats()

    @property
    def lossy_layer(self) -> LossyLayer:
        """The composite's lossy layer (the seed's coder or libx264)."""
        return self._enc.layer

    @property
    def lossy_bitrate(self) -> float | None:
        """The lossy layer's bit rate cap, bit/s: the one waiting for the next key picture
        if any, else the one in force; None: constant QP (or the seed coder)."""
        layer = self._enc.layer
        return layer.pending_bitrate if layer.pending_bitrate is not None else layer.bitrate

    @property
    def lossy_rate_bps(self) -> float | None:
        """What the lossy layer produced over its last GOP's worth of units, bit/s (None
        before the first unit)."""
        if not self._recent:
            return None
        return sum(self._recent) * 8 * self._fps / len(self._recent)

    def set_bitrate(self, bitrate: float) -> bool:
        """Cap the lossy layer at ``bitrate`` bit/s from its next key picture on (the rate
        adaptation; the exact ROI is untouched). False where the layer cannot (the seed
        coder: nothing changes)."""
        return self._enc.layer.set_bitrate(bitrate)

    def request_key(self) -> None:
        """Make the next picture a key unit carrying the exact ROI (a receiver lost one)."""
        self._key_pending = True
        self._enc.request_key()

    def encode(self, picture: Picture, roi_mask: Mask | None) -> list[EncodedUnit]:
        """Code one picture; ``roi_mask`` (``(height, width)`` bool, or None) is the ROI,
        applied exactly when this picture is due to carry it.

        Returns the units now ready (one per picture for x264 and for the seed coder
        without B pictures).
        """
        if picture.camera != self.camera:
            raise InputError(f"camera {picture.camera}'s picture given to {self.stream}")
        if picture.planes[0].shape != (self.height, self.width):
            h, w = picture.planes[0].shape
            raise InputError(f"{self.stream}: picture {w}x{h}, encoder {self.width}x{self.height}")
        if self._last_index is not None and picture.index <= self._last_index:
            raise InputError(
                f"{self.stream}: picture {picture.index} after {self._last_index} (out of order)"
            )
        self._last_index = picture.index
        n = self.stats.pictures
        if self._key_pending:  # the encoder's GOP restarts here: the exact pictures with it
            self._phase = n
        k = n - self._phase
        exact = roi_mask is not None and (
            k == 0 or k % self.exact_every == self.exact_offset or self._key_pending
        )
        self._key_pending = False
        self._waiting[n] = (picture.index, picture.captured_at)
        self.stats.pictures += 1
        if exact:
            self.stats.exact_pictures += 1
        units = self._enc.encode(list(picture.planes), roi_mask if exact else None)
        return [self._unit(u) for u in units]

    def flush(self) -> list[EncodedUnit]:
        """The units of pictures still held back (the seed coder's B pictures)."""
        return [self._unit(u) for u in self._enc.flush()]

    def _unit(self, unit: CompositeUnit) -> EncodedUnit:
        index, captured_at = self._waiting.pop(unit.frame)
        self.stats.lossless_bytes += unit.lossless_bytes
        self.stats.lossy_bytes += unit.lossy_bytes
        self._recent.append(unit.lossy_bytes)
        self.stats.key_units += int(unit.key)
        return EncodedUnit(self.stream, index, unit.data, unit.key, captured_at)


@dataclass
class SetEncoder:
    """The rig's encoders, one per camera, fed a set at a time (sequentially: see the
    module docstring on threads).

    Attributes
    ----------
    encoders : list of CameraEncoder
        Camera i + 1's encoder at position i.
    rois : list of (h, w) bool arrays or None
        Each camera's current ROI.
    """

    encoders: list[CameraEncoder]
    rois: list[Mask | None] = field(default_factory=list)

    @classmethod
    def for_source(
        cls, cameras: int, width: int, height: int, fps: float, **options: Any
    ) -> SetEncoder:
        """One :class:`CameraEncoder` per camera, all with ``options``."""
        encoders = [CameraEncoder(c, width, height, fps, **options) for c in range(1, cameras + 1)]
        return cls(encoders, [None] * cameras)

    def encode(self, pictures: Sequence[Picture]) -> list[EncodedUnit]:
        """Code one set (picture i by camera i + 1's encoder, under ``rois[i]``)."""
        if len(pictures) != len(self.encoders):
            raise InputError(f"a set of {len(pictures)} pictures for {len(self.encoders)} cameras")
        rois = self.rois or [None] * len(self.encoders)
        out: list[EncodedUnit] = []
        for enc, pic, roi in zip(self.encoders, pictures, rois, strict=True):
            out.extend(enc.encode(pic, roi))
        return out

    def flush(self) -> list[EncodedUnit]:
        return [u for enc in self.encoders for u in enc.flush()]


# ---------------------------------------------------------------------------- distance


def measure_distance(
    pictures: Sequence[Picture],
    rig: dict[str, Any],
    *,
    confidence: float = 0.99,
    method: str | None = None,
) -> dict[str, Any] | None:
    """The laser spot's distance on a measurement set, with its tolerance interval.

    Parameters
    ----------
    pictures : sequence of Picture
        One set (laser on); picture of camera N is RIG.json's camera N.
    rig : dict
        RIG.json content the pictures belong to.
    confidence : float
        Probability of the interval, a fraction.
    method : str, optional
        Interval method (default: ``calibrated`` with the rig's error model, else
        ``student-t``).

    Returns
    -------
    dict or None
        ``{"measured_at": Unix s, "distance_mm", "interval_mm": [lo, hi], "confidence",
        "method", "per_camera_mm": [mm or None per camera], "spots_px": [[x, y] or None]}``;
        None when no picture is a laser frame or fewer than two cameras see one spot. Where
        a camera misses the spot, the others give a ``student-t`` interval.

    Raises
    ------
    InputError
        A bad RIG.json or pictures that do not fit it.
    """
    from shared.vision.calibration import CalibrationError, pixel_ray
    from shared.vision.distance import GeometryError, closest_approach
    from shared.vision.laser import SpotDetector, SpotError
    from shared.vision.rig import Rig
    from shared.vision.tolerance import ToleranceError, tolerance_interval

    if not pictures or not any(p.laser_on for p in pictures):
        return None
    loaded = Rig.from_json(rig)
    detector = SpotDetector()
    per_camera: list[float | None] = [None] * len(loaded.cameras)
    spots: list[list[float] | None] = [None] * len(loaded.cameras)
    for pic in pictures:
        if not 1 <= pic.camera <= len(loaded.cameras):
            raise InputError(f"camera {pic.camera} is not in the rig ({len(loaded.cameras)})")
        cam = loaded.cameras[pic.camera - 1]
        if (pic.width, pic.height) != cam.image_size:
            raise InputError(
                f"camera {pic.camera}: picture {pic.width}x{pic.height}, calibrated for "
                f"{cam.image_size[0]}x{cam.image_size[1]}"
            )
        try:
            spot = detector.find(planes_to_bgr(pic.planes))
            centre, ray = pixel_ray(
                cam.camera_matrix, cam.dist_coeffs, cam.rotation, cam.translation, (spot.x, spot.y)
            )
            h = closest_approach(centre, ray, loaded.laser_direction, loaded.laser_origin)
        except (SpotError, GeometryError, CalibrationError):
            continue
        per_camera[pic.camera - 1] = h
        spots[pic.camera - 1] = [spot.x, spot.y]
    found = [h for h in per_camera if h is not None]
    if len(found) < 2:
        return None
    complete = len(found) == len(per_camera)
    model = loaded.error_model if complete else None
    chosen = method if (complete or method != "calibrated") else None
    try:
        interval = tolerance_interval(found, confidence, chosen, model)
    except ToleranceError as exc:
        raise InputError(str(exc)) from exc
    return {
        "measured_at": float(pictures[0].captured_at),
        "distance_mm": interval.estimate_mm,
        "interval_mm": [interval.low_mm, interval.high_mm],
        "confidence": confidence,
        "method": interval.method,
        "per_camera_mm": per_camera,
        "spots_px": spots,
    }


# ---------------------------------------------------------------------------- ROI


def centred_ellipse(width: int, height: int, fraction: float = 0.25) -> Mask:
    """A (height, width) mask: the centred ellipse of the picture's aspect covering
    ``fraction`` of its area."""
    k = math.sqrt(fraction * 4.0 / math.pi)  # pi (k w/2)(k h/2) = fraction w h
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    ax, ay = k * width / 2.0, k * height / 2.0
    cx, cy = (width - 1) / 2.0, (height - 1) / 2.0
    return np.asarray(((xs - cx) / ax) ** 2 + ((ys - cy) / ay) ** 2 <= 1.0)


def default_roi(
    picture: Picture, *, margin_px: int | None = None, min_pixels: int = 64
) -> tuple[Mask, str]:
    """The ROI to start a visit with, from a photograph (laser off).

    Parameters
    ----------
    picture : Picture
        A camera's first photograph (laser off) where there is one; recorded rig videos,
        which show the spot throughout, do as well (the spot is small).
    margin_px : int, optional
        Dilation of the wound mask (default: 2 % of the picture's longer side, >= 4 px).
    min_pixels : int
        Fewer wound pixels than this count as none found.

    Returns
    -------
    mask : (h, w) bool array
    source : str
        ``"wound-segmentation"`` or ``"centred-ellipse"`` (a quarter of the picture).
    """
    from shared.wound.segment import segment

    h, w = picture.height, picture.width
    wound = segment(planes_to_bgr(picture.planes))
    if int(wound.sum()) < min_pixels:
        return centred_ellipse(w, h), "centred-ellipse"
    m = margin_px if margin_px is not None else max(4, round(0.02 * max(w, h)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1))
    grown = cv2.dilate(wound.astype(np.uint8), kernel)
    return np.asarray(grown > 0), "wound-segmentation"


def roi_from_polygon(points: Sequence[Sequence[float]], width: int, height: int) -> Mask:
    """The (height, width) mask inside a polygon of (x, y) pixel vertices (a physician's
    redraw; vertices outside the picture are clipped by the fill)."""
    try:
        pts = np.asarray(points, np.float64)
    except (TypeError, ValueError):
        raise InputError("ROI polygon vertices must be (x, y) numbers") from None
    if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 3 or not np.all(np.isfinite(pts)):
        raise InputError("an ROI polygon needs at least 3 finite (x, y) vertices")
    if width < 1 or height < 1:
        raise InputError(f"picture size {width}x{height} is empty")
    mask = polygon_mask((height, width), [(float(x), float(y)) for x, y in pts])
    if not mask.any():
        raise InputError("the ROI polygon covers no pixel of the picture")
    return mask


def wound_report(
    pictures: Sequence[Picture],
    rig: dict[str, Any],
    roi: Mask,
    distance_mm: float,
    reference: int = 0,
    min_pixels: int = 50,
) -> dict[str, Any]:
    """The visit's wound measurement record (``WoundMeasurementCreate``'s body) from one
    laser-off set of the four cameras.

    The wound is the segmentation inside the ROI (the default ROI is the dilated
    segmentation; a physician's redraw narrows or moves it), snapped to the photograph's
    edges (:func:`shared.wound.segment.snap`); where the segmentation finds fewer than
    ``min_pixels`` inside, the ROI itself is taken as the wound's outline (the physician
    drew it). Area in 3-D from the four views (:func:`shared.wound.area.measure_wound`),
    tissue, redness and infected regions (:func:`shared.wound.report.analyse`).

    Parameters
    ----------
    pictures : sequence of Picture
        One set, camera 1 first (laser off).
    rig : dict
        The calibrated rig (RIG.json's content).
    roi : (h, w) bool array
        The ROI of camera ``reference + 1``.
    distance_mm : float
        The laser distance of the set (or the last measured).
    reference : int
        The camera the ROI was drawn on (0-based): the measurement's reference view.

    Returns
    -------
    dict
        The record body (JSON-ready), ``measured_at`` the set's capture time (UTC ISO).
    """
    from datetime import UTC, datetime

    from shared.wound.records import measurement
    from shared.wound.report import analyse
    from shared.wound.segment import segment, snap

    photos = [planes_to_bgr(p.planes) for p in pictures]
    order = [reference, *(i for i in range(len(photos)) if i != reference)]
    wound = np.asarray(segment(photos[reference]), bool) & roi
    found = int(wound.sum()) >= min_pixels
    mask = snap(photos[reference], roi, wound) if found else roi
    loaded = Rig.from_json(rig)
    ordered = replace(loaded, cameras=tuple(loaded.cameras[i] for i in order))
    report = analyse(ordered, [photos[i] for i in order], mask, distance_mm)
    when = datetime.fromtimestamp(pictures[reference].captured_at, UTC)
    return measurement(report, when)
