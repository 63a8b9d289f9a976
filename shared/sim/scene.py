"""The simulated patient: skin with a wound on a plane or a limb, the laser spot, and what
the rig's four cameras capture of it (progressive or interlaced, with breathing).

Everything is procedural and deterministic given a seed. Each view carries its ground
truth: the true distance along the beam, the spot's pixel, the wound and tissue masks at
the pixel centres, and the wound's true skin area (exact: the wound is drawn in the
surface's isometric (u, v) coordinates, where its area has a closed form).

Tissue labels: 0 skin, 1 granulation (red), 2 slough (yellow), 3 necrosis (dark).

Healing (:func:`healing`): the wound some days into its healing, smaller (area
``A0 exp(-k day)``) and its periwound skin less red (:attr:`Wound.erythema` decaying), with
the truth (its area) exact as before; the demo's two visits are two days of it.

Infected regions (:class:`Swelling`, :attr:`Patient.regions`): red periwound skin over a
raised (swelling) or sunken (crater) patch, the skin displaced along its normal by
``h(r) = height (1 - r^2 / R^2)^2`` inside the circle of radius R on the surface (smooth, zero
with zero slope at the rim); its area (on the skin around it) is ``pi R^2`` and its volume
``pi R^2 |height| / 3`` exactly; :attr:`Capture.regions` reports them.

Lighting (:attr:`Exposure.illuminant_bgr`, :func:`illuminant`): the light's colour as BGR
gains on the reflectance (a blackbody of some colour temperature relative to D65-like 6500 K),
and a printed grey card (:class:`Card`, :attr:`Patient.card`, off by default) lying on the
skin, of known neutral reflectance, whose pixels :attr:`View.card_mask` gives: the colour
reference of a visit. With the defaults (white light, no card) every render is as before.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from shared.sim.cross import CrossRig
from shared.sim.render import Camera, Cylinder, Displaced, Plane, Surface, render

F64 = NDArray[np.float64]
SKIN, GRANULATION, SLOUGH, NECROSIS = 0, 1, 2, 3
#: Linear-light BGR reflectances of each class (0..1).
COLOURS = {
    SKIN: (0.42, 0.52, 0.78),
    GRANULATION: (0.16, 0.14, 0.62),
    SLOUGH: (0.25, 0.62, 0.72),
    NECROSIS: (0.07, 0.07, 0.09),
}
#: How much periwound erythema of strength 1 takes off the skin's blue and green (linear).
ERYTHEMA_BGR = (0.30, 0.42, 0.0)


@dataclass(frozen=True)
class Wound:
    """An irregular wound: ``r(a) = radius (1 + sum_k amp_k cos(k a + phase_k))`` about
    ``centre`` in surface mm, for k = 2, 3, ... (by default beside the laser spot, which
    the nurse aims at the wound's margin).

    Its area is ``pi radius^2 (1 + sum_k amp_k^2 / 2)`` exactly. ``erythema`` (0: none, 1:
    strong) reddens the skin around it, fading as a Gaussian of the distance from the edge
    (``erythema_mm``, measured along the radius).
    """

    centre: tuple[float, float] = (28.0, 6.0)
    radius_mm: float = 15.0
    amplitudes: tuple[float, ...] = (0.18, 0.1, 0.06)
    phases: tuple[float, ...] = (0.3, 1.9, 4.0)
    seed: int = 0
    erythema: float = 0.0
    erythema_mm: float = 6.0

    @property
    def area_mm2(self) -> float:
        """True skin area, mm^2."""
        return float(np.pi * self.radius_mm**2 * (1 + sum(a * a for a in self.amplitudes) / 2))

    def boundary(self, angle: F64) -> F64:
        """Radius (mm) of the boundary at polar ``angle`` (radians)."""
        r = np.ones_like(angle)
        for k, (a, p) in enumerate(zip(self.amplitudes, self.phases, strict=True), start=2):
            r = r + a * np.cos(k * angle + p)
        return np.asarray(self.radius_mm * r, np.float64)

    def edge_distance(self, u: F64, v: F64) -> F64:
        """How far (mm, along the radius) each surface point lies outside the boundary
        (negative inside)."""
        du, dv = u - self.centre[0], v - self.centre[1]
        return np.asarray(np.hypot(du, dv) - self.boundary(np.arctan2(dv, du)), np.float64)

    def tissue(self, u: F64, v: F64) -> NDArray[np.int8]:
        """Tissue label of each surface point."""
        du, dv = u - self.centre[0], v - self.centre[1]
        rel = np.hypot(du, dv) / self.boundary(np.arctan2(dv, du))
        pattern = _waves(u, v, self.seed + 101, count=8, shortest_mm=4.0, longest_mm=20.0)
        label = np.full(u.shape, GRANULATION, np.int8)
        label[(pattern > 0.35) & (rel > 0.25)] = SLOUGH
        label[(pattern < -0.45) & (rel < 0.7)] = NECROSIS
        label[rel > 1.0] = SKIN
        return label


@dataclass(frozen=True)
class Swelling:
    """An infected region: skin reddened by ``redness`` (as :attr:`Wound.erythema`, uniform
    inside the rim) and displaced by ``height_mm`` at its centre (> 0 raised, a swelling;
    < 0 sunken, a crater; 0 a flat red patch) over a circle of ``area_mm2`` about ``centre``
    (surface mm). The profile is ``height (1 - r^2 / R^2)^2``.
    """

    centre: tuple[float, float]
    area_mm2: float = 60.0
    height_mm: float = 1.5
    redness: float = 0.8

    @property
    def radius_mm(self) -> float:
        return float(np.sqrt(self.area_mm2 / np.pi))

    @property
    def volume_mm3(self) -> float:
        """True volume between the displaced skin and the skin around it, mm^3 (>= 0)."""
        return float(self.area_mm2 * abs(self.height_mm) / 3.0)

    def inside(self, u: F64, v: F64) -> NDArray[np.bool_]:
        r2 = (u - self.centre[0]) ** 2 + (v - self.centre[1]) ** 2
        return np.asarray(r2 < self.radius_mm**2)

    def height(self, u: F64, v: F64) -> F64:
        r2 = ((u - self.centre[0]) ** 2 + (v - self.centre[1]) ** 2) / self.radius_mm**2
        return np.asarray(np.where(r2 < 1, self.height_mm * (1 - r2) ** 2, 0.0), np.float64)

    def truth(self) -> dict[str, float | str]:
        kind = "raised" if self.height_mm > 0 else "sunken" if self.height_mm < 0 else "flat"
        return {"area_mm2": self.area_mm2, "volume_mm3": self.volume_mm3,
                "height_mm": self.height_mm, "kind": kind}  # fmt: skip


@dataclass(frozen=True)
class Card:
    """A printed neutral grey patch lying on the skin: a square of side ``size_mm`` about
    ``centre`` (surface mm) of linear reflectance ``reflectance`` in every channel."""

    centre: tuple[float, float] = (-40.0, 30.0)
    size_mm: float = 16.0
    reflectance: float = 0.45

    def inside(self, u: F64, v: F64) -> NDArray[np.bool_]:
        half = self.size_mm / 2
        return np.asarray((np.abs(u - self.centre[0]) < half) & (np.abs(v - self.centre[1]) < half))


def illuminant(kelvin: float) -> tuple[float, float, float]:
    """BGR gains of a blackbody light of ``kelvin`` relative to 6500 K (Planck's law at 450,
    540 and 610 nm, normalised to green 1): ~(0.39, 1, 1.71) at 3000 K, (0.60, 1, 1.33) at
    4000 K, (1, 1, 1) at 6500 K."""
    if not kelvin > 0:
        raise ValueError(f"a colour temperature must be positive, not {kelvin}")
    c2 = 1.4388e-2  # m K

    def planck(nm: float, t: float) -> float:
        lam = nm * 1e-9
        return float(lam**-5 / np.expm1(c2 / (lam * t)))

    rel = [planck(nm, kelvin) / planck(nm, 6500.0) for nm in (450.0, 540.0, 610.0)]
    return (rel[0] / rel[1], 1.0, rel[2] / rel[1])


def beside(
    wound: Wound, angle_rad: float, area_mm2: float, height_mm: float,
    gap_mm: float = 2.0, redness: float = 0.8,
) -> Swelling:  # fmt: skip
    """An infected region of ``area_mm2`` whose rim lies ``gap_mm`` outside ``wound``'s edge
    in the direction ``angle_rad`` from its centre (the periwound skin)."""
    radius = float(np.sqrt(area_mm2 / np.pi))
    reach = float(wound.boundary(np.array([angle_rad]))[0]) + gap_mm + radius
    centre = (
        wound.centre[0] + reach * np.cos(angle_rad),
        wound.centre[1] + reach * np.sin(angle_rad),
    )
    return Swelling(centre, area_mm2, height_mm, redness)


def _waves(u: F64, v: F64, seed: int, count: int, shortest_mm: float, longest_mm: float) -> F64:
    """A smooth random field (sum of plane waves, about -1..1) at surface points."""
    rng = np.random.default_rng(seed)
    out = np.zeros_like(u)
    for _ in range(count):
        wavelength = rng.uniform(shortest_mm, longest_mm)
        angle, phase = rng.uniform(0, np.pi), rng.uniform(0, 2 * np.pi)
        k = 2 * np.pi / wavelength
        out += np.cos(k * (u * np.cos(angle) + v * np.sin(angle)) + phase)
    return np.asarray(out * np.sqrt(2.0 / count), np.float64)


@dataclass(frozen=True)
class Patient:
    """The skin in front of the rig.

    Attributes
    ----------
    shape : {"plane", "cylinder"}
        Flat skin (abdomen, back) or a limb.
    distance_mm : float
        Along the rig's z axis, from the laser to the skin (the plane's point, or the
        cylinder's nearest line).
    radius_mm : float
        The limb's radius (cylinder only).
    tilt_deg : (float, float)
        The plane's rotation about the rig's x and y axes (the limb's axis: about z).
    wound : Wound
    breathing_mm : float
        Amplitude of the skin's motion along z (breathing), mm; period ``breathing_s``.
    spot_sigma_mm : float
        The laser spot's Gaussian radius on the skin.
    regions : tuple of Swelling
        Infected regions (raised, sunken or flat red patches).
    card : Card or None
        A printed grey card on the skin (the visit's colour reference); none by default.
    """

    shape: Literal["plane", "cylinder"] = "plane"
    distance_mm: float = 1000.0
    radius_mm: float = 45.0
    tilt_deg: tuple[float, float] = (0.0, 0.0)
    wound: Wound = field(default_factory=Wound)
    breathing_mm: float = 0.0
    breathing_s: float = 4.0
    spot_sigma_mm: float = 2.0
    seed: int = 0
    regions: tuple[Swelling, ...] = ()
    card: Card | None = None

    def surface(self, time_s: float = 0.0) -> Surface:
        """The skin surface at ``time_s`` (breathing moves it along z), displaced by the
        :attr:`regions`."""
        base = self._base(time_s)
        if not self.regions:
            return base
        regions = self.regions

        def height(u: F64, v: F64) -> F64:
            out = np.zeros(np.shape(u))
            for r in regions:
                out = out + r.height(u, v)
            return out

        supports = tuple((r.centre[0], r.centre[1], r.radius_mm) for r in regions)
        return Displaced(base, height, supports)

    def _base(self, time_s: float) -> Plane | Cylinder:
        z = self.distance_mm + self.breathing_mm * np.sin(2 * np.pi * time_s / self.breathing_s)
        ax, ay = np.radians(self.tilt_deg)
        rx = np.array([[1, 0, 0], [0, np.cos(ax), -np.sin(ax)], [0, np.sin(ax), np.cos(ax)]])
        ry = np.array([[np.cos(ay), 0, np.sin(ay)], [0, 1, 0], [-np.sin(ay), 0, np.cos(ay)]])
        rot = ry @ rx
        if self.shape == "plane":
            return Plane(np.array([0.0, 0.0, z]), rot @ np.array([1.0, 0, 0]), rot @ [0, 1.0, 0])
        axis = np.array([np.cos(ax), np.sin(ax), 0.0])  # the limb lies across the view
        return Cylinder(
            np.array([0.0, 0.0, z + self.radius_mm]), axis, np.array([0, 0, 1.0]), self.radius_mm
        )

    def colour(self, u: F64, v: F64) -> F64:
        """Linear BGR reflectance (N, 3) at surface points."""
        label = self.wound.tissue(u, v)
        base = np.asarray([COLOURS[int(k)] for k in range(4)])[label]
        if self.wound.erythema > 0:
            d = np.clip(self.wound.edge_distance(u, v), 0.0, None)
            red = self.wound.erythema * np.exp(-0.5 * (d / self.wound.erythema_mm) ** 2)
            red = np.where(label == SKIN, red, 0.0)
            base = base * (1.0 - red[:, None] * np.asarray(ERYTHEMA_BGR))
        for region in self.regions:
            red = np.where(region.inside(u, v) & (label == SKIN), region.redness, 0.0)
            base = base * (1.0 - red[:, None] * np.asarray(ERYTHEMA_BGR))
        skin_tone = 1 + 0.08 * _waves(u, v, self.seed, count=10, shortest_mm=3.0, longest_mm=60.0)
        pores = 1 + 0.04 * _waves(u, v, self.seed + 7, count=6, shortest_mm=0.6, longest_mm=1.5)
        out = base * (skin_tone * pores)[:, None]
        if self.card is not None:
            out[self.card.inside(u, v)] = self.card.reflectance
        return np.asarray(out, np.float64)

    def laser(self, u: F64, v: F64, spot_uv: tuple[float, float]) -> F64:
        """The laser's irradiance (N, 3), BGR, peak 1 in red, at surface points."""
        r2 = (u - spot_uv[0]) ** 2 + (v - spot_uv[1]) ** 2
        glow = np.exp(-r2 / (2 * self.spot_sigma_mm**2))
        return np.asarray(glow[:, None] * np.array([0.03, 0.05, 1.0]), np.float64)


#: The healing model of :func:`healing`: area decay per day, the first day's erythema and
#: the days over which it fades (e-folding).
HEAL_DECAY_PER_DAY = 0.045
HEAL_ERYTHEMA = 0.9
HEAL_ERYTHEMA_DAYS = 4.0


def healing(day: float, wound: Wound | None = None) -> Wound:
    """``wound`` (default :class:`Wound`) ``day`` days into its healing: its area
    ``A0 exp(-HEAL_DECAY_PER_DAY day)`` (the radius scaled, the shape and centre kept) and
    its periwound erythema ``HEAL_ERYTHEMA exp(-day / HEAL_ERYTHEMA_DAYS)``; day 0 is the
    wound as first seen. The truth stays exact: the returned wound's :attr:`Wound.area_mm2`.
    """
    if not np.isfinite(day) or day < 0:
        raise ValueError(f"a healing day must be finite and >= 0, not {day}")
    base = wound or Wound()
    scale = float(np.exp(-0.5 * HEAL_DECAY_PER_DAY * day))
    return replace(base, radius_mm=base.radius_mm * scale,
                   erythema=HEAL_ERYTHEMA * float(np.exp(-day / HEAL_ERYTHEMA_DAYS)))  # fmt: skip


@dataclass
class View:
    """One camera's capture and its ground truth.

    Attributes
    ----------
    image : (H, W, 3) uint8, BGR
    spot_px : (2,) float64
        True spot centre (pixels); NaN when behind the skin or out of view.
    wound_mask : (H, W) bool
        The wound at each pixel centre.
    tissue : (H, W) int8
        Tissue labels at the pixel centres (-1 where the ray misses the skin).
    region_labels : (H, W) int16 or None
        k + 1 where the pixel centre sees the patient's infected region k, else 0.
    card_mask : (H, W) bool or None
        Where the pixel centre sees the patient's grey card (None without a card).
    """

    image: NDArray[np.uint8]
    spot_px: F64
    wound_mask: NDArray[np.bool_]
    tissue: NDArray[np.int8]
    region_labels: NDArray[np.int16] | None = None
    card_mask: NDArray[np.bool_] | None = None


@dataclass
class Capture:
    """The four views of one moment with the scene's truth."""

    views: list[View]
    distance_mm: float
    area_mm2: float
    regions: list[dict[str, float | str]] = field(default_factory=list)


def rig_cameras(rig: CrossRig) -> list[Camera]:
    """The cross's cameras as render cameras."""
    return [
        Camera(
            np.asarray(c["camera_matrix"], np.float64),
            np.asarray(c["dist_coeffs"], np.float64),
            np.asarray(c["R"], np.float64),
            np.asarray(c["t"], np.float64),
            (int(c["image_size"][0]), int(c["image_size"][1])),
        )
        for c in rig.cameras()
    ]


@dataclass(frozen=True)
class Exposure:
    """Illumination and sensor: ``gain`` x ``illuminant_bgr`` x reflectance + ``laser`` x the
    spot's irradiance + ``ambient``, sRGB-like gamma, Gaussian noise of ``noise_levels``
    (8-bit levels), clipping at 255. ``gain`` is the exposure (light level x shutter);
    ``illuminant_bgr`` the light's colour as per-channel gains (white (1, 1, 1) by default;
    :func:`illuminant` for a colour temperature).

    The laser outshines room light by orders of magnitude, so the rig measures on short
    exposures (:data:`MEASUREMENT`: the skin dim, the spot bright and unclipped) and
    photographs the wound on normal ones (:data:`PHOTO`, laser off).
    """

    gain: float = 0.85
    laser: float = 0.0
    ambient: float = 0.02
    noise_levels: float = 1.5
    gamma: float = 1 / 2.2
    illuminant_bgr: tuple[float, float, float] = (1.0, 1.0, 1.0)


PHOTO = Exposure()
MEASUREMENT = Exposure(gain=0.1, laser=0.85, ambient=0.005)


def _spot(rig: CrossRig, surface: Surface) -> tuple[float, tuple[float, float]]:
    s, u, v = surface.intersect(np.zeros(3), rig.beam[None])
    if np.isnan(s[0]):
        raise ValueError("the laser misses the skin")
    return float(s[0]), (float(u[0]), float(v[0]))


def capture(
    patient: Patient,
    rig: CrossRig | None = None,
    *,
    time_s: float = 0.0,
    interlaced: bool = False,
    field_interval_s: float = 1 / 60,
    exposure: Exposure | None = None,
    supersample: int = 2,
    seed: int = 0,
    cameras: tuple[int, ...] | None = None,
) -> Capture:
    """Render what each camera of ``rig`` sees at ``time_s`` (default exposure:
    :data:`MEASUREMENT`); ``cameras`` (indices) renders only those views, in that order
    (default all).

    With ``interlaced`` the even rows are exposed at ``time_s`` and the odd rows one field
    interval later (top field first), the skin having moved in between; the truth is the
    top field's.
    """
    rig = rig or CrossRig()
    exposure = exposure or MEASUREMENT
    rng = np.random.default_rng(seed)
    times = (time_s, time_s + field_interval_s) if interlaced else (time_s,)
    distance, spot_uv = _spot(rig, patient.surface(time_s))
    views = []
    every = rig_cameras(rig)
    for cam in every if cameras is None else [every[i] for i in cameras]:
        fields = []
        for t in times:
            surface = patient.surface(t)
            _, uv = _spot(rig, surface)

            def light(u: F64, v: F64, uv: tuple[float, float] = uv) -> F64:
                out = exposure.gain * patient.colour(u, v)
                if exposure.illuminant_bgr != (1.0, 1.0, 1.0):
                    out = out * np.asarray(exposure.illuminant_bgr, np.float64)
                if exposure.laser > 0:
                    out = out + exposure.laser * patient.laser(u, v, uv)
                return out

            shot = render(cam, surface, light, supersample=supersample, background=0.0)
            fields.append(shot)
        lit = fields[0].image
        if interlaced:
            lit = lit.copy()
            lit[1::2] = fields[1].image[1::2]
        radiance = np.clip(lit + exposure.ambient, 0, None)
        levels = 255.0 * np.minimum(radiance, 1.0) ** exposure.gamma
        levels = levels + rng.normal(0.0, exposure.noise_levels, levels.shape)
        image = np.asarray(np.clip(np.rint(levels), 0, 255), np.uint8)
        u, v = fields[0].u, fields[0].v
        hit = ~np.isnan(u)
        tissue = np.full(u.shape, -1, np.int8)
        tissue[hit] = patient.wound.tissue(u[hit], v[hit])
        spot_world = patient.surface(time_s).point(np.array([spot_uv[0]]), np.array([spot_uv[1]]))
        spot_px = cam.project(spot_world)[0]
        if not (0 <= spot_px[0] < cam.size[0] and 0 <= spot_px[1] < cam.size[1]):
            spot_px = np.full(2, np.nan)
        regions = np.zeros(u.shape, np.int16)
        for k, region in enumerate(patient.regions):
            regions[hit] = np.where(region.inside(u[hit], v[hit]), k + 1, regions[hit])
        card = None
        if patient.card is not None:
            card = np.zeros(u.shape, bool)
            card[hit] = patient.card.inside(u[hit], v[hit])
        views.append(View(image, spot_px, tissue > SKIN, tissue, regions, card))
    truth = [r.truth() for r in patient.regions]
    return Capture(views, distance, patient.wound.area_mm2, truth)
