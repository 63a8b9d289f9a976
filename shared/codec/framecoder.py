"""One picture of the seed's lossy coder: macroblock syntax, reconstruction, and the
encoder's decisions (section 4's "extension of H.264"), compiled with numba.

A picture is coded in 16x16 macroblocks (8x8 per chroma plane, 4:2:0) in raster order.

- **I pictures**: every 4x4 luma block is predicted by one of H.264's nine modes from the
  reconstructed samples left, above and on the diagonals, every 8x8 chroma block by DC,
  horizontal or vertical; the residual goes through the 4x4 integer transform and the
  QP quantiser. The DC coefficients are not in the blocks: the blocks' DC levels form the
  DC planes, coded first by :mod:`shared.codec.dcplane` (5/3 wavelet, zerotrees), and each
  block's prediction is shifted to its decoded DC (``d00 = level * unit - 4 * sum(pred)``).
- **P pictures**: one reference (the last I or P); per macroblock skip (the predicted
  vector, no residual), one vector, four 8x8 vectors, or intra (DC in the blocks).
- **B pictures**: past and future references, never referenced themselves; per macroblock
  skip (both predicted vectors averaged, no residual), forward, backward, bi-predicted, or
  intra.

Vectors are predicted from the neighbours' (H.264's median rule on an 8x8 grid) and coded
as differences. Decisions minimise ``SSD + lambda * bits`` (H.264's reference lambda
``0.85 * 2 ** ((QP - 12) / 3)``) with estimated bits; the syntax is then coded and the
macroblock rebuilt by the same routine the decoder runs, so the encoder's reconstruction
is the decoder's by construction. Macroblocks inside the region of interest (``roi``) are
not coded at all: both sides hold their exact samples from the lossless layer.

The sections live in their own modules: :mod:`~shared.codec.framecoder_syntax` (kinds, types,
contexts, grids, vector prediction, one macroblock's syntax),
:mod:`~shared.codec.framecoder_recon` (one macroblock's reconstruction) and
:mod:`~shared.codec.framecoder_decide` (the encoder's decisions); this module codes a
picture with them (:func:`code_picture`) and re-exports what the coder's callers use.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import dcplane, intra, motion
from shared.codec.framecoder_decide import (
    decide_intra,
    inter_levels,
    inter_pred,
    pred_ssd,
    recon_ssd,
    trim_levels,
    vector_candidates,
)
from shared.codec.framecoder_recon import reconstruct_mb
from shared.codec.framecoder_syntax import (
    B_BI,
    B_DIRECT,
    B_L0,
    B_L1,
    DCP,
    I16,
    I_MB_MIN_DECISIONS,
    INTRA,
    KIND_B,
    KIND_I,
    KIND_P,
    N_CONTEXTS,
    N_TYPES,
    OVERRUN_SLACK,
    P8,
    P8X16,
    P16,
    P16X8,
    ROI,
    SKIP,
    DcLevels,
    Grids,
    PictureParams,
    RangeState,
    Yuv,
    direct_vectors,
    half_partition,
    mv_pred,
    syntax_mb,
)

#: What the coder's callers use (:mod:`shared.codec.lossy`, the deblocking filter, the tests).
__all__ = [
    "I16",
    "I_MB_MIN_DECISIONS",
    "INTRA",
    "KIND_B",
    "KIND_I",
    "KIND_P",
    "N_CONTEXTS",
    "N_TYPES",
    "OVERRUN_SLACK",
    "ROI",
    "DcLevels",
    "Grids",
    "PictureParams",
    "RangeState",
    "Yuv",
    "code_picture",
]

#: Intra is tried in P and B pictures where the best 16x16 intra prediction's SATD is
#: below this many times the best inter prediction's (the rest are left inter: speed).
INTRA_LOOK = 2.0
#: Partitions are searched only where the best single vector's cost (SATD + vector
#: bits) is above this (3 per sample): elsewhere one vector is good enough (speed).
SPLIT_FROM = 16 * 16 * 3


@numba.njit(cache=True)
def code_picture(  # pragma: no cover - compiled
    kind: int,
    decode: bool,
    par: PictureParams,
    cur: Yuv,
    rec: Yuv,
    roi: NDArray[np.uint8],
    ref0: Yuv,
    ref1: Yuv,
    dc: DcLevels,
    grids: Grids,
    coder: RangeState,
    stats: NDArray[np.int64],
) -> None:
    """Encode (or decode) one picture. ``rec`` holds the ROI macroblocks' exact samples on
    entry and the reconstruction on exit. With ``par.dcp`` (an I picture with DC planes)
    ``dc`` holds the DC planes' quantised wavelet coefficients (the encoder's input; the
    decoder's output), dequantised (detail bands by ``par.dcstep``; the low band is at the
    fine step) and inverse transformed in place into the blocks' DC values, in 1/4 of
    ``par.unit`` / ``par.unitc``. ``stats[t]`` counts macroblocks by type.

    The references are (4, H + 2 PAD, W + 2 PAD) luma planes from
    :func:`shared.codec.motion.half_planes` and padded chroma (:class:`Yuv`).
    """
    qp, qpc, dcp, dcstep, geo_l, geo_c = par.qp, par.qpc, par.dcp, par.dcstep, par.geo_l, par.geo_c
    lam, skip_bias, intra_bias, unit, unitc = (
        par.lam, par.skip_bias, par.intra_bias, par.unit, par.unitc,
    )  # fmt: skip
    cur_y, cur_u, cur_v = cur
    rec_y = rec.y
    ref0y, ref1y = ref0.y, ref1.y  # the luma half-sample planes (motion search)
    dcq, dcu, dcv = dc
    mbt, imode, nzl, nzc, mvg, hasg = (
        grids.mbt, grids.imode, grids.nzl, grids.nzc, grids.mvg, grids.hasg,
    )  # fmt: skip
    st, buf, model = coder
    mbh, mbw = roi.shape
    if dcp:
        for p in range(3):
            plane = dcq if p == 0 else (dcu if p == 1 else dcv)
            geo = geo_l if p == 0 else geo_c
            sub = model[DCP + p * dcplane.N_CONTEXTS : DCP + (p + 1) * dcplane.N_CONTEXTS]
            dcplane.code(plane, geo, decode, st, buf, sub)
            hl, wl = geo[geo.shape[0] - 1, 0], geo[geo.shape[0] - 1, 1]
            for yy in range(plane.shape[0]):
                for xx in range(plane.shape[1]):
                    if yy >= hl or xx >= wl:  # the low band is coded at the fine step
                        plane[yy, xx] *= dcstep
            dcplane.wavelet(plane, geo, True)
        if decode and st[3] > OVERRUN_SLACK:
            return  # ran off the payload (or a value out of range): refused, stop here
    lam_mv = int(16.0 * np.sqrt(lam))
    info = np.zeros(4, np.int32)
    modes = np.zeros(16, np.int32)
    mv = np.zeros((2, 4, 2), np.int32)
    lv = np.zeros((24, 16), np.int32)
    pred = np.zeros((16, 16), np.int32)
    # encoder scratch
    pl = np.zeros((16, 16), np.int32)
    pu = np.zeros((8, 8), np.int32)
    pv = np.zeros((8, 8), np.int32)
    sc = np.zeros((16, 16), np.int32)
    best_lv = np.zeros((24, 16), np.int32)
    best_info = np.zeros(4, np.int32)
    best_mv = np.zeros((2, 4, 2), np.int32)
    cmv = np.zeros((2, 4, 2), np.int32)
    cands = np.zeros((8, 2), np.int32)
    coarse0 = np.zeros((mbh, mbw, 2), np.int32)
    coarse1 = np.zeros((mbh, mbw, 2), np.int32)
    if not decode and kind != KIND_I:
        coarse0 = motion.coarse_field(cur_y, ref0y, 16)
        if kind == KIND_B:
            coarse1 = motion.coarse_field(cur_y, ref1y, 16)
    for mby in range(mbh):
        for mbx in range(mbw):
            y, x = 16 * mby, 16 * mbx
            if roi[mby, mbx]:
                mbt[mby, mbx] = ROI
                stats[ROI] += 1
                continue
            if not decode:
                best_j = 1e30
                try_intra = True
                if kind != KIND_I:
                    gy0, gx0 = 2 * mby, 2 * mbx
                    best_j = 1e30
                    # skip
                    info[0] = SKIP
                    cmv[:, :, :] = 0
                    info[1] = direct_vectors(kind, mvg, hasg, gy0, gx0, cmv)
                    direct_lists = info[1]
                    inter_pred(
                        SKIP,
                        kind,
                        info,
                        y,
                        x,
                        cmv,
                        ref0,
                        ref1,
                        pl,
                        pu,
                        pv,
                        sc,
                        True,
                    )
                    best_j = pred_ssd(cur_y, cur_u, cur_v, y, x, pl, pu, pv) + lam * skip_bias
                    best_info[:] = 0
                    best_info[0] = SKIP
                    best_info[1] = direct_lists
                    best_mv[:, :, :] = cmv
                    best_lv[:, :] = 0
                    skip_mv = cmv.copy()
                    # one vector per list
                    mvs16 = np.zeros((2, 2), np.int32)
                    costs16 = np.zeros(2, np.int64)
                    for lst in range(2 if kind == KIND_B else 1):
                        refp = ref0y if lst == 0 else ref1y
                        py, px = mv_pred(mvg, hasg, lst, gy0, gx0, 2, gy0, gx0)
                        n = vector_candidates(mvg, hasg, lst, gy0, gx0, py, px, cands)
                        co = coarse0 if lst == 0 else coarse1
                        cands[n, 0], cands[n, 1] = co[mby, mbx, 0], co[mby, mbx, 1]
                        n += 1
                        my, mx, c = motion.search(
                            cur_y, refp, y, x, 16, 16, cands, n, py, px, lam_mv, sc
                        )
                        mvs16[lst, 0], mvs16[lst, 1], costs16[lst] = my, mx, c
                    # pass 1: each type's vectors and a SATD cost; pass 2: rate-distortion
                    # for the two cheapest only
                    types = (P16, P8, P16X8, P8X16, B_L0, B_L1, B_BI, B_DIRECT)
                    tmv = np.zeros((8, 2, 4, 2), np.int32)
                    tbits = np.zeros(8, np.int64)
                    pre = np.full(8, 1 << 60, np.int64)
                    for ti in range(8):
                        t = types[ti]
                        p_type = t == P16 or t == P8 or t == P16X8 or t == P8X16
                        if p_type != (kind == KIND_P):
                            continue
                        cmv[:, :, :] = 0
                        info[1] = direct_lists
                        if t == B_DIRECT:
                            cmv[:, :, :] = skip_mv
                        elif t == P8:
                            if costs16[0] < SPLIT_FROM:
                                continue  # a good single vector: four will not pay
                            for p in range(4):
                                oy, ox = 8 * (p // 2), 8 * (p % 2)
                                py, px = mv_pred(
                                    mvg, hasg, 0, gy0 + p // 2, gx0 + p % 2, 1, gy0, gx0
                                )
                                cands[0, 0], cands[0, 1] = mvs16[0, 0], mvs16[0, 1]
                                cands[1, 0], cands[1, 1] = py, px
                                my, mx, c = motion.search(
                                    cur_y, ref0y, y + oy, x + ox, 8, 8, cands, 2, py, px, lam_mv, sc
                                )
                                cmv[0, p, 0], cmv[0, p, 1] = my, mx
                                # later partitions predict from this one
                                mvg[0, gy0 + p // 2, gx0 + p % 2, 0] = my
                                mvg[0, gy0 + p // 2, gx0 + p % 2, 1] = mx
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 1
                            for p in range(4):
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 0
                        elif t == P16X8 or t == P8X16:
                            if costs16[0] < SPLIT_FROM:
                                continue
                            for k in range(2):
                                gy, gx, w8, c0, c1 = half_partition(t, k, gy0, gx0)
                                oy, ox = 8 * (c0 // 2), 8 * (c0 % 2)
                                bh, bw = (8, 16) if t == P16X8 else (16, 8)
                                py, px = mv_pred(mvg, hasg, 0, gy, gx, w8, gy0, gx0)
                                cands[0, 0], cands[0, 1] = mvs16[0, 0], mvs16[0, 1]
                                cands[1, 0], cands[1, 1] = py, px
                                my, mx, c = motion.search(
                                    cur_y,
                                    ref0y,
                                    y + oy,
                                    x + ox,
                                    bh,
                                    bw,
                                    cands,
                                    2,
                                    py,
                                    px,
                                    lam_mv,
                                    sc,
                                )
                                for cc in (c0, c1):
                                    cmv[0, cc, 0], cmv[0, cc, 1] = my, mx
                                    mvg[0, gy0 + cc // 2, gx0 + cc % 2, 0] = my
                                    mvg[0, gy0 + cc // 2, gx0 + cc % 2, 1] = mx
                                    hasg[0, gy0 + cc // 2, gx0 + cc % 2] = 1
                            for p in range(4):
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 0
                        else:
                            for lst in range(2):
                                if (lst == 0 and t == B_L1) or (
                                    lst == 1 and (t == P16 or t == B_L0)
                                ):
                                    continue
                                for p in range(4):
                                    cmv[lst, p, 0], cmv[lst, p, 1] = mvs16[lst, 0], mvs16[lst, 1]
                        mvb = 0
                        for lst in range(2):
                            if (lst == 0 and t == B_L1) or (lst == 1 and t != B_L1 and t != B_BI):
                                continue
                            if t == B_DIRECT:
                                break
                            for p in range(4):
                                if t == P8X16 and p > 1 or t == P16X8 and p % 2 == 1:
                                    continue  # the second cell of a partition: the same vector
                                if t != P8 and t != P16X8 and t != P8X16 and p > 0:
                                    break
                                mvb += 16 * (
                                    motion.mv_bits(cmv[lst, p, 0] - skip_mv[lst, 0, 0])
                                    + motion.mv_bits(cmv[lst, p, 1] - skip_mv[lst, 0, 1])
                                )
                        inter_pred(
                            t,
                            kind,
                            info,
                            y,
                            x,
                            cmv,
                            ref0,
                            ref1,
                            pl,
                            pu,
                            pv,
                            sc,
                            False,
                        )
                        tmv[ti] = cmv
                        tbits[ti] = mvb
                        pre[ti] = motion.satd_block(cur_y, y, x, pl, 0, 0, 16, 16) + (
                            lam_mv * mvb >> 8
                        )
                    order = np.argsort(pre)
                    for oi in range(2):
                        ti = order[oi]
                        if pre[ti] >= 1 << 60:
                            break
                        t = types[ti]
                        cmv[:, :, :] = tmv[ti]
                        info[1] = direct_lists
                        inter_pred(
                            t,
                            kind,
                            info,
                            y,
                            x,
                            cmv,
                            ref0,
                            ref1,
                            pl,
                            pu,
                            pv,
                            sc,
                            True,
                        )
                        bits = inter_levels(
                            cur_y, cur_u, cur_v, mby, mbx, pl, pu, pv, qp, qpc, lv, info, model
                        )
                        bits += tbits[ti]
                        ssd = recon_ssd(cur_y, cur_u, cur_v, y, x, pl, pu, pv, lv, qp, qpc)
                        j = ssd + lam * bits / 16.0
                        if j < best_j:
                            best_j = j
                            best_info[:] = info
                            best_info[0] = t
                            best_mv[:, :, :] = cmv
                            best_lv[:, :] = lv
                    # skip-like result: same vector as skip and nothing coded
                    if best_info[0] == P16 and best_info[2] == 0 and best_info[3] == 0:
                        if (
                            best_mv[0, 0, 0] == skip_mv[0, 0, 0]
                            and best_mv[0, 0, 1] == skip_mv[0, 0, 1]
                        ):
                            best_info[0] = SKIP
                    # intra, when prediction is poor
                    try_intra = best_j > lam * 40.0
                    if try_intra:  # a quick look first: the best 16x16 intra prediction's SATD
                        sa16 = 1 << 60
                        for m in range(4):
                            if intra.allowed16(m, y > 0, x > 0):
                                intra.predict16(rec_y, y, x, m, y > 0, x > 0, sc)
                                sa16 = min(sa16, motion.satd_block(cur_y, y, x, sc, 0, 0, 16, 16))
                        try_intra = sa16 < INTRA_LOOK * pre[order[0]]
                if try_intra:
                    ji = decide_intra(
                        kind, dcp, cur, rec, mby, mbx, imode, qp, qpc, dc, unit, unitc, lam,
                        info, modes, lv, pred, model,
                    )  # fmt: skip
                    if kind == KIND_I or ji + lam * intra_bias < best_j:
                        best_info[:] = info
                        best_lv[:, :] = lv
                info[:] = best_info
                mv[:, :, :] = best_mv
                lv[:, :] = best_lv
                t = info[0]
                if t != SKIP and t != INTRA and t != I16:
                    inter_pred(
                        t,
                        kind,
                        info,
                        y,
                        x,
                        mv,
                        ref0,
                        ref1,
                        pl,
                        pu,
                        pv,
                        sc,
                        True,
                    )
                    trim_levels(
                        cur_y, cur_u, cur_v, y, x, pl, pu, pv, lv, qp, qpc, lam, model, info
                    )
            syntax_mb(kind, dcp, decode, coder, mby, mbx, grids, info, modes, mv, lv)
            if decode and st[3] > OVERRUN_SLACK:
                return  # ran off the payload (or a value out of range): refused, stop here
            reconstruct_mb(
                kind, dcp, mby, mbx, info, modes, mv, lv, nzl, nzc, rec, ref0, ref1,
                qp, qpc, dc, unit, unitc, pred,
            )  # fmt: skip
            stats[info[0]] += 1
