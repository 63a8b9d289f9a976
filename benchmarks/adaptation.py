"""Benchmark ``adapt``: the robot's rate adaptation over an emulated link, on and off.

Four cameras of a real clip (``Megamind.avi`` scaled to the chosen size, each camera
starting at another point of the clip, looped), coded as the daemon codes them
(:class:`~robot_client.pipeline.CameraEncoder`: libx264 ``superfast`` at QP 27, a key
picture a second, the exact ROI - a centred ellipse of 10 % of the picture - on 5 pictures a
second per camera, the cameras' schedules shifted apart), each through its own SRTP session
(:class:`~shared.protocol.session.SenderSession`, FEC + NACK, the daemon's defaults) to a
:class:`~shared.protocol.session.ReceiverSession`. The link is one emulated uplink shared by
the four sessions, RTP and RTCP alike (:class:`shared.net.netem.Link`: one radio; the
relay of ``telemed netem`` gives every port a link of its own), and one downlink for the
feedback, both with the named profile's rate, delay, jitter, loss and drop-tail queue.

*On*: each camera's :class:`~shared.protocol.ratecontrol.RateController` fed by its
session's receiver reports, its target handed to the encoder before each set by the
daemon's own :func:`robot_client.daemon.apply_targets` (bounds and all from
:class:`~robot_client.config.RobotSettings`' defaults). *Off*: constant QP 27, the daemon
with ``TELEMED_ROBOT_RATE_ADAPTATION=0``.

Virtual time (no sockets, reproducible: a seeded link): a set is captured every 1/fps s and
its units are sent at once; a receiver's key-picture request goes through the daemon's
:class:`~robot_client.daemon.KeyRequests` (on and off alike); coding costs no virtual time
(``telemed bench robot`` measures what it costs), so the figures are the link's and the
controller's. A frame is *on time* when it is complete at the receiver within 200 ms of
its capture (the live relay's bound), *late* when it completes later, *missing* when it
never completes live: the daemon uploads such units from its spool (``LIVE_GRACE_S`` after
capture, over HTTPS), so the server holds them all the same; exact-ROI pictures among them
are counted apart. Quality: PSNR-Y of camera 1's units decoded in order (all of them, as
the spool delivers them) against the clip.

``telemed bench adapt [--seconds S] [--size WxH] [--link NAME ...]`` (defaults: 20 s, 720p,
``wimax`` and ``wimax@8e6``) writes ``results/adaptation.json``.
"""

from __future__ import annotations

import heapq
import itertools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from datetime import UTC, datetime
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

KEY = bytes(range(32))
CAMERAS = 4
ON_TIME_S = 0.2


def load_clip(path: Path, size: tuple[int, int], frames: int) -> list[tuple[Any, Any, Any]]:
    """The clip's first ``frames`` pictures as 4:2:0 planes scaled to ``size`` (w, h)."""
    import cv2

    from shared.vision.video import open_video

    w, h = size
    out = []
    with open_video(path) as (_header, pictures):
        for y, u, v in pictures:
            out.append((
                cv2.resize(y, (w, h), interpolation=cv2.INTER_AREA),
                cv2.resize(u, (w // 2, h // 2), interpolation=cv2.INTER_AREA),
                cv2.resize(v, (w // 2, h // 2), interpolation=cv2.INTER_AREA),
            ))  # fmt: skip
            if len(out) >= frames:
                break
    return out


def link_profile(name: str) -> Any:
    """A ``telemed netem`` profile by name, ``NAME@RATE`` with another bottleneck rate
    (``wimax@8e6``: the WiMAX profile's delay, jitter and loss at 8 Mbit/s, a cell edge)."""
    from dataclasses import replace

    from shared.net.netem import profile as named_profile

    base, _, rate = name.partition("@")
    found = named_profile(base)
    return replace(found, name=name, rate_bps=float(rate)) if rate else found


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * math.log10(255.0**2 / mse)


def run_case(
    clip: list[tuple[Any, Any, Any]],
    link_name: str,
    adapt: bool,
    seconds: float,
    fps: float = 30.0,
    seed: int = 11,
) -> dict[str, Any]:
    """One run: the four cameras over ``link_name`` for ``seconds`` of video."""
    from robot_client.config import RobotSettings
    from robot_client.daemon import KeyRequests, apply_targets
    from robot_client.pipeline import CameraEncoder, centred_ellipse
    from robot_client.sources import Picture
    from shared.codec.composite import CompositeDecoder
    from shared.net.netem import Link
    from shared.protocol.ratecontrol import RateConfig, RateController
    from shared.protocol.session import (
        ReceivedFrame,
        ReceiverConfig,
        ReceiverSession,
        SenderConfig,
        SenderSession,
    )

    settings = RobotSettings(_env_file=None)
    h, w = clip[0][0].shape
    every = max(1, math.floor(fps / settings.exact_fps + 1e-9))  # as the daemon's schedule
    streams = [f"camera-{c + 1}" for c in range(CAMERAS)]
    extra: dict[str, Any] = {"adaptive_bitrate": settings.rate_max_bps} if adapt else {}
    encs = {
        st: CameraEncoder(c + 1, w, h, fps, codec="x264", preset=settings.x264_preset,
                          exact_every=every, exact_offset=c * every // CAMERAS, **extra)
        for c, st in enumerate(streams)
    }  # fmt: skip
    rates = {
        st: RateController(RateConfig(min_bps=settings.rate_min_bps,
                                      max_bps=settings.rate_max_bps))
        for st in streams
    } if adapt else {}  # fmt: skip
    roi = centred_ellipse(w, h, 0.10)
    t0 = 1_800_000_000.0
    end = t0 + seconds
    profile = link_profile(link_name)
    up, down = Link(profile, seed), Link(profile, seed + 1)
    txs = {st: SenderSession(KEY, SenderConfig(), t0) for st in streams}
    for st in streams:
        txs[st].rate = rates.get(st)
    sent_at: dict[str, dict[int, float]] = {st: {} for st in streams}
    exact_idx: dict[str, set[int]] = {st: set() for st in streams}
    latency: dict[str, dict[int, float]] = {st: {} for st in streams}
    units1: list[tuple[int, bytes]] = []

    def got(st: str, frame: ReceivedFrame) -> None:
        latency[st].setdefault(frame.index, frame.arrival - sent_at[st][frame.index])

    rxs = {
        st: ReceiverSession(KEY, ReceiverConfig(), t0, salt=txs[st].salt,
                            on_frame=partial(got, st))
        for st in streams
    }  # fmt: skip
    clock = [t0]  # virtual time for the daemon's key-request limiter
    keys = KeyRequests(encs, clock=lambda: clock[0])
    events: list[tuple[float, int, Callable[[float], None]]] = []
    order = itertools.count()

    def at(t: float, fn: Callable[[float], None]) -> None:
        heapq.heappush(events, (t, next(order), fn))

    def tick(fn: Callable[[float], None], now: float) -> None:
        clock[0] = now
        fn(now)

    def to_server(st: str, data: bytes, now: float, rtcp: bool = False) -> None:
        for arrival in up.transit(len(data), now):
            at(arrival, partial(_arrive, st, data, rtcp))

    def _arrive(st: str, data: bytes, rtcp: bool, now: float) -> None:
        if rtcp:
            rxs[st].on_rtcp(data, ("robot", 2), now)
        else:
            rxs[st].on_rtp(data, ("robot", 1), now)
            schedule_poll(st, now)

    def _feedback(st: str, data: bytes, now: float) -> None:
        pending = txs[st].key_frame_requested
        for rtx in txs[st].on_rtcp(data, now):
            to_server(st, rtx, now)
        if txs[st].key_frame_requested and not pending:  # MediaSender's on_key_request
            keys.request(st)

    polls: dict[str, set[float]] = {st: set() for st in streams}

    def schedule_poll(st: str, now: float) -> None:
        t = rxs[st].next_wakeup(now)
        if t not in polls[st]:
            polls[st].add(t)
            at(t, partial(poll, st, t))

    def poll(st: str, t: float, now: float) -> None:
        polls[st].discard(t)
        for fb in rxs[st].poll(now):
            for arrival in down.transit(len(fb), now):
                at(arrival, partial(_feedback, st, fb))
        if now < end + 2.0:
            schedule_poll(st, now)

    n_frames = int(seconds * fps)
    offset = len(clip) // CAMERAS
    targets: list[list[float]] = []
    cpu = {"encode": 0.0}

    def capture(i: int, now: float) -> None:
        clock[0] = now
        if adapt:
            apply_targets(encs, rates)
        keys.due()
        start = time.process_time()
        for c, st in enumerate(streams):
            enc, tx = encs[st], txs[st]
            n_exact = enc.stats.exact_pictures
            pic = Picture(clip[(i + c * offset) % len(clip)], now, c + 1, i, False)
            units = enc.encode(pic, roi)
            if enc.stats.exact_pictures > n_exact:
                exact_idx[st].add(i)
            for u in units:
                sent_at[st][u.index] = now
                if c == 0:
                    units1.append((u.index, u.data))
                for d in tx.send_frame(u.data, u.key, now, frame=u.index, capture_time=now):
                    to_server(st, d, now)
        cpu["encode"] += time.process_time() - start
        if i % round(fps / 2) == 0:  # sender reports every 0.5 s
            for st in streams:
                to_server(st, txs[st].report(now), now, rtcp=True)
        if adapt and i % round(fps) == 0:
            targets.append([round(rates[st].target_bps) for st in streams])
        if i + 1 < n_frames:
            at(t0 + (i + 1) / fps, partial(capture, i + 1))

    for st in streams:
        schedule_poll(st, t0)
    at(t0, partial(capture, 0))
    now = t0
    while events:
        now, _, fn = heapq.heappop(events)
        tick(fn, now)
    for st in streams:
        rxs[st].finish(now)

    # quality: camera 1's units decoded in order against the clip (PSNR-Y)
    dec = CompositeDecoder()
    psnrs = []
    for index, data in units1:
        frame = dec.decode(data)
        psnrs.append(_psnr(frame.planes[0], clip[index % len(clip)][0]))

    frames = sum(len(sent_at[st]) for st in streams)
    lat = [v for st in streams for v in latency[st].values()]
    on_time = sum(1 for v in lat if v <= ON_TIME_S)
    exact_sent = sum(len(exact_idx[st]) for st in streams)
    exact_on_time = sum(
        1 for st in streams for i in exact_idx[st] if latency[st].get(i, 1e9) <= ON_TIME_S
    )
    exact_missing = sum(1 for st in streams for i in exact_idx[st] if i not in latency[st])
    wire = sum(tx.counts["wire_octets"] for tx in txs.values())
    lossy = sum(e.stats.lossy_bytes for e in encs.values())
    lossless = sum(e.stats.lossless_bytes for e in encs.values())
    q = np.quantile(lat, [0.5, 0.99]) if lat else [None, None]
    out: dict[str, Any] = {
        "adaptation": adapt,
        "link": asdict(profile),
        "seconds": seconds,
        "fps": fps,
        "size": [w, h],
        "frames_sent": frames,
        "on_time": round(on_time / frames, 4),
        "late": round((len(lat) - on_time) / frames, 4),
        "missing_live": round((frames - len(lat)) / frames, 4),
        "latency_ms_p50": None if q[0] is None else round(float(q[0]) * 1000, 1),
        "latency_ms_p99": None if q[1] is None else round(float(q[1]) * 1000, 1),
        "exact_pictures": exact_sent,
        "exact_on_time": round(exact_on_time / exact_sent, 4) if exact_sent else None,
        "exact_missing_live_to_spool": exact_missing,
        "offered_mbit_s": round(wire * 8 / seconds / 1e6, 2),
        "lossy_mbit_s": round(lossy * 8 / seconds / 1e6, 2),
        "lossless_mbit_s": round(lossless * 8 / seconds / 1e6, 2),
        "link_queue_drops": up.queue_drops,
        "link_lost": up.lost,
        "link_offered_packets": up.offered,
        "psnr_y_camera_1_db": round(float(np.mean(psnrs)), 2),
        "encode_cpu_s": round(cpu["encode"], 1),
        "receivers": {
            k: sum(rx.stats()[k] for rx in rxs.values())
            for k in ("frames_complete", "frames_late", "frames_lost", "plis_sent")
        },
        "key_frame_requests": sum(tx.stats()["key_frame_requests"] for tx in txs.values()),
        "forced_key_pictures": keys.forced,
        "key_requests_deferred": keys.deferred,
    }
    if adapt:
        out["targets_mbit_s_per_second"] = [round(sum(t) / 1e6, 2) for t in targets]
        out["controllers"] = {st: rates[st].stats() for st in streams}
        out["x264_restarts"] = sum(e.lossy_layer.restarts for e in encs.values())
    return out


def run(
    seconds: float,
    size: tuple[int, int],
    links: list[str],
    out: Path,
    clip_path: Path,
) -> dict[str, Any]:
    """Every link, adaptation off then on; prints a table, writes the JSON."""
    fps = 30.0
    clip = load_clip(clip_path, size, 240)
    results: dict[str, Any] = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "clip": clip_path.name,
        "size": list(size),
        "seconds": seconds,
        "on_time_s": ON_TIME_S,
        "cases": {},
    }
    for name in links:
        for adapt in (False, True):
            started = time.perf_counter()
            fig = run_case(clip, name, adapt, seconds, fps)
            fig["wall_s"] = round(time.perf_counter() - started, 1)
            results["cases"][f"{name}/{'on' if adapt else 'off'}"] = fig
            print(
                f"{name:8s} adaptation {'on ' if adapt else 'off'}  offered "
                f"{fig['offered_mbit_s']:5.2f} Mbit/s (lossy {fig['lossy_mbit_s']:.2f}, exact "
                f"{fig['lossless_mbit_s']:.2f})  on time {fig['on_time'] * 100:6.2f} %  late "
                f"{fig['late'] * 100:5.2f} %  missing {fig['missing_live'] * 100:5.2f} %  p50/p99 "
                f"{fig['latency_ms_p50']}/{fig['latency_ms_p99']} ms  exact on time "
                f"{(fig['exact_on_time'] or 0) * 100:.1f} %  PSNR-Y {fig['psnr_y_camera_1_db']} dB",
                flush=True,
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    return results
