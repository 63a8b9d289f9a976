"""Benchmark ``robot``: the robot daemon's pipeline on this machine, four cameras from files.

Rendering (reported apart)
    The simulator (:class:`robot_client.sources.SimSource`: the simulated patient seen by the
    cross rig's four calibrated cameras, breathing, sensor noise) renders each size once into
    a folder the daemon reads as a file source: ``RIG.json`` (:func:`~robot_client.sources.
    sim_rig` for that size) and ``camera-1.y4m`` .. ``camera-4.y4m`` (raw 4:2:0, so reading a
    frame costs what a camera's frame buffer would: a copy). Every frame shows the laser spot
    (``laser_every=1``), the recorded rig's convention, so the daemon measures the distance
    on the file's frames as it does on any recorded visit. Its cost (the base views' ray
    casting, then each set derived from them) is timed here and never counted in the
    pipeline's figures.

The pipeline
    The daemon's own visit (:class:`robot_client.daemon.VisitRun`: ``_make_encoders`` with
    the robot's settings, ``_capture``: source -> distance -> ROI -> four
    :class:`~robot_client.pipeline.CameraEncoder` in the daemon's encode threads -> encrypted
    spool on disk -> one live :class:`~shared.net.media.MediaSender` per camera, SRTP + FEC +
    NACK), from a :class:`~robot_client.sources.FolderSource` paced at the files' 30
    frames/s. The control channel is left out: the four senders are opened to four
    :class:`~shared.net.media.MediaReceiver` sessions in a child process (``python -m
    benchmarks.robot receive``, the server's receiving end without its storage; its CPU is
    reported apart, it is not the robot's), which send real receiver reports back. The ROI
    is a physician's redraw through the daemon's own handler (``Request(what="roi")``) right
    after the default ROI of the first set: a centred elliptic polygon covering
    ``roi_fraction`` of the picture (the must: >= 10 %).

    Figures per run: sets per second sustained (after a warm-up, which holds the default ROI's
    wound segmentation), how late sets were taken from the source (a camera's frame clock),
    latency from capture (the frame clock's moment) to the unit *spooled and handed to the
    socket*, and to the unit *complete at the receiver* (loopback; capture-to-stored adds the
    server's segment sealing, ~0.5 s by design, measured by ``telemed bench server``), exact-ROI
    pictures per second per camera, bytes per layer, and CPU per stage: thread CPU time
    (``time.thread_time``) inside each stage's function, exclusive of the stages it calls,
    beside each OS thread's CPU (``/proc/self/task``) so that work done outside Python threads
    (x264's own threads, OpenCV's pool) shows too. The machine's other load (``/proc/stat``
    less this process and the receiver) is recorded beside every run: the cores are shared.

    Stages: *capture* (the file's frames read, a copy each), *de-interlace* (only interlaced
    files; timed apart on the rendered frames for every size), *measure* (laser spot,
    distance and interval), *wound analysis* (the default ROI's segmentation on the first set;
    the wound report, which the daemon runs on laser-off sets only and so never on recorded
    files, timed apart once), *encode* (x264 layer, the ROI flattening for it, the lossless
    layer, the ROI mask, the rest of the composite unit), *spool* (AES-GCM, SQLite, the sync
    to disk), *transport* (packetising, FEC, SRTP, sending; RTCP), *event loop* (the rest of
    the main thread).

    After each run, camera 1's units as the receiver got them are decoded
    (:class:`~shared.codec.composite.CompositeDecoder`) and every exact picture's ROI, all
    three planes, compared with the file's frame.

Throughput
    The same pipeline unpaced (the source as fast as the pipeline takes it) for a few seconds:
    the frames/s this machine can sustain, for the x264 layer and for the seed's coder.

x264 presets (720p)
    Four streams coded as the daemon codes them (QP 27, zero latency, two threads), per preset:
    CPU per picture, bit rate, PSNR-Y, on the rendered cameras and on a real clip scaled to
    720p (``Megamind``): the simulator's skin is far cheaper to code than camera footage.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import json
import logging
import math
import os
import resource
import secrets
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.server import _machine_busy, _proc_cpu, _quantiles, machine, wait_quiet

SIZES = {"640x480": (640, 480), "720p": (1280, 720), "1080p": (1920, 1080)}
FPS = 30.0
CAMERAS = 4
#: The must: four 720p cameras live at 30 fps (x264 layer), an ROI of >= 10 % exact in
#: >= 5 pictures per second per camera.
MUST_SIZE, MUST_FPS, MUST_EXACT_FPS, MUST_ROI = "720p", 30.0, 5.0, 0.10
#: "Live": a set handed out later than this after its capture is not (the server's deadline).
LIVE_MS = 200.0
#: Share of the nominal rate a run must sustain to count as keeping up.
KEEP_UP = 0.98
#: The stream whose received units are decoded after the run, the exact ROI checked.
KEEP = "camera-1"


# --- rendering ----------------------------------------------------------------------------


def render(folder: Path, width: int, height: int, seconds: float, fps: float) -> dict[str, Any]:
    """The simulator's four cameras into ``folder`` (RIG.json + camera-N.y4m); its timings."""
    from robot_client.sources import SimSource
    from shared.vision import y4m

    folder.mkdir(parents=True, exist_ok=True)
    src = SimSource(
        visit_seconds=seconds, fps=fps, width=width, height=height, laser_every=1,
        realtime=False,
    )  # fmt: skip
    (folder / "RIG.json").write_text(json.dumps(src.rig, indent=1))
    header = y4m.Y4MHeader(width, height, (round(fps * 1000), 1000), "p", (1, 1), "420jpeg")
    t0, c0 = time.perf_counter(), _cpu()
    src._prepare()
    base = (time.perf_counter() - t0, _cpu() - c0)
    streams = [(folder / f"camera-{n}.y4m").open("wb") for n in range(1, CAMERAS + 1)]
    derive = write = 0.0
    derive_cpu = 0.0
    try:
        for s in streams:
            y4m.write_header(s, header)
        for index in range(src.frames):
            t, c = time.perf_counter(), _cpu()
            pictures = src.frame(index)
            derive += time.perf_counter() - t
            derive_cpu += _cpu() - c
            t = time.perf_counter()
            for s, p in zip(streams, pictures, strict=True):
                y4m.write_frame(s, header, list(p.planes))
            write += time.perf_counter() - t
    finally:
        for s in streams:
            s.close()
    return {
        "size": [width, height],
        "frames": src.frames,
        "base_views_s": round(base[0], 2),
        "base_views_cpu_s": round(base[1], 2),
        "per_set_ms": round(1000 * derive / max(1, src.frames), 2),
        "per_set_cpu_ms": round(1000 * derive_cpu / max(1, src.frames), 2),
        "write_s": round(write, 2),
        "bytes": sum((folder / f"camera-{n}.y4m").stat().st_size for n in range(1, 5)),
    }


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


# --- stage accounting ---------------------------------------------------------------------


class Stages:
    """Thread CPU seconds per stage, exclusive of nested stages (a per-thread stack)."""

    def __init__(self) -> None:
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.main_cpu: dict[str, float] = {}  # of it, on the event loop's thread
        self._lock = threading.Lock()
        self._local = threading.local()
        self._main = threading.get_ident()

    def wrap(self, stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            stack: list[float] = self._local.__dict__.setdefault("stack", [])
            stack.append(0.0)  # CPU of the stages nested in this one
            t0 = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.thread_time() - t0
                nested = stack.pop()
                if stack:
                    stack[-1] += spent
                with self._lock:
                    self.cpu[stage] = self.cpu.get(stage, 0.0) + spent - nested
                    self.calls[stage] = self.calls.get(stage, 0) + 1
                    if threading.get_ident() == self._main:
                        self.main_cpu[stage] = self.main_cpu.get(stage, 0.0) + spent - nested

        return timed


@contextlib.contextmanager
def patched(stages: Stages) -> Iterator[None]:
    """Each stage's function wrapped (class and module attributes; restored after)."""
    import robot_client.daemon as daemon
    import robot_client.sources as sources
    import shared.codec.composite as composite
    import shared.codec.layers as layers
    from robot_client.pipeline import CameraEncoder
    from robot_client.spool import Spool
    from shared.codec import lossless
    from shared.codec.lossy import SeedEncoder
    from shared.codec.x264 import X264Encoder
    from shared.net.media import MediaSender
    from shared.vision.deinterlace import Deinterlacer

    targets: list[tuple[Any, str, str]] = [
        (sources.FolderSource, "_read", "capture (file read)"),
        (Deinterlacer, "push", "de-interlace"),
        (daemon, "measure_distance", "measure (spot, distance, interval)"),
        (daemon, "_rois", "wound analysis (default ROI: segmentation)"),
        (daemon, "wound_report", "wound analysis (report)"),
        (CameraEncoder, "encode", "encode: composite unit (rest)"),
        (CameraEncoder, "flush", "encode: composite unit (rest)"),
        (X264Encoder, "encode_planes", "encode: x264 layer"),
        (SeedEncoder, "encode", "encode: seed coder layer"),
        (layers, "flatten", "encode: ROI flattened for x264"),
        (layers, "roi_fills", "encode: ROI flattened for x264"),
        (layers, "roi_map", "encode: ROI flattened for x264"),
        (composite, "masks_of", "encode: ROI masks derived"),
        (lossless, "encode_masked", "encode: lossless ROI layer"),
        (composite, "_code_mask", "encode: ROI mask"),
        (Spool, "put_units", "spool (AES-GCM, SQLite, sync)"),
        (MediaSender, "send", "transport: packetise, FEC, SRTP, send"),
        (MediaSender, "_on_feedback", "transport: RTCP"),
        (MediaSender, "_send_report", "transport: RTCP"),
    ]
    saved = []
    try:
        for owner, name, stage in targets:
            original = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
            saved.append((owner, name, original))
            setattr(owner, name, stages.wrap(stage, original))
        yield
    finally:
        for owner, name, original in reversed(saved):
            setattr(owner, name, original)


def _threads_cpu() -> dict[int, float]:
    """CPU seconds of each thread of this process (native id -> user + system)."""
    out = {}
    tick = os.sysconf("SC_CLK_TCK")
    for task in Path("/proc/self/task").iterdir():
        with contextlib.suppress(OSError, ValueError, IndexError):
            f = (task / "stat").read_text().rpartition(")")[2].split()
            out[int(task.name)] = (int(f[11]) + int(f[12])) / tick
    return out


def _thread_kind(name: str | None) -> str:
    if name is None:
        return "native threads (x264, OpenCV, numba pools)"
    if name == "MainThread":
        return "event loop (main thread)"
    for prefix, kind in (
        ("encode", "encode workers"),
        ("spool", "spool writer"),
        ("wound", "wound analysis worker"),
        ("measure", "measure worker"),
        ("asyncio", "to_thread workers (file reads)"),
    ):
        if name.startswith(prefix):
            return kind
    return "other Python threads"


# --- the receiving end (a child process) ----------------------------------------------------


async def _receive(cfg: dict[str, Any]) -> dict[str, Any]:
    from shared.net.media import MediaReceiver, ReceivedFrame
    from shared.protocol.session import ReceiverConfig

    key = bytes.fromhex(cfg["key"])
    frames: dict[str, list[list[Any]]] = {}
    receivers = []
    for stream, salt in cfg["salts"].items():
        got = frames.setdefault(stream, [])

        def consume(f: ReceivedFrame, got: list[Any] = got, keep: bool = stream == KEEP) -> None:
            got.append([f.index, f.arrival, f.on_time, f.data.hex() if keep else len(f.data)])

        rx = MediaReceiver(("127.0.0.1", 0), key, consume, ReceiverConfig(),
                           salt=bytes.fromhex(salt))  # fmt: skip
        await rx.start()
        receivers.append((stream, rx))
    print(json.dumps({s: rx.ports[0] for s, rx in receivers}), flush=True)
    c0 = _cpu()
    with contextlib.suppress(TimeoutError):  # every sender's BYE, or the limit
        await asyncio.wait_for(
            asyncio.gather(*(rx.ended.wait() for _, rx in receivers)), float(cfg["limit_s"])
        )
    stats = {s: rx.stats() for s, rx in receivers}
    for _, rx in receivers:
        await rx.aclose()
    return {"frames": frames, "stats": stats, "cpu_s": round(_cpu() - c0, 3)}


def receive_main() -> None:
    """``python -m benchmarks.robot receive`` (configuration in TELEMED_BENCH_CONFIG)."""
    logging.basicConfig(level=logging.WARNING)
    cfg = json.loads(os.environ["TELEMED_BENCH_CONFIG"])
    out = asyncio.run(_receive(cfg))
    Path(cfg["out"]).write_text(json.dumps(out))


class Receiver:
    """The child process holding the four receiving sessions."""

    def __init__(self, key: bytes, streams: list[str], limit_s: float, folder: Path) -> None:
        self.salts = {s: secrets.token_bytes(8) for s in streams}
        self.out = folder / "receiver.json"
        cfg = {"key": key.hex(), "salts": {s: v.hex() for s, v in self.salts.items()},
               "limit_s": limit_s, "out": str(self.out)}  # fmt: skip
        env = {**os.environ, "TELEMED_BENCH_CONFIG": json.dumps(cfg)}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.robot", "receive"],
            stdout=subprocess.PIPE, env=env, text=True,
        )  # fmt: skip
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError("the receiver process did not start")
        self.ports: dict[str, int] = json.loads(line)
        self.cpu0 = _proc_cpu(self.proc.pid)

    def cpu(self) -> float:
        with contextlib.suppress(OSError):
            return _proc_cpu(self.proc.pid) - self.cpu0
        return 0.0

    def result(self, timeout: float = 60.0) -> dict[str, Any]:
        self.proc.wait(timeout)
        return dict(json.loads(self.out.read_text()))

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


# --- one pipeline run -----------------------------------------------------------------------


def ellipse_polygon(width: int, height: int, fraction: float, n: int = 96) -> list[list[float]]:
    """A centred elliptic polygon (the picture's aspect) covering ``fraction`` of the picture."""
    # a polygon of n vertices on the ellipse covers (n/2pi) sin(2pi/n) of the ellipse
    k = math.sqrt(fraction * 4.0 / math.pi / (n / (2 * math.pi) * math.sin(2 * math.pi / n)))
    cx, cy = width / 2.0, height / 2.0
    return [
        [cx + k * width / 2.0 * math.cos(t), cy + k * height / 2.0 * math.sin(t)]
        for t in (2 * math.pi * i / n for i in range(n))
    ]


async def _pipeline(
    folder: Path,
    work: Path,
    ca_pem: str,
    *,
    codec: str,
    realtime: bool,
    max_sets: int | None,
    roi_fraction: float,
    settings_extra: dict[str, Any],
    warmup_s: float,
    wound_report_at: int | None = None,
) -> dict[str, Any]:
    from robot_client.agenda import AdminLink
    from robot_client.cli import apply_threads
    from robot_client.config import RobotSettings
    from robot_client.credentials import Credentials
    from robot_client.daemon import VisitRun
    from robot_client.sources import FolderSource
    from robot_client.spool import Spool
    from shared.net.media import MediaSender
    from shared.protocol import control as msg
    from shared.protocol.session import SenderConfig

    key = secrets.token_bytes(32)
    # no admin service or control channel: nothing is ever asked of these URLs
    creds = Credentials(uuid.uuid4(), "bench-robot", "unused", key, ca_pem,
                        "https://127.0.0.1:9", "https://127.0.0.1:9")  # fmt: skip
    settings = RobotSettings(workdir=work, audio="off", sensors="off", lossy_codec=codec,
                             **settings_extra)  # fmt: skip
    apply_threads(settings)  # as `telemed robot run` does for its process
    admin = AdminLink(creds, creds.admin_url)
    spool = Spool(work / "spool", key, settings.spool_max_bytes)
    source = FolderSource(folder, realtime=realtime)
    booking = {"id": str(uuid.uuid4()), "starts_at": "2027-03-01T09:00:00+00:00"}
    run = VisitRun(settings, creds, admin, spool, source, booking, "https://127.0.0.1:9")
    run.visit_id = "bench"
    stages = Stages()
    # per set: when the capture loop took it, and when its units were spooled and sent
    taken: dict[int, tuple[float, float]] = {}  # index -> (captured_at, taken at)
    emitted: dict[tuple[str, int], tuple[float, float]] = {}  # -> (captured_at, sent at)
    read, emit, default_rois = source.read, run._emit, run._default_rois
    polygon = ellipse_polygon(source.width, source.height, roi_fraction)
    count = 0

    async def read_set() -> Any:
        nonlocal count
        if max_sets is not None and count >= max_sets:
            return None
        pictures = await read()
        if pictures:
            count += 1
            taken[pictures[0].index] = (pictures[0].captured_at, time.time())
            if count == wound_report_at and run.rois.get("camera-1") is not None:
                # what the daemon starts on a laser-off set after a redraw (a file's frames
                # are all laser frames, so it never comes due on its own): the wound report
                roi = run.rois["camera-1"]
                assert roi is not None
                run._wound_task = asyncio.create_task(
                    run._report_wound(pictures, roi, 0, run.last_distance_mm or 600.0)
                )
        return pictures

    async def emit_units(units: list[Any]) -> None:
        await emit(units)
        now = time.time()
        for u in units:
            emitted[(u.stream, u.index)] = (u.captured_at, now)

    async def rois_then_redraw(pictures: list[Any]) -> None:
        await default_rois(pictures)
        await run._on_message(msg.Request(visit_id="bench", what="roi", polygon=polygon))

    source.read = read_set  # type: ignore[method-assign]
    run._emit = emit_units  # type: ignore[method-assign]
    run._default_rois = rois_then_redraw  # type: ignore[method-assign]
    with patched(stages):
        run._make_encoders()
        streams = list(run.encoders)
        receiver = Receiver(key, streams, 600.0, work)
        try:
            for stream, enc in run.encoders.items():
                sender = MediaSender(("127.0.0.1", receiver.ports[stream]), key, SenderConfig(),
                                     salt=receiver.salts[stream],
                                     on_key_request=enc.request_key)  # fmt: skip
                await sender.start()
                run.senders[stream] = sender
                run.live_from[stream] = 0
            threads0 = _threads_cpu()
            busy0, c0, w0 = _machine_busy(), _cpu(), time.monotonic()
            rx0 = receiver.cpu()
            try:
                await run._capture()
            finally:
                wall = time.monotonic() - w0
                cpu, busy1 = _cpu() - c0, _machine_busy()
                rx_cpu = receiver.cpu() - rx0
                threads1 = _threads_cpu()
                names = {t.native_id: t.name for t in threading.enumerate()}
                sender_stats = {}
                for stream, sender in run.senders.items():
                    await sender.aclose(drain=1.0)
                    sender_stats[stream] = sender.stats()
                run.senders.clear()
                run.pool.shutdown(wait=True)
                run.analysis.shutdown(wait=True)
                run.spool_writer.shutdown(wait=True)
            received = receiver.result()
        finally:
            receiver.kill()
            await run.http.aclose()
            await admin.aclose()
            await source.aclose()
            spool.close()
    threads: dict[str, float] = {}
    for tid, after in threads1.items():
        kind = _thread_kind(names.get(tid))
        threads[kind] = threads.get(kind, 0.0) + after - threads0.get(tid, 0.0)
    return _figures(
        run, source, stages, taken, emitted, received, sender_stats, threads,
        wall=wall, cpu=cpu, rx_cpu=rx_cpu, busy=(busy1[0] - busy0[0], busy1[1] - busy0[1]),
        warmup_s=warmup_s if realtime else 0.0, realtime=realtime,
        roi_fraction=roi_fraction, polygon=polygon, folder=folder,
    )  # fmt: skip


def _figures(
    run: Any,
    source: Any,
    stages: Stages,
    taken: dict[int, tuple[float, float]],
    emitted: dict[tuple[str, int], tuple[float, float]],
    received: dict[str, Any],
    sender_stats: dict[str, Any],
    threads: dict[str, float],
    *,
    wall: float,
    cpu: float,
    rx_cpu: float,
    busy: tuple[float, float],
    warmup_s: float,
    realtime: bool,
    roi_fraction: float,
    polygon: list[list[float]],
    folder: Path,
) -> dict[str, Any]:
    from robot_client.pipeline import roi_from_polygon

    sets = sorted(taken)
    first_capture = taken[sets[0]][0] if sets else 0.0
    if realtime:  # the warm-up: the default ROI's segmentation on the first set, catching up
        steady = [i for i in sets if taken[i][0] - first_capture >= warmup_s]
    else:  # unpaced: from the third set or the first tenth on
        steady = sets[max(2, len(sets) // 10) :]
    done_at: dict[int, float] = {}  # set -> when its last unit was spooled and sent
    for (_, i), (_, t) in emitted.items():
        done_at[i] = max(t, done_at.get(i, t))
    # sustained rate: sets emitted per second over the steady window (emission times)
    done = sorted(done_at[i] for i in steady if i in done_at)
    rate = (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else 0.0
    capture_span = taken[steady[-1]][0] - taken[steady[0]][0] if len(steady) > 1 else 0.0
    clock_rate = (len(steady) - 1) / capture_span if capture_span > 0 else 0.0
    late = sorted(taken[i][1] - taken[i][0] for i in steady)
    steady_set = set(steady)
    spooled = sorted(t - c for (_, i), (c, t) in emitted.items() if i in steady_set)
    arrivals = []
    on_time = total = 0
    for stream, rows in received.get("frames", {}).items():
        for index, arrival, ok, _n in rows:
            if index in steady_set and (stream, index) in emitted:
                arrivals.append(arrival - emitted[(stream, index)][0])
                on_time += int(ok)
                total += 1
    arrivals.sort()
    span = max(wall, 1e-9)
    by_cost = sorted(stages.cpu.items(), key=lambda kv: -kv[1])
    stage_ms = {k: round(1000 * v / span, 1) for k, v in by_cost}
    main_thread = threads.get("event loop (main thread)", 0.0)
    on_loop = sum(stages.main_cpu.values())
    stage_ms["event loop (asyncio, the capture loop, other)"] = round(
        1000 * max(0.0, main_thread - on_loop) / span, 1
    )
    encoders = run.encoders
    mask = roi_from_polygon(polygon, source.width, source.height)
    per_camera = {}
    duration = (sets[-1] - sets[0] + 1) / source.fps if sets else 0.0
    for stream, enc in encoders.items():
        st = enc.stats
        per_s = 1.0 / duration if duration else 0.0  # per second of video
        per_camera[stream] = {
            "pictures": st.pictures,
            "exact_pictures": st.exact_pictures,
            "exact_per_s": round(st.exact_pictures * per_s, 2),
            "key_units": st.key_units,
            "lossless_mbit_s": round(8 * st.lossless_bytes * per_s / 1e6, 3),
            "lossy_mbit_s": round(8 * st.lossy_bytes * per_s / 1e6, 3),
            "exact_every": enc.exact_every,
            "exact_offset": enc.exact_offset,
        }
    stream_stats = {
        s: {k: v for k, v in st.items() if k in (
            "frames_sent", "packets_sent", "fec_packets", "rtx_packets", "nacks_received",
            "key_frame_requests")}
        for s, st in sender_stats.items()
    }  # fmt: skip
    return {
        "sets": len(sets),
        "steady_sets": len(steady),
        "warmup_s": warmup_s,
        "wall_s": round(wall, 2),
        "sets_per_s": round(rate, 2),
        "frame_clock_sets_per_s": round(clock_rate, 2),
        "nominal_fps": source.fps if realtime else None,
        "first_set_ms": round(1000 * (done_at[sets[0]] - taken[sets[0]][0]))
        if sets and sets[0] in done_at
        else None,
        "taken_late_ms": _quantiles(late),
        "capture_to_spooled_sent_ms": _quantiles(spooled),
        "capture_to_received_ms": _quantiles(arrivals),
        "slow_sets": [
            [i, round(1000 * (done_at[i] - c))]
            for i, (c, _) in sorted(taken.items())
            if i in done_at and done_at[i] - c > 0.1
        ][:200],
        "received_on_time": round(on_time / total, 5) if total else None,
        "received_frames": total,
        "sent_over_live_ms": round(sum(x > LIVE_MS / 1000 for x in spooled) / len(spooled), 5)
        if spooled else None,
        "roi": {"drawn": "centred elliptic polygon, a physician's redraw after the first set",
                "fraction_asked": roi_fraction, "fraction": round(float(mask.mean()), 4),
                "default_roi_before": run.roi_method},  # fmt: skip
        "per_camera": per_camera,
        "cpu": {
            "robot_cores": round(cpu / span, 3),
            "receiver_cores": round(rx_cpu / span, 3),
            "machine_cores": round(busy[0] / span, 3),
            "others_cores": round(max(0.0, busy[0] - cpu - rx_cpu) / span, 3),
            "cpu_pressure_some": round(busy[1] / span, 3),
            "stage_ms_per_s": stage_ms,
            "stage_calls": dict(sorted(stages.calls.items())),
            "threads_ms_per_s": {k: round(1000 * v / span, 1) for k, v in
                                 sorted(threads.items(), key=lambda kv: -kv[1])},  # fmt: skip
        },
        "transport": stream_stats,
        "exact_roi_check": verify_exact(folder, received.get("frames", {}).get(KEEP, [])),
        "receiver": {s: {k: v for k, v in st.items() if k in (
            "frames_complete", "frames_late", "frames_lost", "packets_lost_before_repair",
            "packets_lost_after_repair")} for s, st in received.get("stats", {}).items()},
    }  # fmt: skip


def verify_exact(folder: Path, rows: list[list[Any]]) -> dict[str, Any]:
    """Decode the units :data:`KEEP` received (in index order) and compare each exact
    picture's ROI, all three planes, with the file's frame: what a physician's ``frame``
    would show. Counts units, exact pictures and mismatching ones."""
    from shared.codec.composite import CompositeDecoder, masks_of
    from shared.vision.video import open_video

    units = {int(r[0]): bytes.fromhex(r[3]) for r in rows if isinstance(r[3], str)}
    camera = int(KEEP.rsplit("-", 1)[1])
    dec = CompositeDecoder()
    exact = bad = undecodable = 0
    with open_video(folder / f"camera-{camera}.y4m") as (_, frames):
        for index, planes in enumerate(frames):
            if index not in units:
                continue
            try:
                got = dec.decode(units[index])
            except Exception:  # noqa: BLE001 (counted)
                undecodable += 1
                continue
            if got.mask is None:
                continue
            exact += 1
            for a, b, m in zip(got.planes, planes, masks_of(got.mask), strict=True):
                if not np.array_equal(a[m], b[m]):
                    bad += 1
                    break
    return {"stream": KEEP, "units": len(units), "exact_pictures": exact,
            "roi_mismatches": bad, "undecodable": undecodable}  # fmt: skip


def pipeline(folder: Path, **options: Any) -> dict[str, Any]:
    """One run of the daemon's pipeline on ``folder`` (see :func:`_pipeline`)."""
    from shared.security.tls import ensure_local_tls

    work = Path(tempfile.mkdtemp(prefix="bench-robot-run-", dir=options.pop("work_root", None)))
    try:
        ca_pem = ensure_local_tls(work / "tls").ca_cert.read_text()
        return asyncio.run(_pipeline(folder, work, ca_pem, **options))
    finally:
        shutil.rmtree(work, ignore_errors=True)


# --- stages timed apart ---------------------------------------------------------------------


def apart(folder: Path, sets: int = 10) -> dict[str, Any]:
    """Per-picture costs of the stages a file run does not exercise (or not per frame): the
    de-interlacer (as if the cameras were interlaced: two fields in, two pictures out), the
    wound report (the analysis on one set), the default ROI's segmentation."""
    from robot_client.pipeline import default_roi, wound_report
    from robot_client.sources import FolderSource
    from shared.vision.deinterlace import DEFAULT_METHOD, Deinterlacer

    src = FolderSource(folder, realtime=False)
    try:
        got = [src._read(time.time()) for _ in range(sets)]
    finally:
        asyncio.run(src.aclose())
    pictures = [s for s in got if s]
    engines = [Deinterlacer(DEFAULT_METHOD, "tff") for _ in range(3)]
    for s in pictures[:3]:  # warm-up: the motion-adaptive kernel answers two fields late
        for e, p in zip(engines, s[0].planes, strict=True):
            e.push(p)
    # process CPU (numba's and OpenCV's pools included), nothing else running here
    t = _cpu()
    outs = 0
    for s in pictures[3:]:  # each frame as two fields: two progressive pictures out
        for e, p in zip(engines, s[0].planes, strict=True):
            outs += len(e.push(p)) if e is engines[0] else 0
    deint = (_cpu() - t) / max(1, outs)
    t = _cpu()
    mask, how = default_roi(pictures[0][0])
    seg = _cpu() - t
    t = _cpu()
    report_ok = True
    try:
        wound_report(pictures[1], src.rig, mask, 600.0)
    except Exception:  # noqa: BLE001 (reported, not raised)
        report_ok = False
    report = _cpu() - t
    return {
        "deinterlace_ms_per_picture": round(1000 * deint, 2),
        "default_roi_ms_per_picture": round(1000 * seg, 1),
        "default_roi_method": how,
        "wound_report_ms_per_set": round(1000 * report, 1),
        "wound_report_ok": report_ok,
    }


def presets(folder: Path, clip: Path | None, pictures: int = 60) -> dict[str, Any]:
    """The x264 layer's presets on four 720p streams as the daemon codes them (constant QP
    27, zero latency, two encode threads): process CPU per picture, kbit/s at 30 frames/s,
    PSNR-Y of the decoded pictures; on the rendered cameras and on a real clip scaled to
    the same size (camera noise and real motion cost x264 several times what the simulator's
    smooth skin does)."""
    from concurrent.futures import ThreadPoolExecutor

    from benchmarks.lossy import _scale, load, psnr
    from robot_client.sources import FolderSource
    from shared.codec.x264 import H264Decoder, X264Encoder

    src = FolderSource(folder, realtime=False)
    try:
        sim = [src._read(time.time()) for _ in range(pictures)]
    finally:
        asyncio.run(src.aclose())
    w, h = src.width, src.height
    contents: dict[str, list[list[Any]]] = {
        "simulator": [[list(p.planes) for p in s] for s in sim if s]
    }
    if clip is not None and clip.exists():
        frames, _ = load(clip, pictures)
        scaled = [_scale(f, w, h) for f in frames]
        contents[f"{clip.stem} (scaled to {w}x{h})"] = [[f] * CAMERAS for f in scaled]
    out: dict[str, Any] = {}
    with ThreadPoolExecutor(max_workers=2) as pool:
        for name, sets in contents.items():
            rows = {}
            for preset in ("veryfast", "superfast", "ultrafast"):
                encs = [X264Encoder(w, h, FPS, None, preset=preset, gop=round(FPS), qp=27)
                        for _ in range(CAMERAS)]  # fmt: skip
                units: list[list[bytes]] = [[] for _ in range(CAMERAS)]

                def one(i: int, planes: list[Any], encs: list[Any] = encs) -> bytes:
                    return bytes(encs[i].encode_planes(planes)[0])

                c0 = _cpu()
                for s in sets:
                    for i, au in enumerate(pool.map(one, range(CAMERAS), s)):
                        units[i].append(au)
                cpu = _cpu() - c0
                dec = H264Decoder()
                quality = []
                for au, s in zip(units[0], sets, strict=True):
                    got = dec.decode(au)
                    if got is not None:
                        quality.append(psnr(got[0], s[0][0]))
                n = len(sets) * CAMERAS
                rows[preset] = {
                    "cpu_ms_per_picture": round(1000 * cpu / n, 2),
                    "kbit_s_per_camera": round(
                        8 * sum(len(u) for u in units[0]) / len(sets) * FPS / 1000, 1
                    ),
                    "psnr_y_db": round(float(np.mean(quality)), 2) if quality else None,
                }
            out[name] = rows
    return out


# --- the whole benchmark --------------------------------------------------------------------


def run(
    *,
    sizes: list[str],
    seconds: float,
    throughput_seconds: float,
    seed_sets: int,
    roi_fraction: float,
    exact_fps: float | None,
    preset: str | None,
    quiet_wait_s: float,
    keep: Path | None,
    clip: Path | None,
    out: Path,
) -> dict[str, Any]:
    from robot_client.cli import apply_threads
    from robot_client.config import RobotSettings

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s %(message)s")
    defaults = RobotSettings()
    apply_threads(defaults)  # the robot's process as `telemed robot run` sets it up
    exact_fps = defaults.exact_fps if exact_fps is None else exact_fps
    preset = preset or defaults.x264_preset
    root = Path(tempfile.mkdtemp(prefix="bench-robot-"))
    results: dict[str, Any] = {
        "machine": machine(),
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "settings": {"fps": FPS, "cameras": CAMERAS, "seconds": seconds,
                     "roi_fraction": roi_fraction, "exact_fps": exact_fps, "preset": preset,
                     "measure_hz": defaults.measure_hz,
                     "opencv_threads": defaults.opencv_threads},
        "sizes": {},
    }  # fmt: skip
    extra = {"exact_fps": exact_fps, "x264_preset": preset}
    try:
        for name in sizes:
            w, h = SIZES[name]
            folder = root / name
            print(f"== {name}: rendering {seconds:g} s of four cameras", flush=True)
            entry: dict[str, Any] = {"render": render(folder, w, h, seconds, FPS)}
            _print_render(name, entry["render"])
            entry["apart"] = apart(folder)
            if name == MUST_SIZE:
                entry["x264_presets"] = presets(folder, clip)
            entry["live_x264"] = _point(
                folder, quiet_wait_s, codec="x264", realtime=True, max_sets=None,
                roi_fraction=roi_fraction, settings_extra=extra, warmup_s=2.0,
            )  # fmt: skip
            _print_point(f"{name} x264 live (30 fps)", entry["live_x264"])
            if name == MUST_SIZE:
                entry["live_x264_wound_report"] = _point(
                    folder, quiet_wait_s, codec="x264", realtime=True, max_sets=None,
                    roi_fraction=roi_fraction, settings_extra=extra, warmup_s=2.0,
                    wound_report_at=round(5 * FPS),
                )  # fmt: skip
                _print_point(f"{name} x264 live, a wound report at 5 s",
                             entry["live_x264_wound_report"])  # fmt: skip
            entry["throughput_x264"] = _point(
                folder, quiet_wait_s, codec="x264", realtime=False,
                max_sets=round(throughput_seconds * FPS), roi_fraction=roi_fraction,
                settings_extra=extra, warmup_s=0.0,
            )  # fmt: skip
            _print_point(f"{name} x264 unpaced", entry["throughput_x264"])
            if seed_sets:
                entry["throughput_seed"] = _point(
                    folder, quiet_wait_s, codec="seed", realtime=False, max_sets=seed_sets,
                    roi_fraction=roi_fraction, settings_extra=extra, warmup_s=0.0,
                )  # fmt: skip
                _print_point(f"{name} seed unpaced", entry["throughput_seed"])
            results["sizes"][name] = entry
            if keep is None:
                shutil.rmtree(folder, ignore_errors=True)
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=1) + "\n")
    finally:
        if keep is not None:
            keep.mkdir(parents=True, exist_ok=True)
            for child in root.iterdir():
                shutil.move(str(child), keep / child.name)
        shutil.rmtree(root, ignore_errors=True)
    results["must"] = must(results)
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results["must"], indent=1))
    return results


def _point(folder: Path, quiet_wait_s: float, **options: Any) -> dict[str, Any]:
    quiet = wait_quiet(quiet_wait_s) if quiet_wait_s > 0 else None
    load = [round(x, 2) for x in os.getloadavg()]
    fig = pipeline(folder, **options)
    fig["quiet_wait"] = quiet
    fig["load_average_before"] = load
    return fig


def must(results: dict[str, Any]) -> dict[str, Any]:
    """Whether the must holds: 720p, x264, 30 fps sustained and live, the ROI >= 10 %
    exact in >= 5 pictures per second per camera."""
    entry = results["sizes"].get(MUST_SIZE, {}).get("live_x264")
    if not entry:
        return {"met": None, "why": f"no {MUST_SIZE} live run"}
    exact = min(c["exact_per_s"] or 0 for c in entry["per_camera"].values())
    check = entry["exact_roi_check"]
    checks = {
        "sustained_fps": entry["sets_per_s"] >= KEEP_UP * MUST_FPS
        and entry["frame_clock_sets_per_s"] >= KEEP_UP * MUST_FPS,
        "live": (entry["capture_to_spooled_sent_ms"]["p99"] or 1e9) <= LIVE_MS,
        "roi_fraction": entry["roi"]["fraction"] >= MUST_ROI,
        "exact_per_s": exact >= MUST_EXACT_FPS,
        "exact_roi_bit_exact": check["exact_pictures"] > 0
        and check["roi_mismatches"] == 0
        and check["undecodable"] == 0,
    }
    return {
        "met": all(checks.values()),
        "checks": checks,
        "sets_per_s": entry["sets_per_s"],
        "capture_to_spooled_sent_p99_ms": entry["capture_to_spooled_sent_ms"]["p99"],
        "exact_per_s_min": exact,
        "roi_fraction": entry["roi"]["fraction"],
        "robot_cores": entry["cpu"]["robot_cores"],
        "others_cores": entry["cpu"]["others_cores"],
    }


def _print_render(name: str, r: dict[str, Any]) -> None:
    print(f"   render {name}: base views {r['base_views_s']} s, {r['per_set_ms']} ms per set "
          f"of four ({r['frames']} sets), {r['bytes'] / 1e9:.2f} GB", flush=True)  # fmt: skip


def _print_point(label: str, p: dict[str, Any]) -> None:
    cams = p["per_camera"].values()
    exact = min(c["exact_per_s"] or 0 for c in cams)
    cpu = p["cpu"]
    print(
        f"   {label}: {p['sets_per_s']} sets/s (clock {p['frame_clock_sets_per_s']}), "
        f"capture->spooled+sent p50/p99 {p['capture_to_spooled_sent_ms']['p50']}/"
        f"{p['capture_to_spooled_sent_ms']['p99']} ms, ->received "
        f"{p['capture_to_received_ms']['p50']}/{p['capture_to_received_ms']['p99']} ms, "
        f"exact {exact}/s/camera, robot {cpu['robot_cores']} cores, receiver "
        f"{cpu['receiver_cores']}, others {cpu['others_cores']}",
        flush=True,
    )
    for stage, ms in cpu["stage_ms_per_s"].items():
        print(f"      {stage:<52} {ms:8.1f} ms/s")


if __name__ == "__main__":
    if sys.argv[1:] == ["receive"]:
        receive_main()
    else:
        raise SystemExit("usage: python -m benchmarks.robot receive")
