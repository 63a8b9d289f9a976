"""``telemed wound``: wound analysis (so far: segmentation of a photograph)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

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
