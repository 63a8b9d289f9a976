"""The seed's lossy coder: its H.264 tools, determinism, GOP and rate control, losses."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from shared.codec import dcplane, intra, transform
from shared.codec.framecoder import I16, INTRA
from shared.codec.lossless import CodecError
from shared.codec.lossy import (
    KIND_B,
    KIND_I,
    KIND_P,
    MissingReference,
    SeedDecoder,
    SeedEncoder,
    parse_unit,
)
from tests.shared.codec.lossy_clips import clip, psnr

CF = np.array([[1, 1, 1, 1], [2, 1, -1, -2], [1, -1, -1, 1], [1, -2, 2, -1]])


@numba.njit(cache=True)
def _fwd(x: np.ndarray) -> np.ndarray:
    w = np.empty(16, np.int32)
    transform.forward(x, w)
    return w


@numba.njit(cache=True)
def _chain(x: np.ndarray, qp: int) -> np.ndarray:
    w = np.empty(16, np.int32)
    z = np.empty(16, np.int32)
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    transform.forward(x, w)
    transform.quantise(w, qp, 3, 0, z)
    transform.dequantise(z, qp, d)
    transform.inverse(d, r)
    return r


def _h264_inverse(d: np.ndarray) -> np.ndarray:
    """The standard's inverse transform (8.5.12.2) written out on a (4, 4) array."""

    def rows(m: np.ndarray) -> np.ndarray:
        out = np.empty_like(m)
        for i in range(4):
            a, b, c, e = m[i]
            e0, e1, e2, e3 = a + c, a - c, (b >> 1) - e, b + (e >> 1)
            out[i] = [e0 + e3, e1 + e2, e1 - e2, e0 - e3]
        return out

    return (rows(rows(d).T).T + 32) >> 6


def test_core_transform_is_h264s() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        x = rng.integers(-255, 256, 16).astype(np.int32)
        assert np.array_equal(_fwd(x).reshape(4, 4), CF @ x.reshape(4, 4) @ CF.T)
        d = rng.integers(-2000, 2000, (4, 4)).astype(np.int32)
        r = np.empty(16, np.int32)
        numba.njit(lambda d, r: transform.inverse(d, r))(d.ravel().copy(), r)
        assert np.array_equal(r.reshape(4, 4), _h264_inverse(d))


@pytest.mark.parametrize("qp", [0, 12, 24, 36, 48])
def test_quantiser_error_follows_the_step(qp: int) -> None:
    rng = np.random.default_rng(qp)
    err = [
        np.mean((_chain(x, qp) - x) ** 2) for x in rng.integers(-60, 60, (400, 16)).astype(np.int32)
    ]
    step = 0.625 * 2 ** (qp / 6)  # H.264's Qstep
    assert np.mean(err) < max(step**2 / 12 * 1.25, 0.05)
    assert transform.chroma_qp(qp) <= qp and transform.chroma_qp(51) == 39


def test_intra_modes() -> None:
    nb = np.array([50] + [10, 20, 30, 40, 60, 70, 80, 90] + [1, 2, 3, 4], np.int32)
    out = np.empty(16, np.int32)
    intra.predict4(nb, intra.V, True, True, out)
    assert np.array_equal(out.reshape(4, 4), np.tile([10, 20, 30, 40], (4, 1)))
    intra.predict4(nb, intra.H, True, True, out)
    assert np.array_equal(out.reshape(4, 4), np.repeat([[1], [2], [3], [4]], 4, axis=1))
    intra.predict4(nb, intra.DC, True, True, out)
    assert (out == (100 + 10 + 4) >> 3).all()
    intra.predict4(nb, intra.DC, False, False, out)
    assert (out == 128).all()
    intra.predict4(nb, intra.DDL, True, True, out)
    assert out[0] == (10 + 40 + 30 + 2) >> 2 and out[15] == (80 + 3 * 90 + 2) >> 2
    intra.predict4(nb, intra.DDR, True, True, out)
    assert (
        out[0] == (10 + 100 + 1 + 2) >> 2
        and out[5] == out[0]
        and out[1] == (50 + 2 * 10 + 20 + 2) >> 2
    )
    # every mode stays within the neighbours' range
    for m in range(intra.N_MODES):
        intra.predict4(nb, m, True, True, out)
        assert out.min() >= 1 and out.max() <= 90
    assert not intra.allowed(intra.V, False, True) and intra.allowed(intra.DC, False, False)


@pytest.mark.parametrize("shape", [(17, 40), (34, 80), (9, 9), (5, 3)])
def test_dc_plane_wavelet_and_zerotrees_round_trip(shape: tuple[int, int]) -> None:
    from shared.codec.rangecoder import finish, new_decoder, new_encoder, new_model

    rng = np.random.default_rng(sum(shape))
    plane = rng.integers(0, 600, shape).astype(np.int32)
    geo = dcplane.geometry(*shape)
    c = plane.copy()
    dcplane.wavelet(c, geo, False)
    back = c.copy()
    dcplane.wavelet(back, geo, True)
    assert np.array_equal(back, plane)
    c[rng.random(shape) < 0.7] = 0  # sparse, as quantised detail bands are
    st, buf = new_encoder(), np.zeros(1 << 16, np.uint8)
    dcplane.code(c, geo, False, st, buf, new_model(dcplane.N_CONTEXTS))
    data = buf[: finish(st, buf)].copy()
    got = np.full(shape, 7, np.int32)
    dst = new_decoder(data)
    dcplane.code(got, geo, True, dst, data, new_model(dcplane.N_CONTEXTS))
    assert np.array_equal(got, c) and dst[3] <= 2


def encode_all(frames: list, **kw: object) -> list:
    enc = SeedEncoder(frames[0][0].shape[1], frames[0][0].shape[0], **kw)  # type: ignore[arg-type]
    units = []
    for f in frames:
        units += enc.encode(f)
    return units + enc.flush()


@pytest.mark.parametrize("dc_mode", ["block", "plane"])
def test_decoder_matches_encoder_bit_for_bit(dc_mode: str) -> None:
    frames = clip(14, cut_at=9)
    units = encode_all(frames, qp=30, gop=8, dc_mode=dc_mode)
    kinds = [u.kind for u in units]
    assert kinds[:4] == [KIND_I, KIND_P, KIND_B, KIND_B]  # I0 P3 B1 B2 ...
    assert sorted(u.frame for u in units) == list(range(14))
    assert [u.frame for u in units if u.kind == KIND_I] == [0, 8, 9]  # GOP 8, the cut at 9
    for _ in range(2):  # deterministic: a second decoder gives the same pictures
        dec = SeedDecoder()
        for u in units:
            d = dec.decode(u.data)
            assert d.frame == u.frame and d.kind == u.kind
            assert all(np.array_equal(a, b) for a, b in zip(d.planes, u.planes, strict=True))
    for u in units:
        assert psnr(u.planes[0], frames[u.frame][0]) > 33
        assert u.planes[0].shape == (76, 100) and u.planes[1].shape == (38, 50)


def test_rate_falls_and_quality_falls_with_qp() -> None:
    frames = clip(7)
    sizes, quality = [], []
    for qp in (20, 28, 36):
        units = encode_all(frames, qp=qp)
        sizes.append(sum(len(u.data) for u in units))
        quality.append(np.mean([psnr(u.planes[0], frames[u.frame][0]) for u in units]))
    assert sizes[0] > sizes[1] > sizes[2]
    assert quality[0] > quality[1] > quality[2]


def test_panning_is_predicted_not_coded() -> None:
    frames = clip(7, speed=2.0)
    units = encode_all(frames, qp=28)
    i_size = next(len(u.data) for u in units if u.kind == KIND_I)
    for u in units:
        if u.kind == KIND_P:
            assert len(u.data) < i_size / 3
            # only the macroblocks where new content enters at the edges are intra
            intra = u.mb_types[INTRA] + u.mb_types[I16]
            assert intra < 0.4 * u.mb_types.sum()


def test_rate_control_reaches_the_target() -> None:
    frames = clip(40, h=96, w=128)

    def rate(units: list) -> float:
        late = [u for u in units if u.frame >= 10]
        return 8 * sum(len(u.data) for u in late) * 25 / len(late)

    for qp in (24, 34):  # targets the coder can reach: what constant QPs give
        target = rate(encode_all(frames, qp=qp))
        got = rate(encode_all(frames, bitrate=target, fps=25.0, qp=29))
        assert 0.7 * target < got < 1.3 * target, (qp, target, got)


def test_lost_pictures_and_recovery_at_the_next_i() -> None:
    frames = clip(20)
    units = encode_all(frames, qp=30, gop=10)
    dec = SeedDecoder()
    lost_p = next(u for u in units if u.kind == KIND_P)
    failed, decoded = [], []
    for u in units:
        if u is lost_p:
            continue
        try:
            d = dec.decode(u.data)
        except MissingReference:
            failed.append(u.frame)
            continue
        decoded.append(u.frame)
        assert all(np.array_equal(a, b) for a, b in zip(d.planes, u.planes, strict=True))
    second_i = [u.frame for u in units if u.kind == KIND_I][1]
    assert failed and max(failed) < second_i <= min(f for f in decoded if f > max(failed))
    # A lost B picture costs nothing else: every other picture decodes, each the same as
    # the decode of the whole stream (no B is a reference).
    whole = SeedDecoder()
    clean = {d.frame: d.planes for d in (whole.decode(u.data) for u in units)}
    assert sorted(clean) == list(range(20))
    dec = SeedDecoder()
    lost_b = next(u for u in units if u.kind == KIND_B)
    got = {d.frame: d.planes for d in (dec.decode(u.data) for u in units if u is not lost_b)}
    assert sorted(got) == sorted(set(range(20)) - {lost_b.frame})
    for frame, planes in got.items():
        assert all(np.array_equal(a, b) for a, b in zip(planes, clean[frame], strict=True))


def test_damaged_units_are_refused_and_decoding_goes_on() -> None:
    frames = clip(7)
    units = encode_all(frames, qp=30)
    dec = SeedDecoder()
    dec.decode(units[0].data)
    bad = bytearray(units[1].data)
    bad[len(bad) // 2] ^= 0x40
    cases = {
        bytes(bad): "checksum",
        units[1].data[:-9]: "checksum",
        units[1].data[:10]: "truncated",
        b"XX" + units[1].data[2:]: "bad magic",
        units[1].data[:2] + b"\x09" + units[1].data[3:]: "version",
    }
    for data, message in cases.items():
        with pytest.raises(CodecError, match=message):
            dec.decode(data)
    for u in units[1:]:  # nothing above changed the decoder's state
        d = dec.decode(u.data)
        assert np.array_equal(d.planes[0], u.planes[0])
    with pytest.raises(CodecError, match="must be bytes"):
        dec.decode("text")  # type: ignore[arg-type]
    head = parse_unit(units[1].data)
    assert head.kind == KIND_P and head.ref0 == 0 and head.width == 100


def test_encoder_refuses_what_it_cannot_code() -> None:
    with pytest.raises(CodecError, match="even"):
        SeedEncoder(99, 76)
    with pytest.raises(CodecError, match="QP"):
        SeedEncoder(100, 76, qp=52)
    enc = SeedEncoder(100, 76)
    with pytest.raises(CodecError, match="4:2:0"):
        enc.encode([np.zeros((76, 100), np.uint8)])


def test_a_receiver_can_ask_for_a_key_picture() -> None:
    frames = clip(9)
    enc = SeedEncoder(100, 76, qp=30)
    kinds = {}
    for i, f in enumerate(frames):
        if i == 5:
            enc.request_key()  # the receiver lost a picture (its PLI)
        kinds.update({u.frame: u.kind for u in enc.encode(f)})
    kinds.update({u.frame: u.kind for u in enc.flush()})
    assert kinds[0] == KIND_I and kinds[5] == KIND_I
    assert [f for f, k in kinds.items() if k == KIND_I] == [0, 5]
