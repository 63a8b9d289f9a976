"""Radiology images drawn for the viewer: windowing, inversion, colour, frames, refusals."""

from __future__ import annotations

import io

import cv2
import numpy as np
import pytest
from pydicom import dcmread

from physician_client.viewer.radiology import RadiologyImageError, render_png
from tests.file_server.test_radiology_api import make_dicom


def _png(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image is not None
    return np.asarray(image)


def _resave(data: bytes, **attrs: object) -> bytes:
    ds = dcmread(io.BytesIO(data))
    for key, value in attrs.items():
        setattr(ds, key, value)
    out = io.BytesIO()
    ds.save_as(out, enforce_file_format=True)
    return out.getvalue()


def test_grey_image_spans_the_screen_range() -> None:
    img = _png(render_png(make_dicom()))
    assert img.shape == (12, 16) and img.dtype == np.uint8
    raw = (np.arange(12 * 16) * 17 % 4096).reshape(12, 16)
    assert img.min() == 0 and img.max() == 255
    assert np.array_equal(np.argsort(img.ravel(), kind="stable"),
                          np.argsort(raw.ravel(), kind="stable"))  # fmt: skip


def test_the_files_window_is_applied() -> None:
    # window 1000 +- 100: everything below 900 black, above 1100 white
    data = _resave(make_dicom(), WindowCenter=1000, WindowWidth=200)
    img = _png(render_png(data)).astype(int)
    raw = (np.arange(12 * 16) * 17 % 4096).reshape(12, 16)
    assert (img[raw < 890] == 0).all() and (img[raw > 1110] == 255).all()
    mid = img[(raw > 920) & (raw < 1080)]
    assert mid.size and ((mid > 0) & (mid < 255)).all()


def test_monochrome1_is_inverted() -> None:
    normal = _png(render_png(make_dicom())).astype(int)
    inverted = _png(render_png(_resave(make_dicom(), PhotometricInterpretation="MONOCHROME1")))
    assert np.array_equal(inverted.astype(int), 255 - normal)


def test_colour_and_frames() -> None:
    rgb = np.zeros((2, 12, 16, 3), np.uint8)
    rgb[0, ..., 0] = 200  # frame 0 red, frame 1 blue
    rgb[1, ..., 2] = 150
    data = make_dicom(SamplesPerPixel=3, PhotometricInterpretation="RGB", PlanarConfiguration=0,
                      BitsAllocated=8, BitsStored=8, HighBit=7, NumberOfFrames=2,
                      PixelData=rgb.tobytes())  # fmt: skip
    first, second = _png(render_png(data, 0)), _png(render_png(data, 1))
    assert tuple(first[0, 0]) == (0, 0, 200)  # BGR
    assert tuple(second[0, 0]) == (150, 0, 0)
    with pytest.raises(RadiologyImageError, match="outside 0..1"):
        render_png(data, 2)


@pytest.mark.parametrize(
    "data",
    [make_dicom(PixelData=None), make_dicom(PixelData=b"\x00" * 10), b"not a dicom file"],
    ids=["no-pixels", "short-pixels", "not-dicom"],
)
def test_undrawable_files_are_refused(data: bytes) -> None:
    with pytest.raises(RadiologyImageError):
        render_png(data)
