"""The composite ROI frame: exact ROI, lossy rest, layers, masks, losses; lossy images."""

from __future__ import annotations

import numpy as np
import pytest

from shared.codec.composite import (
    CompositeDecoder,
    CompositeEncoder,
    decode_image,
    encode_image,
)
from shared.codec.framecoder import ROI
from shared.codec.lossless import CodecError
from shared.codec.lossy import MissingReference
from tests.shared.codec.lossy_clips import clip, psnr

H, W = 76, 100


def ellipse(cy: float, cx: float, ry: float, rx: float) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    return ((yy - cy) / ry) ** 2 + ((xx - cx) / rx) ** 2 < 1


def run(codec: str, frames: list, masks: list) -> tuple[list, dict]:
    enc = CompositeEncoder(W, H, codec=codec, qp=30, gop=12)  # type: ignore[arg-type]
    units = []
    for f, m in zip(frames, masks, strict=True):
        units += enc.encode(f, m)
    units += enc.flush()
    dec = CompositeDecoder()
    return units, {(o := dec.decode(u.data)).frame: o for u in units}


@pytest.mark.parametrize("codec", ["seed", "x264"])
def test_roi_is_exact_and_the_rest_lossy(codec: str) -> None:
    frames = clip(9)
    mask = ellipse(38, 50, 25, 30)
    units, out = run(codec, frames, [mask] * 9)
    assert sorted(out) == list(range(9))
    for i, f in enumerate(frames):
        chroma = out[i].mask is not None and out[i].mask.shape == (H, W)
        assert chroma
        assert np.array_equal(out[i].planes[0][mask], f[0][mask])
        cm = mask.reshape(H // 2, 2, W // 2, 2).any(axis=(1, 3))
        assert np.array_equal(out[i].planes[1][cm], f[1][cm])
        assert np.array_equal(out[i].planes[2][cm], f[2][cm])
        assert 30 < psnr(out[i].planes[0][~mask], f[0][~mask]) < 60
    assert all(u.lossless_bytes > 0 and u.lossy_bytes > 0 for u in units)
    if codec == "seed":  # the encoder's reconstruction is the decoder's
        for u in units:
            assert all(
                np.array_equal(a, b) for a, b in zip(u.planes, out[u.frame].planes, strict=True)
            )


def test_roi_blocks_are_not_coded_twice() -> None:
    frames = clip(4)
    mask = np.zeros((H, W), bool)
    mask[0:64, 16:96] = True  # 4 x 5 macroblocks wholly inside
    from shared.codec.lossy import SeedEncoder, overlay_for

    enc = SeedEncoder(W, H, qp=30)
    with_roi = enc.encode(frames[0], overlay_for(mask, frames[0]))[0]
    plain = SeedEncoder(W, H, qp=30).encode(frames[0])[0]
    assert with_roi.mb_types[ROI] == 4 * 5 == (with_roi.mb_map == ROI).sum()
    assert len(with_roi.data) < 0.7 * len(plain.data)
    units, _ = run("seed", frames, [mask] * 4)
    units_x, _ = run("x264", frames, [mask] * 4)
    plain_x, _ = run("x264", frames, [None] * 4)
    assert sum(u.lossy_bytes for u in units_x) < sum(u.lossy_bytes for u in plain_x)


def test_mask_changes_and_lost_mask_units() -> None:
    frames = clip(8)
    masks = [ellipse(30, 40, 15, 15)] * 4 + [ellipse(40, 60, 20, 25)] * 4
    units, out = run("seed", frames, masks)
    for i in range(8):
        assert np.array_equal(out[i].mask, masks[i])
        assert np.array_equal(out[i].planes[0][masks[i]], frames[i][0][masks[i]])
    # without the unit that brought the new mask, the next ones cannot be trusted
    carrier = next(u for u in units if u.frame >= 4 and not u.key and u.lossless_bytes > 200)
    dec = CompositeDecoder()
    errors = 0
    for u in units:
        if u is carrier:
            continue
        try:
            dec.decode(u.data)
        except MissingReference:
            errors += 1
    assert errors >= 1


def test_damaged_composite_units() -> None:
    units, _ = run("seed", clip(3), [ellipse(38, 50, 20, 20)] * 3)
    dec = CompositeDecoder()
    bad = bytearray(units[0].data)
    bad[40] ^= 1
    for data, message in [
        (bytes(bad), "checksum"),
        (units[0].data[:12], "truncated"),
        (b"ZZ" + units[0].data[2:], "bad magic"),
    ]:
        with pytest.raises(CodecError, match=message):
            dec.decode(data)
    with pytest.raises(MissingReference):
        dec.decode(units[1].data)  # its reference (unit 0) was never decoded
    for u in units:
        dec.decode(u.data)


@pytest.mark.parametrize("codec", ["seed", "x264"])
@pytest.mark.parametrize("colour", [False, True])
def test_lossy_images_keep_their_roi_exact(codec: str, colour: bool) -> None:
    rng = np.random.default_rng(3)
    f = clip(1, h=61, w=83)[0][0]  # odd sizes
    image = np.stack([f, np.roll(f, 3, 1), 255 - f], -1) if colour else f
    image = np.clip(image.astype(int) + rng.integers(-2, 3, image.shape), 0, 255).astype(np.uint8)
    mask = np.zeros((61, 83), bool)
    mask[10:40, 20:70] = True
    data = encode_image(image, 30, mask, codec)  # type: ignore[arg-type]
    out, got_mask = decode_image(data)
    assert out.shape == image.shape and got_mask is not None and np.array_equal(got_mask, mask)
    assert np.array_equal(out[mask], image[mask])
    assert psnr(out[~mask], image[~mask]) > 28
    plain, none = decode_image(encode_image(image, 30, None, codec))  # type: ignore[arg-type]
    assert none is None and psnr(plain, image) > 28
    with pytest.raises(CodecError, match="bad magic"):
        decode_image(b"XX" + data[2:])


@pytest.mark.parametrize("codec", ["seed", "x264"])
def test_every_unit_decodes_from_its_last_key_unit(codec: str) -> None:
    """A key unit without the ROI (a forced key between exact pictures) is a decoder's
    starting point: the next exact picture sends its mask again instead of pointing at one
    sent before that key (the server decodes a frame from its last key unit)."""
    frames = clip(6)
    mask = ellipse(38, 50, 20, 25)
    enc = CompositeEncoder(W, H, codec=codec, qp=30, gop=60)  # type: ignore[arg-type]
    units = list(enc.encode(frames[0], mask)) + list(enc.encode(frames[1], None))
    enc.request_key()
    units += enc.encode(frames[2], None)  # a key unit without the ROI
    for f in frames[3:]:
        units += enc.encode(f, mask)  # the same mask as picture 0
    units += enc.flush()
    keys = [u.frame for u in units if u.key]
    assert 2 in keys
    whole = CompositeDecoder()
    clean = {(o := whole.decode(u.data)).frame: o for u in units}
    dec = CompositeDecoder()
    start = units.index(next(u for u in units if u.frame == 2))
    out = sorted((dec.decode(u.data) for u in units[start:]), key=lambda o: o.frame)
    assert [o.frame for o in out] == [2, 3, 4, 5]
    assert out[0].mask is None  # the key unit carries no ROI
    for o in out[1:]:
        assert o.mask is not None and np.array_equal(o.mask, mask)
        assert np.array_equal(o.planes[0][mask], frames[o.frame][0][mask])
    # from the key unit on, each picture is the one the whole stream's decode gives
    for o in out:
        assert all(
            np.array_equal(a, b) for a, b in zip(o.planes, clean[o.frame].planes, strict=True)
        ), o.frame
        assert (o.mask is None) == (clean[o.frame].mask is None)


@pytest.mark.parametrize("codec", ["seed", "x264"])
def test_a_refused_picture_leaves_the_stream_whole(codec: str) -> None:
    """A picture of the wrong size is refused before either layer sees it: the pictures
    after it are numbered on, and each unit's exact layer is its own picture's (the seed
    layer once numbered the next picture after the refused one and coded that one's ROI)."""
    frames = clip(5)
    mask = ellipse(38, 50, 20, 25)
    enc = CompositeEncoder(W, H, codec=codec, qp=30, gop=12)  # type: ignore[arg-type]
    units = list(enc.encode(frames[0], mask))
    with pytest.raises(CodecError, match="4:2:0 planes"):
        enc.encode([p[:-2] for p in frames[1]], mask)
    for f in frames[1:]:
        units += enc.encode(f, mask)
    units += enc.flush()
    dec = CompositeDecoder()
    out = {(o := dec.decode(u.data)).frame: o for u in units}
    assert sorted(out) == [0, 1, 2, 3, 4]
    for i, f in enumerate(frames):
        assert np.array_equal(out[i].planes[0][mask], f[0][mask])


def test_both_lossy_layers_behind_one_protocol() -> None:
    """The composite composes its lossy layer: the seed's coder and libx264 answer the same
    calls (a run-time bit rate only where the coder can take one)."""
    seed = CompositeEncoder(W, H, codec="seed", qp=30).layer
    x264 = CompositeEncoder(W, H, codec="x264", qp=30).layer
    assert (seed.codec, x264.codec) == ("seed", "x264")
    assert seed.set_bitrate(3e5) is False and seed.bitrate is None
    assert x264.set_bitrate(3e5, vbv_s=0.5) is True and x264.pending_bitrate == 3e5
    frames = clip(2)
    for layer in (seed, x264):
        layer.request_key()
        units = layer.encode(frames[0], None) + layer.encode(frames[1], None) + layer.flush()
        assert sorted(u.frame for u in units) == [0, 1] and units[0].key
    assert x264.bitrate == 3e5 and x264.pending_bitrate is None  # taken at the key picture
    with pytest.raises(CodecError, match="seed or x264"):
        CompositeEncoder(W, H, codec="vp9")  # type: ignore[arg-type]
