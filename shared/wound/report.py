"""One visit's wound report: the measurements as JSON and a rendered picture (the photograph
with the wound outline and tissue colours, beside the area trend with its fitted decay).

Colour is graded on the visit's *normalised* photograph (:func:`colour_reference`): the
redness, the wound bed's a* and the infected regions' masks and grades come from camera 1's
photograph with its white balance and exposure normalised on the visit's colour reference (a
grey card where ``card_mask`` has pixels, else the far skin; :func:`shared.wound.colour.
normalise_visit`), so visits under different light compare. The report's
``colour_reference`` says how: the reference (``card`` or ``far-skin``), its target colour
and the per-channel gains; where no reference is found (too little far skin in view, a black
card) the photograph is graded as taken and ``colour_reference`` says ``"reference":
"none"`` with the reason. The 3-D area and the regions' volumes are matched on the raw views
(the normalisation is one gain per channel, which the matching's NCC ignores), and the
tissue classes come from the raw photograph (the classifier was trained on photographs as
taken).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.vision.rig import Rig
from shared.wound import colour, volume
from shared.wound.area import AreaError, measure_wound
from shared.wound.progress import progress
from shared.wound.tissue import classify

#: Overlay colours (BGR) of the tissue classes.
TISSUE_BGR = {
    colour.GRANULATION: (60, 60, 230),
    colour.SLOUGH: (60, 220, 230),
    colour.NECROSIS: (40, 40, 40),
    colour.OTHER: (200, 200, 200),
}
TISSUE_NAMES = {colour.GRANULATION: "granulation", colour.SLOUGH: "slough",
                colour.NECROSIS: "necrosis", colour.OTHER: "other"}  # fmt: skip


def analyse(
    rig: Rig,
    photos: Sequence[NDArray[np.uint8]],
    mask: NDArray[np.bool_],
    distance_mm: float,
    history: Sequence[tuple[float, float]] = (),
    day: float = 0.0,
    previous: dict[str, Any] | None = None,
    card_mask: NDArray[np.bool_] | None = None,
) -> dict[str, Any]:
    """Measure the wound (``mask`` in camera 1's photograph) and put it in its history.

    The infected regions carry their 3-D area (``area_3d_mm2``) and volume (``volume_mm3``)
    and the grade from colour and volume (:mod:`shared.wound.volume`), ``infection`` the
    whole's (:func:`shared.wound.volume.summary`); where a region is larger than
    :data:`shared.wound.volume.MAX_AREA_MM2` (diffuse periwound erythema, not a region) or
    its skin cannot be matched, the colour regions stand alone and ``infection`` is ``None``.

    ``history`` holds earlier visits as (day, area mm^2); ``day`` is this visit's;
    ``previous`` is the last visit's result (this function's output), for the change of each
    tissue class (fractions and mm^2) and of the redness; its ``colour_reference`` target is
    this visit's when both used the same kind of reference (so a patient's visits are brought
    to one colour). ``card_mask`` ((H, W) bool, camera 1's photograph): the grey card's
    pixels, when one is in the scene. Colour: see the module docstring.
    """
    geometry = measure_wound(rig, photos, mask, distance_mm)
    cam = rig.cameras[0]
    px_per_mm = float(np.sqrt(cam.camera_matrix[0, 0] * cam.camera_matrix[1, 1])) / distance_mm
    tissue = classify(photos[0], mask)
    counts = {TISSUE_NAMES[k]: int((tissue == k).sum()) for k in TISSUE_NAMES}
    total = max(sum(counts.values()), 1)
    photo, reference = colour_reference(photos[0], mask, px_per_mm, card_mask, previous)
    redness = colour.infection_grade(photo, mask, px_per_mm)
    regions = colour.infected_regions(photo, mask, px_per_mm)
    region_rows: list[dict[str, Any]] = [r.to_json() for r in regions]
    infection = None
    if regions and all(r.area_mm2 <= volume.MAX_AREA_MM2 for r in regions):
        try:  # each region's 3-D area and volume, graded from colour and volume
            found = volume.measure_regions(rig, photos, mask, distance_mm, photo=photo)
            region_rows = [r.to_json() for r in found]
            infection = volume.summary(found, redness.grade)
        except AreaError:
            pass  # the colour regions stand, without volumes
    bed_a = float(colour.lab(photo)[..., 1][mask].mean())
    visits = [*history, (day, geometry.area_mm2)]
    trend = (
        progress([v[0] for v in visits], [v[1] for v in visits]).to_json()
        if len(visits) >= 2
        else None
    )
    fractions = {k: v / total for k, v in counts.items()}
    changes = None
    if previous is not None:
        before = previous.get("tissue_fractions", {})
        changes = {
            "tissue_fraction": {k: fractions[k] - float(before.get(k, 0.0)) for k in fractions},
            "tissue_mm2": {
                k: fractions[k] * geometry.area_mm2
                - float(before.get(k, 0.0)) * float(previous.get("area_mm2", 0.0))
                for k in fractions
            },
            "redness_delta_a": redness.delta_a - float(previous["redness"]["delta_a"]),
            "infection_grade": redness.grade - int(previous["redness"]["grade"]),
        }
    return {
        "day": day,
        "area_mm2": geometry.area_mm2,
        "projected_area_mm2": geometry.projected_area_mm2,
        "length_mm": geometry.length_mm,
        "width_mm": geometry.width_mm,
        "perimeter_mm": geometry.perimeter_mm,
        "tissue_fractions": fractions,
        "redness": {
            "delta_a": redness.delta_a,
            "grade": redness.grade,
            "erythema_index": redness.erythema_index,
            "wound_bed_a": bed_a,
        },  # fmt: skip
        "colour_reference": reference,
        "infected_regions": region_rows,
        "infection": infection,
        "progress": trend,
        "changes_since_previous": changes,
        "history": [{"day": d, "area_mm2": a} for d, a in visits],
    }


def colour_reference(
    photo: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    px_per_mm: float,
    card_mask: NDArray[np.bool_] | None = None,
    previous: dict[str, Any] | None = None,
) -> tuple[NDArray[np.uint8], dict[str, Any]]:
    """The photograph the visit's colour is graded on, and how it was normalised.

    Parameters
    ----------
    photo : (H, W, 3) uint8
        Camera 1's photograph, BGR, as taken.
    mask : (H, W) bool
        The wound.
    px_per_mm : float
        The photograph's scale at the skin, pixels per mm.
    card_mask : (H, W) bool, optional
        The grey card's pixels, where one is in the scene.
    previous : dict, optional
        The last visit's report: its ``colour_reference`` target (8-bit BGR) is taken when it
        used the kind of reference this visit uses.

    Returns
    -------
    photo : (H, W, 3) uint8
        Normalised (:func:`shared.wound.colour.normalise_visit`), or ``photo`` itself when no
        reference is found.
    reference : dict
        :meth:`shared.wound.colour.Normalisation.to_json`, or ``{"reference": "none",
        "reason": ...}`` (graded on the photograph as taken).
    """
    use_card = card_mask is not None and bool(card_mask.any())
    kind = "card" if use_card else "far-skin"
    before = (previous or {}).get("colour_reference") or {}
    target = None
    if before.get("reference") == kind and len(before.get("target_bgr") or ()) == 3:
        b, g, r = (float(v) for v in before["target_bgr"])
        target = (b, g, r)
    try:
        out, how = colour.normalise_visit(photo, mask, px_per_mm, card_mask, target)
    except colour.ColourError as exc:
        return photo, {"reference": "none", "reason": str(exc)}
    return out, how.to_json()


def render(
    photo: NDArray[np.uint8], mask: NDArray[np.bool_], result: dict[str, Any]
) -> NDArray[np.uint8]:
    """The photograph with tissue overlay and outline, beside the area trend plot."""
    tissue = classify(photo, mask)
    shown = photo.copy()
    for k, bgr in TISSUE_BGR.items():
        sel = tissue == k
        shown[sel] = (0.55 * shown[sel] + 0.45 * np.array(bgr)).astype(np.uint8)
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(shown, contours, -1, (255, 255, 255), 1, cv2.LINE_AA)
    text = f"area {result['area_mm2']:.0f} mm2  redness grade {result['redness']['grade']}"
    cv2.putText(
        shown, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA
    )
    return np.hstack([shown, _trend(result, photo.shape[0])])


def _trend(result: dict[str, Any], height: int, width: int = 360) -> NDArray[np.uint8]:
    panel = np.full((height, width, 3), 255, np.uint8)
    visits = result["history"]
    days = np.array([v["day"] for v in visits], np.float64)
    areas = np.array([v["area_mm2"] for v in visits], np.float64)
    trend = result.get("progress") or {}
    horizon = max(float(days.max()), float(trend.get("healing_day") or 0.0), 1.0) * 1.05
    top = float(areas.max()) * 1.1
    x0, y0, x1, y1 = 40, height - 30, width - 10, 20

    def at(d: float, a: float) -> tuple[int, int]:
        return int(x0 + (x1 - x0) * d / horizon), int(y0 - (y0 - y1) * a / top)

    cv2.line(panel, (x0, y0), (x1, y0), (0, 0, 0), 1)
    cv2.line(panel, (x0, y0), (x0, y1), (0, 0, 0), 1)
    k = trend.get("decay_per_day")
    if k:
        fit_t = np.linspace(0, horizon, 60)
        log_a0 = np.log(areas[0]) if len(areas) < 2 else np.polyfit(days, np.log(areas), 1)[1]
        pts = np.array([at(t, float(np.exp(log_a0 - k * t))) for t in fit_t], np.int32)
        cv2.polylines(panel, [pts.reshape(-1, 1, 2)], False, (200, 120, 0), 1, cv2.LINE_AA)
    for d, a in zip(days, areas, strict=True):
        cv2.circle(panel, at(float(d), float(a)), 4, (0, 0, 200), -1, cv2.LINE_AA)
    label = "area mm2 vs day"
    if trend.get("healing_day") is not None:
        label += f"; healed ~day {trend['healing_day']:.0f}"
    cv2.putText(panel, label, (x0, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return panel
