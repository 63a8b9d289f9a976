"""The lossless ROI coder: exact round trips (every variant, the seed's letter included,
gray 8/16-bit, RGB, ROIs), the flags, the mapping and colour transform, compression that
beats the anchors, and bad streams."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from shared.codec.lossless import (
    FLAG_AUTO,
    FLAG_JOINT,
    FLAG_JOINT_FULL,
    FLAG_ML,
    FLAG_NO_CORRECTION,
    CodecError,
    LosslessOptions,
    decode,
    encode,
    rct_forward,
    rct_inverse,
)
from shared.codec.masks import polygon_mask, rectangle_mask

DATA = Path(__file__).parents[2] / "data" / "images"
VARIANTS = [
    LosslessOptions(),
    LosslessOptions(predictor="med"),
    LosslessOptions(predictor="gap"),
    LosslessOptions(correction=False),
    LosslessOptions(joint=True),
    LosslessOptions(colour_transform=False),
    *(
        SEED_ML := LosslessOptions(estimate="ml"),
        SEED_JOINT4 := LosslessOptions(joint=True, joint_alphabet="full"),
        SEED := LosslessOptions(estimate="ml", joint=True, joint_alphabet="full"),
        LosslessOptions(predictor="med", estimate="ml", colour_transform=False),
    ),
]


def gray() -> np.ndarray:
    return np.asarray(cv2.imread(str(DATA / "camera.png"), cv2.IMREAD_GRAYSCALE))


def colour() -> np.ndarray:
    bgr = cv2.imread(str(DATA / "4.1.05.png"))
    assert bgr is not None
    return np.asarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


@pytest.mark.parametrize("options", VARIANTS, ids=lambda o: f"{o.flags:02x}")
@pytest.mark.parametrize("kind", ["gray", "rgb", "gray16"])
def test_round_trip_whole_and_masked(options: LosslessOptions, kind: str) -> None:
    image = {"gray": gray, "rgb": colour}.get(kind, lambda: gray().astype(np.uint16) * 251)()
    whole = decode(encode(image, None, options))
    assert whole.image.dtype == image.dtype and np.array_equal(whole.image, image)
    assert whole.mask.all()
    mask = polygon_mask(image.shape[:2], [(30, 20), (220, 60), (200, 230), (40, 180)])
    part = decode(encode(image, mask, options))
    assert np.array_equal(part.mask, mask)
    assert np.array_equal(part.image[mask], image[mask]) and not part.image[~mask].any()


def test_rectangle_roi_and_roi_costs_only_its_pixels() -> None:
    image = gray()
    whole = len(encode(image))
    box = len(encode(image, (64, 64, 128, 128)))
    assert box < 0.4 * whole  # a quarter of the pixels, plus context start-up
    got = decode(encode(image, (64, 64, 128, 128)))
    assert np.array_equal(got.mask, rectangle_mask(image.shape, 64, 64, 128, 128))
    assert np.array_equal(got.image[64:192, 64:192], image[64:192, 64:192])


def test_compresses_better_than_png_and_jpeg_ls() -> None:
    import imagecodecs as ic

    image = gray()
    ours = len(encode(image))
    assert ours < len(ic.jpegls_encode(image)) < len(ic.png_encode(image, level=9))
    rgb = colour()
    j2k = len(ic.jpeg2k_encode(rgb, level=0, reversible=True, mct=True))
    assert len(encode(rgb)) < j2k


def test_rct_is_reversible_everywhere() -> None:
    values = np.arange(0, 256, 5, dtype=np.uint8)
    r, g, b = np.meshgrid(values, values, values, indexing="ij")
    rgb = np.stack([r.ravel(), g.ravel(), b.ravel()], axis=-1).reshape(-1, 1, 3)
    y, cb, cr = rct_forward(rgb)
    assert y.min() >= 0 and y.max() <= 255 and cb.min() >= 0 and cb.max() <= 510
    assert np.array_equal(rct_inverse(y, cb, cr), rgb)


@given(
    arrays(np.uint8, st.tuples(st.integers(1, 24), st.integers(1, 24))),
    st.sampled_from(VARIANTS),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=60, deadline=None)
def test_random_images_and_masks_round_trip(
    image: np.ndarray, options: LosslessOptions, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random(image.shape) < rng.uniform(0.05, 1.0)
    if not mask.any():
        mask[0, 0] = True
    got = decode(encode(image, mask, options))
    assert np.array_equal(got.image[mask], image[mask]) and np.array_equal(got.mask, mask)


@given(arrays(np.uint16, st.tuples(st.integers(1, 12), st.integers(1, 12))))
@settings(max_examples=30, deadline=None)
def test_random_16_bit_images(image: np.ndarray) -> None:
    assert np.array_equal(decode(encode(image)).image, image)


def test_refuses_bad_images_and_rois() -> None:
    with pytest.raises(CodecError, match="need 8- or 16-bit gray"):
        encode(np.zeros((4, 4), np.float32))
    with pytest.raises(CodecError, match="need 8- or 16-bit gray"):
        encode(np.zeros((4, 4, 4), np.uint8))
    with pytest.raises(CodecError, match="not inside"):
        encode(np.zeros((4, 4), np.uint8), (2, 2, 5, 1))
    with pytest.raises(CodecError, match="empty"):
        encode(np.zeros((4, 4), np.uint8), np.zeros((4, 4), np.bool_))
    with pytest.raises(CodecError, match="bool array"):
        encode(np.zeros((4, 4), np.uint8), np.ones((3, 4), np.bool_))


@given(
    arrays(np.uint8, st.tuples(st.integers(1, 16), st.integers(1, 16), st.just(3))),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=60, deadline=None)
def test_random_colour_images_and_masks_round_trip(image: np.ndarray, seed: int) -> None:
    """Outside the ROI the colour planes hold predictions whose inverse RCT may leave
    0..255: that must not be taken for corruption (a bug the benchmark found)."""
    rng = np.random.default_rng(seed)
    mask = rng.random(image.shape[:2]) < rng.uniform(0.05, 1.0)
    mask.flat[rng.integers(mask.size)] = True
    got = decode(encode(image, mask))
    assert np.array_equal(got.image[mask], image[mask]) and not got.image[~mask].any()


def test_seed_variants_are_their_own_streams_and_flags() -> None:
    """seed-ml / seed-joint4 write flag bits 5 / 6 (the default's flags byte and output are
    what they were), and code differently from the default and from each other."""
    assert LosslessOptions().flags == FLAG_AUTO  # old streams: bits 5 and 6 clear
    assert SEED_ML.flags == FLAG_AUTO | FLAG_ML
    assert SEED_JOINT4.flags == FLAG_AUTO | FLAG_JOINT | FLAG_JOINT_FULL
    for options in VARIANTS:
        assert LosslessOptions.from_flags(options.flags) == options
    image = gray()
    streams = {o: encode(image, None, o) for o in (LosslessOptions(), SEED_ML, SEED_JOINT4, SEED)}
    assert len({s[15:] for s in streams.values()}) == 4  # the payloads differ
    for options, data in streams.items():
        assert data[6] == options.flags
        assert np.array_equal(decode(data).image, image)
    # small but not free: within a few per cent of the default (benchmarks/README.md)
    assert len(streams[SEED_ML]) < 1.1 * len(streams[LosslessOptions()])
    assert len(streams[SEED_JOINT4]) < 1.15 * len(streams[LosslessOptions()])


@pytest.mark.parametrize(
    "flags",
    [
        FLAG_ML | FLAG_NO_CORRECTION,  # an ML correction without the correction
        FLAG_JOINT_FULL,  # the full joint alphabet without joint coding
        FLAG_ML | FLAG_JOINT,  # ML with the ternary joint code
        0x80,
    ],
)
def test_contradictory_and_unknown_seed_flags_are_refused(flags: int) -> None:
    data = bytearray(encode(gray()[:16, :16], None, LosslessOptions(predictor="gap")))
    data[6] = flags
    with pytest.raises(CodecError, match="coder flags"):
        decode(bytes(data))


def test_contradictory_seed_options_are_refused() -> None:
    with pytest.raises(CodecError, match="needs correction"):
        LosslessOptions(estimate="ml", correction=False)
    with pytest.raises(CodecError, match="needs joint"):
        LosslessOptions(joint_alphabet="full")
    with pytest.raises(CodecError, match="per symbol"):
        LosslessOptions(estimate="ml", joint=True)


@given(
    arrays(np.uint16, st.tuples(st.integers(1, 12), st.integers(1, 12))),
    st.sampled_from([SEED_ML, SEED_JOINT4, SEED]),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=40, deadline=None)
def test_random_16_bit_images_seed_variants(
    image: np.ndarray, options: LosslessOptions, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random(image.shape) < rng.uniform(0.05, 1.0)
    mask.flat[rng.integers(mask.size)] = True
    got = decode(encode(image, mask, options))
    assert np.array_equal(got.image[mask], image[mask]) and np.array_equal(got.mask, mask)


@given(
    arrays(np.uint8, st.tuples(st.integers(1, 16), st.integers(1, 16), st.just(3))),
    st.sampled_from([SEED_ML, SEED_JOINT4, SEED]),
    st.integers(0, 2**32 - 1),
)
@settings(max_examples=40, deadline=None)
def test_random_colour_images_seed_variants(
    image: np.ndarray, options: LosslessOptions, seed: int
) -> None:
    rng = np.random.default_rng(seed)
    mask = rng.random(image.shape[:2]) < rng.uniform(0.05, 1.0)
    mask.flat[rng.integers(mask.size)] = True
    got = decode(encode(image, mask, options))
    assert np.array_equal(got.image[mask], image[mask]) and not got.image[~mask].any()


def test_seed_ml_estimate_ignores_outliers() -> None:
    """A ramp that wraps modulo 256: GAP's residual is 0 except at the wraps. The mean
    correction is pulled away by the wraps' large residuals, the most probable residual (the
    ML estimate) stays 0: seed-ml codes it far smaller, and smaller than no correction."""
    x = np.arange(256)
    image = ((x[None, :] * 3 + x[:, None] * 5) % 256).astype(np.uint8)
    ml = encode(image, None, LosslessOptions(predictor="gap", estimate="ml"))
    mean = encode(image, None, LosslessOptions(predictor="gap"))
    off = encode(image, None, LosslessOptions(predictor="gap", correction=False))
    assert np.array_equal(decode(ml).image, image)
    assert len(ml) < 0.9 * len(off) and len(ml) < 0.2 * len(mean)


@pytest.mark.parametrize("name", ["camera.png", "4.1.05.png"])
def test_encodings_are_the_recorded_bytes(name: str) -> None:
    """The default's streams as the coder wrote them before its kernels were rewritten for
    speed (issue 17): a faster kernel must code the same bytes."""
    import hashlib

    image = gray() if name == "camera.png" else colour()
    mask = polygon_mask(image.shape[:2], [(30, 20), (220, 60), (200, 230), (40, 180)])
    got = [hashlib.sha256(encode(image, roi, o)).hexdigest()[:16] for roi in (None, mask)
           for o in (LosslessOptions(), LosslessOptions(predictor="med", joint=True))]  # fmt: skip
    assert got == RECORDED[name]


#: sha256 (first 16 hex digits) of the streams: whole image, then the polygon ROI; default
#: options, then MED with the joint coding of four.
RECORDED = {
    "camera.png": ["e8805f1b450390a8", "1c95f17972300811", "c88e09789135b4a7", "56acc7a3fc7cc545"],
    "4.1.05.png": ["51049207c6ca2c84", "5a573ffe5b241ba1", "25a7910cde490757", "159dcfaf5b6b92eb"],
}


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 2**32 - 1))
def test_fast_kernels_match_the_state_array_kernel(seed: int) -> None:
    """The per-symbol encoder/decoder kernels (coder state in scalars) and the kernel that
    codes through the state array code the same bytes and levels, and decode alike."""
    from shared.codec import planecoder
    from shared.codec.rangecoder import finish, new_decoder, new_encoder, new_model

    rng = np.random.default_rng(seed)
    h, w = int(rng.integers(1, 40)), int(rng.integers(1, 40))
    maxval = int(rng.choice([1, 255, 510, 1000, 65535]))
    plane = np.minimum(np.cumsum(rng.integers(0, 9, (h, w)), axis=1) * rng.integers(1, 40), maxval)
    plane = plane.astype(np.int32)
    mask = (rng.random((h, w)) < rng.uniform(0.1, 1.0)).astype(np.uint8)
    side = rng.integers(0, 4, (h, w)).astype(np.uint8)
    pred, bias = int(rng.integers(0, 2)), bool(rng.integers(0, 2))
    outs = []
    for kernel in (planecoder.code_plane, planecoder._code_plane_joint):
        st_, buf = new_encoder(), np.zeros(8 * h * w + 64, np.uint8)
        level = np.zeros((h, w), np.uint8)
        kernel(plane, mask, side, maxval, pred, bias, False, False, st_, buf, new_model(
            planecoder.model_size()), level)  # fmt: skip
        data = buf[: finish(st_, buf)].copy()
        back, level2 = np.zeros((h, w), np.int32), np.zeros((h, w), np.uint8)
        dst = new_decoder(data)
        kernel(back, mask, side, maxval, pred, bias, False, True, dst, data, new_model(
            planecoder.model_size()), level2)  # fmt: skip
        assert dst[3] == 0 and np.array_equal(back[mask > 0], plane[mask > 0])
        outs.append((data.tobytes(), level.tobytes(), level2.tobytes(), back.tobytes()))
    assert outs[0] == outs[1]


def test_masked_planes_on_two_threads_are_the_one_thread_bytes() -> None:
    from shared.codec.lossless import decode_masked, encode_masked

    image = colour()
    planes = [np.ascontiguousarray(image[..., i]) for i in range(3)]
    ms = [polygon_mask(image.shape[:2], [(30, 20), (220, 60), (200, 230), (40, 180)])] * 3
    ms[2] = np.zeros_like(ms[2])
    one = encode_masked(planes, ms)
    assert encode_masked(planes, ms, threads=2) == one
    for a, b in zip(decode_masked(one, ms, threads=2), decode_masked(one, ms), strict=True):
        assert np.array_equal(a, b)
