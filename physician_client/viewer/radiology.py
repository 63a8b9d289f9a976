"""A radiology image (a DICOM file from the file server) rendered for the screen.

Pure: bytes of a DICOM Part-10 file in, PNG bytes out. Grey images go through the file's
modality LUT (Rescale Slope / Intercept: Hounsfield units for CT) and its VOI LUT or
window (Window Center / Width, the first of several), else the stored values' own range,
to 8 bits; ``MONOCHROME1`` is inverted (its low values are white). Colour images are
converted to RGB (YBR_FULL and YBR_FULL_422 included). Multi-frame files show one frame.
A file pydicom cannot decode (a compressed transfer syntax without its handler installed,
damaged pixel data) is refused with :class:`RadiologyImageError`, never half drawn.
"""

from __future__ import annotations

import io
import warnings
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import RecordError


class RadiologyImageError(RecordError):
    """The DICOM file holds no image this viewer can draw."""

    status = 422
    title = "Radiology image not displayable"
    slug = "radiology-image"


def _grey(ds: Any, pixels: NDArray[Any]) -> NDArray[np.uint8]:
    from pydicom.pixels.processing import apply_modality_lut, apply_voi_lut

    values = np.asarray(apply_modality_lut(pixels, ds), dtype=np.float64)
    if "WindowCenter" in ds or "VOILUTSequence" in ds:
        values = np.asarray(apply_voi_lut(values, ds, index=0), dtype=np.float64)
    low, high = float(values.min()), float(values.max())
    scaled = (values - low) * (255.0 / (high - low)) if high > low else np.zeros_like(values)
    out = np.clip(np.rint(scaled), 0, 255).astype(np.uint8)
    if str(ds.get("PhotometricInterpretation", "")) == "MONOCHROME1":
        out = 255 - out
    return out


def render_png(data: bytes, frame: int = 0) -> bytes:
    """The image of a DICOM file as PNG (8-bit grey or RGB).

    Parameters
    ----------
    data : bytes
        A DICOM Part-10 file.
    frame : int
        Which frame of a multi-frame image (0-based).

    Raises
    ------
    RadiologyImageError
        No pixel data, an undecodable one, or ``frame`` out of range.
    """
    import pydicom
    from pydicom.pixels.processing import convert_color_space

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ds = pydicom.dcmread(io.BytesIO(data))
            if "PixelData" not in ds:
                raise RadiologyImageError("the DICOM file holds no image (no pixel data)")
            pixels = np.asarray(ds.pixel_array)
    except RadiologyImageError:
        raise
    except Exception as exc:  # pydicom raises many kinds for undecodable pixel data
        raise RadiologyImageError(
            f"the image cannot be decoded here ({type(exc).__name__})"
        ) from None
    frames = int(ds.get("NumberOfFrames", 1) or 1)
    samples = int(ds.get("SamplesPerPixel", 1) or 1)
    if frames > 1:
        if not 0 <= frame < frames:
            raise RadiologyImageError(f"frame {frame} is outside 0..{frames - 1}")
        pixels = pixels[frame]
    elif frame != 0:
        raise RadiologyImageError("the image has one frame: 0")
    image: NDArray[np.uint8]
    if samples == 1:
        image = _grey(ds, pixels)
    else:
        photometric = str(ds.get("PhotometricInterpretation", "RGB"))
        if photometric.startswith("YBR"):
            pixels = convert_color_space(pixels, photometric, "RGB")
        if pixels.dtype != np.uint8:
            top = float(pixels.max()) or 1.0
            pixels = np.clip(pixels * (255.0 / top), 0, 255)
        image = np.asarray(
            cv2.cvtColor(np.ascontiguousarray(pixels, dtype=np.uint8), cv2.COLOR_RGB2BGR),
            dtype=np.uint8,
        )
    ok, png = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RadiologyImageError("the image could not be written as PNG")
    return bytes(png)
