"""``telemed wound``: wound analysis (so far: segmentation of a photograph)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

app = typer.Typer(help="Wound analysis (the seed's intelligent system).", no_args_is_help=True)


@app.command()
def segment(
    image: Annotated[Path, typer.Argument(help="the photograph (PNG/JPEG, colour)")],
    out_mask: Annotated[Path, typer.Argument(metavar="OUT_MASK.png", help="0/255 mask to write")],
) -> None:
    """Segment the wound; prints JSON with its pixel area."""
    import cv2
    import numpy as np

    from shared.wound.segment import SegmentationError
    from shared.wound.segment import segment as run

    data = np.fromfile(str(image), dtype=np.uint8) if image.is_file() else None
    picture = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None else None
    if picture is None:
        raise SegmentationError(f"cannot read image {image}")
    mask = run(np.asarray(picture, np.uint8))
    ok, encoded = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    if not ok:
        raise SegmentationError(f"cannot encode the mask for {out_mask}")
    tmp = out_mask.with_name(out_mask.name + ".part")
    tmp.write_bytes(encoded.tobytes())
    tmp.replace(out_mask)
    h, w = mask.shape
    print(json.dumps({"width": w, "height": h, "wound_pixels": int(mask.sum())}))


def _read_mask(path: Path, shape: tuple[int, ...], what: str) -> NDArray[np.bool_]:
    """The 0/non-0 mask PNG at ``path`` as bool, which must be ``shape`` (the first photo's).

    Parameters
    ----------
    path : Path
        The mask image (grey or colour; read as grey, non-zero pixels are in).
    shape : tuple of int
        (H, W) of the first photograph.
    what : str
        The option's name for the error message.

    Returns
    -------
    (H, W) bool ndarray

    Raises
    ------
    SegmentationError
        When the file is missing, unreadable or not of ``shape``.
    """
    import cv2
    import numpy as np

    from shared.wound.segment import SegmentationError

    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    m = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data is not None and data.size else None
    if m is None:
        raise SegmentationError(f"cannot read {what} {path}")
    if m.shape != tuple(shape):
        raise SegmentationError(
            f"{what} {path} is {m.shape[1]}x{m.shape[0]}, the first photo {shape[1]}x{shape[0]}"
        )
    return np.asarray(m > 0)


@app.command()
def report(
    photos: Annotated[list[Path], typer.Argument(help="photo i is camera i's view")],
    rig: Annotated[Path, typer.Option(help="RIG.json")],
    distance_mm: Annotated[float, typer.Option(help="the laser distance of this visit, mm")],
    out_json: Annotated[Path, typer.Option(help="the measurements")],
    out_image: Annotated[Path, typer.Option(help="the rendered report (PNG)")],
    mask: Annotated[
        Path | None, typer.Option(help="camera 1's wound mask (default: segment)")
    ] = None,
    history: Annotated[
        Path | None, typer.Option(help="earlier visits: JSON [[day, mm2], ...]")
    ] = None,
    day: Annotated[float, typer.Option(help="this visit's day (since the first visit)")] = 0.0,
    previous: Annotated[Path | None, typer.Option(help="the last visit's report JSON")] = None,
    card_mask: Annotated[
        Path | None,
        typer.Option(
            help="camera 1's grey-card mask (PNG, the first photo's size): the colour reference"
        ),
    ] = None,
) -> None:
    """Measure a visit's wound in 3-D, grade it, put it in its history; JSON + picture."""
    import cv2
    import numpy as np

    from shared.vision.rig import Rig
    from shared.wound.report import analyse, render
    from shared.wound.segment import SegmentationError, segment

    views = []
    for path in photos:
        data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
        image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None else None
        if image is None:
            raise SegmentationError(f"cannot read image {path}")
        views.append(np.asarray(image, np.uint8))
    if mask is not None:
        wound = _read_mask(mask, views[0].shape[:2], "mask")
    else:
        wound = segment(views[0])
    card = None if card_mask is None else _read_mask(card_mask, views[0].shape[:2], "card mask")
    past: list[tuple[float, float]] = []
    if history is not None:
        try:
            past = [(float(d), float(a)) for d, a in json.loads(history.read_text())]
        except (OSError, ValueError, TypeError) as exc:
            raise SegmentationError(f"cannot read history {history}: {exc}") from None
    before = None
    if previous is not None:
        try:
            before = json.loads(previous.read_text())
            float(before["redness"]["delta_a"])
        except (OSError, ValueError, TypeError, KeyError) as exc:
            raise SegmentationError(f"cannot read the previous report {previous}: {exc}") from None
    result = analyse(Rig.load(rig), views, wound, distance_mm, past, day, before, card)
    out_json.write_text(json.dumps(result, indent=2) + "\n")
    if not cv2.imwrite(str(out_image), render(views[0], wound, result)):
        raise SegmentationError(f"cannot write {out_image}")
    print(json.dumps({"area_mm2": result["area_mm2"], "progress": result["progress"]}))
