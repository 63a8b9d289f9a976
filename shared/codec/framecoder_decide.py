# mypy: disable-error-code="assignment, no-any-return, arg-type"
# (numba kernels: numpy scalars flow into int variables; as pyproject.toml overrides for framecoder)
"""The seed's lossy coder, the encoder's macroblock decisions (:mod:`shared.codec.framecoder`'s
third section): residual levels, decimation and rate-distortion trimming, the intra mode
search, inter prediction and its costs, vector candidates; compiled with numba."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import intra, motion, residual
from shared.codec.framecoder_recon import add_block, avail4, intra_luma_block
from shared.codec.framecoder_syntax import (
    B_BI,
    B_DIRECT,
    B_L0,
    B_L1,
    I16,
    INTRA,
    KIND_I,
    P8,
    P8X16,
    P16,
    P16X8,
    RES,
    SKIP,
    DcLevels,
    Yuv,
)
from shared.codec.residual import block_cost
from shared.codec.transform import ZIGZAG, dequantise, forward, inverse, quantise

#: Decimation scores of a lone +-1 level by the zeros before it (x264's table).
_DECIMATE = np.array([3, 2, 2, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], np.int64)


@numba.njit(cache=True)
def _residual_levels(  # pragma: no cover - compiled
    cur: NDArray[np.uint8],
    yy: int,
    xx: int,
    pred: NDArray[np.int32],
    py: int,
    px: int,
    qp: int,
    deadzone: int,
    start: int,
    z: NDArray[np.int32],
    tmp: NDArray[np.int32],
    w: NDArray[np.int32],
) -> int:
    for j in range(4):
        for i in range(4):
            tmp[4 * j + i] = np.int32(cur[yy + j, xx + i]) - pred[py + j, px + i]
    forward(tmp, w)
    return quantise(w, qp, deadzone, start, z)


@numba.njit(cache=True)
def _decimate_score(z: NDArray[np.int32]) -> int:  # pragma: no cover - compiled
    """x264's decimation score: large when the block is worth its bits."""
    score = 0
    run = 0
    for i in range(16):
        a = abs(z[ZIGZAG[i]])
        if a == 0:
            run += 1
            continue
        if a > 1:
            return 99
        score += _DECIMATE[run] if run < 16 else 0
        run = 0
    return score


@numba.njit(cache=True)
def inter_levels(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    mby: int,
    mbx: int,
    predl: NDArray[np.int32],
    predu: NDArray[np.int32],
    predv: NDArray[np.int32],
    qp: int,
    qpc: int,
    lv: NDArray[np.int32],
    info: NDArray[np.int32],
    model: NDArray[np.int32],
) -> int:
    """Levels of an inter macroblock's residual (with decimation); returns estimated bits/16."""
    tmp = np.empty(16, np.int32)
    w = np.empty(16, np.int32)
    y, x = 16 * mby, 16 * mbx
    bits = 0
    total = 0
    qscore = np.zeros(4, np.int64)
    for b in range(16):
        by, bx = b // 4, b % 4
        _residual_levels(
            cur_y, y + 4 * by, x + 4 * bx, predl, 4 * by, 4 * bx, qp, 1, 0, lv[b], tmp, w
        )
        qscore[(by // 2) * 2 + bx // 2] += _decimate_score(lv[b])
    for q in range(4):
        if qscore[q] < 4:
            for b in range(16):
                if (b // 8) * 2 + (b % 4) // 2 == q:
                    lv[b, :] = 0
            qscore[q] = 0
        total += qscore[q]
    if total < 6:
        lv[:16, :] = 0
    cbp = 0
    for b in range(16):
        for i in range(16):
            if lv[b, i] != 0:
                cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                break
        bits += block_cost(model, RES, residual.CAT_LUMA, 1, lv[b], 0)
    cy, cx = 8 * mby, 8 * mbx
    cscore = 0
    for c in range(2):
        pc = predu if c == 0 else predv
        cur = cur_u if c == 0 else cur_v
        for b in range(4):
            by, bx = b // 2, b % 2
            _residual_levels(
                cur,
                cy + 4 * by,
                cx + 4 * bx,
                pc,
                4 * by,
                4 * bx,
                qpc,
                1,
                0,
                lv[16 + 4 * c + b],
                tmp,
                w,
            )
            cscore += _decimate_score(lv[16 + 4 * c + b])
    if cscore < 7:
        lv[16:, :] = 0
    cc = 0
    for b in range(16, 24):
        for i in range(16):
            if lv[b, i] != 0:
                cc = 1
                break
        bits += block_cost(model, RES, residual.CAT_CHROMA, 1, lv[b], 0)
    info[2], info[3] = cbp, cc
    return bits + 16 * 5


@numba.njit(cache=True)
def trim_levels(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    lv: NDArray[np.int32],
    qp: int,
    qpc: int,
    lam: float,
    model: NDArray[np.int32],
    info: NDArray[np.int32],
) -> None:
    """Rate-distortion trimming of an inter macroblock's levels: the last few +-1 levels of
    each block are dropped where the bits saved outweigh the error added (a light trellis).
    Updates the coded block pattern in ``info``."""
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    res = np.empty(16, np.int32)
    for b in range(24):
        if b < 16:
            cur, p, py, px, q, oy, ox, cat = (
                cur_y,
                pl,
                4 * (b // 4),
                4 * (b % 4),
                qp,
                y,
                x,
                residual.CAT_LUMA,
            )
        else:
            c = (b - 16) // 4
            k = (b - 16) % 4
            cur = cur_u if c == 0 else cur_v
            p = pu if c == 0 else pv
            py, px, q, oy, ox, cat = (
                4 * (k // 2),
                4 * (k % 2),
                qpc,
                y // 2,
                x // 2,
                residual.CAT_CHROMA,
            )
        z = lv[b]
        nz = 0
        for i in range(16):
            if z[i] != 0:
                nz += 1
        if nz == 0:
            continue
        for j in range(4):
            for i in range(4):
                res[4 * j + i] = np.int32(cur[oy + py + j, ox + px + i]) - p[py + j, px + i]
        best = _block_rd(z, res, q, lam, model, cat, d, r)
        trials = 0
        for si in range(15, -1, -1):
            pos = ZIGZAG[si]
            if z[pos] == 0:
                continue
            if abs(z[pos]) != 1 or trials == 3:
                break
            trials += 1
            keep = z[pos]
            z[pos] = 0
            c2 = _block_rd(z, res, q, lam, model, cat, d, r)
            if c2 < best:
                best = c2
            else:
                z[pos] = keep
    cbp, cc = 0, 0
    for b in range(24):
        for i in range(16):
            if lv[b, i] != 0:
                if b < 16:
                    cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                else:
                    cc = 1
                break
    info[2], info[3] = cbp, cc


@numba.njit(cache=True)
def _block_rd(  # pragma: no cover - compiled
    z: NDArray[np.int32],
    res: NDArray[np.int32],
    q: int,
    lam: float,
    model: NDArray[np.int32],
    cat: int,
    d: NDArray[np.int32],
    r: NDArray[np.int32],
) -> float:
    """SSD of the residual ``res`` rebuilt from levels ``z`` + lambda x their bits."""
    dequantise(z, q, d)
    inverse(d, r)
    ssd = 0
    for i in range(16):
        e = res[i] - r[i]
        ssd += e * e
    return ssd + lam * block_cost(model, RES, cat, 1, z, 0) / 16.0


@numba.njit(cache=True)
def decide_intra(  # pragma: no cover - compiled
    kind: int,
    dcp: bool,
    cur: Yuv,
    rec: Yuv,
    mby: int,
    mbx: int,
    imode: NDArray[np.int32],
    qp: int,
    qpc: int,
    dc: DcLevels,
    unit: int,
    unitc: int,
    lam: float,
    info: NDArray[np.int32],
    modes: NDArray[np.int32],
    lv: NDArray[np.int32],
    pred: NDArray[np.int32],
    model: NDArray[np.int32],
) -> float:
    """Choose the 4x4 modes (rate-distortion per block) and the chroma mode; writes the
    reconstruction into ``rec`` as it goes; returns the estimated cost."""
    cur_y, cur_u, cur_v = cur
    rec_y, rec_u, rec_v = rec
    dcq, dcu, dcv = dc
    y, x = 16 * mby, 16 * mbx
    width = rec_y.shape[1]
    nb = np.empty(13, np.int32)
    p16 = np.empty(16, np.int32)
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    tmp = np.empty(16, np.int32)
    w = np.empty(16, np.int32)
    z = np.empty(16, np.int32)
    best_z = np.empty(16, np.int32)
    pre = np.empty(intra.N_MODES, np.int64)
    lam_sad = int(4.0 * np.sqrt(lam) * 4.0)  # transform-domain magnitudes are ~4x SATD
    start = 1 if dcp else 0
    cat = residual.CAT_LUMA_AC if kind == KIND_I else residual.CAT_LUMA
    ccat = residual.CAT_CHROMA_AC if kind == KIND_I else residual.CAT_CHROMA
    # 16x16 prediction first (it reads only the neighbours outside the macroblock)
    lv16 = np.zeros((16, 16), np.int32)
    j16, m16 = 1e30, intra.DC16
    best_satd = 1 << 60
    for m in range(4):
        if not intra.allowed16(m, y > 0, x > 0):
            continue
        intra.predict16(rec_y, y, x, m, y > 0, x > 0, pred)
        sa = motion.satd_block(cur_y, y, x, pred, 0, 0, 16, 16)
        if sa < best_satd:
            best_satd, m16 = sa, m
    intra.predict16(rec_y, y, x, m16, y > 0, x > 0, pred)
    ssd16, bits16 = 0, 48
    for b in range(16):
        by, bx = b // 4, b % 4
        _residual_levels(
            cur_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, qp, 2, start, lv16[b], tmp, w
        )
        bits16 += block_cost(model, RES, cat, 1, lv16[b], start)
        dequantise(lv16[b], qp, d)
        if dcp:
            s = 0
            for j in range(4):
                for i in range(4):
                    s += pred[4 * by + j, 4 * bx + i]
            d[0] = ((dcq[4 * mby + by, 4 * mbx + bx] * unit + 2) >> 2) - 4 * s
        inverse(d, r)
        for j in range(4):
            for i in range(4):
                v = min(max(pred[4 * by + j, 4 * bx + i] + r[4 * j + i], 0), 255)
                e = np.int32(cur_y[y + 4 * by + j, x + 4 * bx + i]) - v
                ssd16 += e * e
    j16 = ssd16 + lam * bits16 / 16.0
    cost = 0.0
    bits = 0
    for b in range(16):
        by, bx = b // 4, b % 4
        yy, xx = y + 4 * by, x + 4 * bx
        top, left, tr = avail4(y, x, by, bx, width)
        y4, x4 = 4 * mby + by, 4 * mbx + bx
        if y4 == 0 or x4 == 0:
            mpm = intra.DC
        else:
            ml = imode[y4, x4 - 1]
            mt = imode[y4 - 1, x4]
            mpm = min(ml if ml >= 0 else intra.DC, mt if mt >= 0 else intra.DC)
        intra.gather(rec_y, yy, xx, top, left, tr, nb)
        dc_level = dcq[y4, x4] if dcp else 0
        best, best_m, best_bits = 1e30, intra.DC, 0
        # pre-selection by the transformed residual's magnitude; rate-distortion for the
        # cheapest few (3 in I pictures, 2 in P and B)
        for m in range(intra.N_MODES):
            pre[m] = 1 << 60
            if not intra.allowed(m, top, left):
                continue
            intra.predict4(nb, m, top, left, p16)
            for j in range(4):
                for i in range(4):
                    tmp[4 * j + i] = np.int32(cur_y[yy + j, xx + i]) - p16[4 * j + i]
            forward(tmp, w)
            sa = 0
            for i in range(start, 16):
                sa += abs(w[i])
            pre[m] = sa + (lam_sad * (1 if m == mpm else 4) >> 2)
        chosen = np.argsort(pre)[: 3 if kind == KIND_I else 2]
        for m in chosen:
            if pre[m] >= 1 << 60:
                continue
            intra.predict4(nb, m, top, left, p16)
            for j in range(4):
                for i in range(4):
                    tmp[4 * j + i] = np.int32(cur_y[yy + j, xx + i]) - p16[4 * j + i]
            forward(tmp, w)
            quantise(w, qp, 2, start, z)
            dequantise(z, qp, d)
            if dcp:
                s = 0
                for i in range(16):
                    s += p16[i]
                d[0] = ((dc_level * unit + 2) >> 2) - 4 * s
            inverse(d, r)
            ssd = 0
            for i in range(16):
                v = min(max(p16[i] + r[i], 0), 255)
                e = np.int32(cur_y[yy + i // 4, xx + i % 4]) - v
                ssd += e * e
            eb = block_cost(model, RES, cat, 1, z, start) + (16 if m == mpm else 64)
            c = ssd + lam * eb / 16.0
            if c < best:
                best, best_m, best_bits = c, m, eb
                for i in range(16):
                    best_z[i] = z[i]
        modes[b] = best_m
        imode[y4, x4] = best_m
        for i in range(16):
            lv[b, i] = best_z[i]
        intra_luma_block(
            dcp, rec_y, yy, xx, top, left, tr, best_m, lv[b], qp, dc_level, unit, nb, p16, d, r
        )
        cost += best
        bits += best_bits
    # chroma: the mode with the smallest SATD over both planes
    cy, cx = 8 * mby, 8 * mbx
    best_cm, best_s = 0, 1 << 60
    for cm in range(3):
        if cm == intra.CHROMA_H and cx == 0:
            continue
        if cm == intra.CHROMA_V and cy == 0:
            continue
        s = 0
        for c in range(2):
            rc = rec_u if c == 0 else rec_v
            cur = cur_u if c == 0 else cur_v
            intra.predict_chroma(rc, cy, cx, cm, cy > 0, cx > 0, pred)
            s += motion.satd_block(cur, cy, cx, pred, 0, 0, 8, 8)
        if s < best_s:
            best_s, best_cm = s, cm
    info[1] = best_cm
    cbpc = 0
    chroma_bits = 0
    for c in range(2):
        rc = rec_u if c == 0 else rec_v
        cur = cur_u if c == 0 else cur_v
        dcc = dcu if c == 0 else dcv
        intra.predict_chroma(rc, cy, cx, best_cm, cy > 0, cx > 0, pred)
        for b in range(4):
            by, bx = b // 2, b % 2
            zz = lv[16 + 4 * c + b]
            n = _residual_levels(
                cur, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, qpc, 2, start, zz, tmp, w
            )
            if n:
                cbpc = 1
            chroma_bits += block_cost(model, RES, ccat, 1, zz, start)
            dequantise(zz, qpc, d)
            if dcp:
                s = 0
                for j in range(4):
                    for i in range(4):
                        s += pred[4 * by + j, 4 * bx + i]
                d[0] = ((dcc[2 * mby + by, 2 * mbx + bx] * unitc + 2) >> 2) - 4 * s
            inverse(d, r)
            add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, True)
    cbp = 0
    for b in range(16):
        for i in range(16):
            if lv[b, i] != 0:
                cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                break
    info[0], info[2], info[3] = INTRA, cbp, cbpc
    if j16 < cost:
        info[0] = I16
        modes[0] = m16
        cbp = 0
        for b in range(16):
            for i in range(16):
                lv[b, i] = lv16[b, i]
                if lv16[b, i] != 0:
                    cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
        info[2] = cbp
    ssd = 0
    for j in range(8):
        for i in range(8):
            e = np.int32(cur_u[cy + j, cx + i]) - np.int32(rec_u[cy + j, cx + i])
            f = np.int32(cur_v[cy + j, cx + i]) - np.int32(rec_v[cy + j, cx + i])
            ssd += e * e + f * f
    return min(cost, j16) + ssd + lam * (chroma_bits / 16.0 + 8.0)


@numba.njit(cache=True)
def inter_pred(  # pragma: no cover - compiled
    t: int,
    kind: int,
    info: NDArray[np.int32],
    y: int,
    x: int,
    mv: NDArray[np.int32],
    ref0: Yuv,
    ref1: Yuv,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    s: NDArray[np.int32],
    with_chroma: bool,
) -> None:
    """Luma (16, 16) and (``with_chroma``) chroma (8, 8) predictions of an inter type."""
    ref0y, ref0u, ref0v = ref0
    ref1y, ref1u, ref1v = ref1
    use0 = t == P16 or t == P8 or t == P16X8 or t == P8X16 or t == B_L0 or t == B_BI
    use1 = t == B_L1 or t == B_BI
    if t == SKIP or t == B_DIRECT:
        use0, use1 = (info[1] & 1) == 1, (info[1] & 2) == 2
    parts = 4 if (t == P8 or t == P16X8 or t == P8X16) else 1  # 8x8 cells, each its vector
    size = 8 if parts == 4 else 16
    for p in range(parts):
        oy, ox = 8 * (p // 2), 8 * (p % 2)
        if use0:
            motion.luma_pred(
                ref0y, y + oy, x + ox, mv[0, p, 0], mv[0, p, 1], size, size, pl, oy, ox
            )
        if use1:
            motion.luma_pred(ref1y, y + oy, x + ox, mv[1, p, 0], mv[1, p, 1], size, size, s, oy, ox)
            for j in range(size):
                for i in range(size):
                    pl[oy + j, ox + i] = (
                        (pl[oy + j, ox + i] + s[oy + j, ox + i] + 1) >> 1
                        if use0
                        else s[oy + j, ox + i]
                    )
        for c in range(2 if with_chroma else 0):
            pc = pu if c == 0 else pv
            r0c = ref0u if c == 0 else ref0v
            r1c = ref1u if c == 0 else ref1v
            cy, cx, cs = y // 2 + oy // 2, x // 2 + ox // 2, size // 2
            if use0:
                motion.chroma_pred(
                    r0c, cy, cx, mv[0, p, 0], mv[0, p, 1], cs, cs, pc, oy // 2, ox // 2
                )
            if use1:
                motion.chroma_pred(
                    r1c, cy, cx, mv[1, p, 0], mv[1, p, 1], cs, cs, s, oy // 2, ox // 2
                )
                for j in range(cs):
                    for i in range(cs):
                        a = pc[oy // 2 + j, ox // 2 + i]
                        bb = s[oy // 2 + j, ox // 2 + i]
                        pc[oy // 2 + j, ox // 2 + i] = (a + bb + 1) >> 1 if use0 else bb


@numba.njit(cache=True)
def pred_ssd(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
) -> int:
    s = 0
    for j in range(16):
        for i in range(16):
            e = np.int32(cur_y[y + j, x + i]) - pl[j, i]
            s += e * e
    for j in range(8):
        for i in range(8):
            e = np.int32(cur_u[y // 2 + j, x // 2 + i]) - pu[j, i]
            f = np.int32(cur_v[y // 2 + j, x // 2 + i]) - pv[j, i]
            s += e * e + f * f
    return s


@numba.njit(cache=True)
def recon_ssd(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    lv: NDArray[np.int32],
    qp: int,
    qpc: int,
) -> int:
    """SSD of prediction + dequantised residual (what the decoder will show)."""
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    s = 0
    for b in range(24):
        if b < 16:
            cur, p, py, px, q, oy, ox = cur_y, pl, 4 * (b // 4), 4 * (b % 4), qp, y, x
        else:
            c = (b - 16) // 4
            k = (b - 16) % 4
            cur = cur_u if c == 0 else cur_v
            p = pu if c == 0 else pv
            py, px, q, oy, ox = 4 * (k // 2), 4 * (k % 2), qpc, y // 2, x // 2
        nz = False
        for i in range(16):
            if lv[b, i] != 0:
                nz = True
                break
        if nz:
            dequantise(lv[b], q, d)
            inverse(d, r)
        for j in range(4):
            for i in range(4):
                v = p[py + j, px + i] + (r[4 * j + i] if nz else 0)
                v = min(max(v, 0), 255)
                e = np.int32(cur[oy + py + j, ox + px + i]) - v
                s += e * e
    return s


@numba.njit(cache=True)
def vector_candidates(  # pragma: no cover - compiled
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    lst: int,
    gy: int,
    gx: int,
    py: int,
    px: int,
    out: NDArray[np.int32],
) -> int:
    gh, gw = hasg.shape[1], hasg.shape[2]
    n = 0
    out[n, 0], out[n, 1] = py, px
    n += 1
    out[n, 0], out[n, 1] = 0, 0
    n += 1
    for k in range(3):
        yy = gy + (0, -1, -1)[k]
        xx = gx + (-1, 0, 2)[k]
        if 0 <= yy < gh and 0 <= xx < gw and hasg[lst, yy, xx]:
            out[n, 0], out[n, 1] = mvg[lst, yy, xx, 0], mvg[lst, yy, xx, 1]
            n += 1
    return n
