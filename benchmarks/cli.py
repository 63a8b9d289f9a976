"""``telemed bench NAME``: run one benchmark, print its table, write its JSON."""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from benchmarks.machine import machine, stamp


class _BenchTyper(typer.Typer):
    """Every command's results file records the machine it ran on.

    Each benchmark command takes ``out`` (its JSON results file); the machine block
    (:func:`benchmarks.machine.machine`) is taken as the command starts and put under
    ``machine`` in ``out`` once the command has written it. A command that fails, or
    writes no file, leaves ``out`` as it was.
    """

    def command(self, *args: Any, **kwargs: Any) -> Callable[[Callable[..., Any]], Any]:
        register = super().command(*args, **kwargs)

        def decorator(fn: Callable[..., Any]) -> Any:
            @functools.wraps(fn)
            def recorded(*a: Any, **kw: Any) -> Any:
                block, began = machine(), time.time()
                result = fn(*a, **kw)
                out = kw.get("out")
                if isinstance(out, Path) and out.exists() and out.stat().st_mtime >= began - 1:
                    stamp(out, block)
                return result

            return register(recorded)

        return decorator


app = _BenchTyper(help="Benchmarks (our code beside its anchor, in one run).", no_args_is_help=True)

RESULTS = Path(__file__).parent / "results"
#: The shared data sets beside the repository (../shared/data).
DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data"


@app.command("admin-api")
def admin_api(
    seconds: Annotated[float, typer.Option(help="seconds per closed-loop measurement")] = 10.0,
    connections: Annotated[int, typer.Option(help="concurrent connections")] = 64,
    rate: Annotated[
        list[float] | None, typer.Option(help="requests/s of an open-loop run (repeatable)")
    ] = None,
    postgres_url: Annotated[str, typer.Option(envvar="TELEMED_TEST_POSTGRES_URL")] = (
        "postgresql+asyncpg://postgres@127.0.0.1:5432/postgres"
    ),
    backend: Annotated[list[str] | None, typer.Option(help="sqlite and/or postgresql")] = None,
    workers: Annotated[int, typer.Option(help="server worker processes")] = 2,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "admin-api.json",
) -> None:
    """Requests/s and p50/p99 latency of the agenda and visit listings under load."""
    from benchmarks.admin_api import run

    run(
        seconds=seconds,
        connections=connections,
        rates=rate or [100.0, 200.0, 500.0],
        postgres_url=postgres_url,
        backends=backend or ["sqlite", "postgresql"],
        workers=workers,
        out=out,
    )


@app.command("distance")
def distance(
    trials: Annotated[int, typer.Option(help="Monte Carlo trials per (distance, noise)")] = 10_000,
    distance_mm: Annotated[list[float] | None, typer.Option(help="true distances")] = None,
    noise_px: Annotated[list[float] | None, typer.Option(help="spot noise, pixels")] = None,
    seed: Annotated[int, typer.Option()] = 2026,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "distance.json",
) -> None:
    """Distance error and interval coverage/width per method on the simulated cross."""
    from benchmarks.distance import run

    run(
        trials=trials,
        distances=distance_mm or [500.0, 1000.0, 1500.0],
        noises=noise_px or [0.1, 0.25, 0.5],
        seed=seed,
        out=out,
    )


@app.command("deinterlace")
def deinterlace(
    clip: Annotated[list[Path] | None, typer.Option(help="progressive clips (repeatable)")] = None,
    speed_frames: Annotated[int, typer.Option(help="interlaced 1080p frames timed")] = 30,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "deinterlace.json",
) -> None:
    """PSNR over the missing rows, SSIM and 1080p speed: ours vs FFmpeg yadif/bwdif/w3fdif."""
    from benchmarks.deinterlace import run

    clips = clip or sorted((DATA / "video").glob("*.*"))
    if not clips:
        raise typer.BadParameter(f"no clips in {DATA / 'video'}; pass --clip")
    run(clips=clips, speed_frames=speed_frames, out=out)


@app.command("denoise")
def denoise(
    frames: Annotated[int, typer.Option(help="frames per clip")] = 30,
    sigma: Annotated[list[float] | None, typer.Option(help="added noise std (repeatable)")] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "denoise.json",
) -> None:
    """The temporal denoise stage vs FFmpeg atadenoise/fftdnoiz and OpenCV NL-means: PSNR (also
    where the picture moves), 1-core speed, the lossless ROI's and libx264's bits, distance."""
    from benchmarks.denoise import run

    run(frames=frames, sigmas=sigma or [3.0, 6.0], megamind=DATA / "video" / "Megamind.avi",
        out=out)  # fmt: skip


@app.command("lossless")
def lossless(
    image: Annotated[list[Path] | None, typer.Option(help="images (repeatable)")] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "lossless.json",
    only: Annotated[
        str | None, typer.Option(help="one section: 'images' or 'temporal' (default: both)")
    ] = None,
    frames: Annotated[int, typer.Option(help="temporal: frames per clip")] = 60,
    key_interval: Annotated[int, typer.Option(help="temporal: frames per key unit")] = 30,
) -> None:
    """Bits per pixel and speed: the seed's lossless coder vs PNG, JPEG-LS, JPEG 2000, WebP,
    JPEG XL, FFV1; ``temporal``: video ROIs intra-only vs temporal vs FFV1 and x264 qp 0."""
    from benchmarks.lossless import run, run_temporal

    if only not in (None, "images", "temporal"):
        raise typer.BadParameter(f"--only takes 'images' or 'temporal', not {only!r}")
    if only != "temporal":
        images = image or sorted((DATA / "images").glob("*/*.png"))
        if not images:
            raise typer.BadParameter(f"no images in {DATA / 'images'}; pass --image")
        run(images=images, out=out)
    if only != "images":
        clips = [DATA / "video" / "Megamind.avi", DATA / "video" / "bikes.mp4"]
        run_temporal(clips, frames, key_interval, out, sim_frames=frames // 2)


@app.command("lossy")
def lossy(
    clip: Annotated[list[Path] | None, typer.Option(help="clips (repeatable)")] = None,
    frames: Annotated[int, typer.Option(help="pictures per clip")] = 100,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "lossy.json",
) -> None:
    """Rate-distortion (BD-rate vs x264 medium), the 50:1 I picture, the composite ROI frame,
    encode speed: the seed's lossy coder beside x264."""
    from benchmarks.lossy import run

    clips = clip or sorted((DATA / "video").glob("*.*"))
    if not clips:
        raise typer.BadParameter(f"no clips in {DATA / 'video'}; pass --clip")
    run(clips=clips, frames=frames, out=out)


@app.command("wound")
def wound(
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "wound.json",
    only: Annotated[
        str | None,
        typer.Option(
            help="run these sections only (segmentation, area, volume, colour; comma-separated), "
            "keeping the rest"
        ),
    ] = None,
) -> None:
    """Wound segmentation: Dice/IoU/precision/recall on held-out FUSeg and on Medetec."""
    from benchmarks.wound import run

    run(data=DATA / "wound", out=out, only=only)


@app.command("transport")
def transport(
    seconds: Annotated[float, typer.Option(help="seconds of streaming per point")] = 30.0,
    mode: Annotated[list[str] | None, typer.Option(help="nack, fec, fec+nack (repeatable)")] = None,
    point: Annotated[list[str] | None, typer.Option(help="link points (default: all)")] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "transport.json",
) -> None:
    """Four 1080p cameras + audio through the emulator: delivery, loss, overhead, latency."""
    from benchmarks.transport import MODES, points, run

    modes = mode or list(MODES)
    names = point or list(points())
    bad = [m for m in modes if m not in MODES] + [p for p in names if p not in points()]
    if bad:
        raise typer.BadParameter(f"unknown mode or point: {', '.join(bad)}")
    run(seconds, modes, names, out)


@app.command("adapt")
def adapt(
    seconds: Annotated[float, typer.Option(help="seconds of video per case")] = 20.0,
    size: Annotated[str, typer.Option(help="picture size WxH")] = "1280x720",
    link: Annotated[
        list[str] | None, typer.Option(help="netem profile, or NAME@RATE (repeatable)")
    ] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "adaptation.json",
) -> None:
    """The robot's rate adaptation on and off: four cameras of a real clip over a link."""
    from benchmarks.adaptation import run

    ((w, h),) = _pairs([size], "--size")
    run(seconds, (w, h), link or ["wimax", "wimax@8e6"], out, DATA / "video" / "Megamind.avi")


def _pairs(values: list[str], what: str) -> list[tuple[int, int]]:
    out = []
    for v in values:
        a, sep, b = v.partition("x")
        if not sep or not a.isdigit() or not b.isdigit():
            raise typer.BadParameter(f"{what} must be AxB (two integers), got {v!r}")
        out.append((int(a), int(b)))
    return out


@app.command("server")
def server(
    robots: Annotated[
        list[int] | None, typer.Option(help="robots per ingest run (repeatable; in order)")
    ] = None,
    seconds: Annotated[float, typer.Option(help="seconds of capture per ingest run")] = 20.0,
    ingest_database: Annotated[
        str, typer.Option(help="the hospital's database: sqlite (embedded) or postgresql")
    ] = "sqlite",
    postgres_url: Annotated[str, typer.Option(envvar="TELEMED_TEST_POSTGRES_URL")] = (
        "postgresql+asyncpg://postgres@127.0.0.1:5432/postgres"
    ),
    storage: Annotated[
        list[str] | None, typer.Option(help="BYTESxOBJECTS of the storage runs (repeatable)")
    ] = None,
    records: Annotated[
        list[str] | None, typer.Option(help="SEGMENTSxFRAMES per records batch (repeatable)")
    ] = None,
    record_seconds: Annotated[float, typer.Option(help="seconds per records batch shape")] = 3.0,
    profile_robots: Annotated[
        int, typer.Option(help="robots of an extra run profiled with py-spy (0: none)")
    ] = 4,
    profile_seconds: Annotated[float, typer.Option(help="seconds of the profiled run")] = 12.0,
    disk_spool_robots: Annotated[
        int, typer.Option(help="robots of an extra run with the spools on disk (0: none)")
    ] = 4,
    quiet_wait: Annotated[
        float,
        typer.Option(
            help="seconds to wait, before each ingest run, for other processes to "
            "leave this machine's cores (0: do not wait)"
        ),
    ] = 0.0,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "server.json",
) -> None:
    """Ingest of N synthetic robots (4 x 4 Mbit/s cameras) by a real file server until the
    must fails, CPU per stream, storage MB/s (local, S3) beside dd, index rows/s."""
    from benchmarks.server import run

    if ingest_database not in ("sqlite", "postgresql"):
        raise typer.BadParameter("--ingest-database is sqlite or postgresql")
    run(
        robots=robots or [1, 2, 4, 6, 8, 10],
        seconds=seconds,
        postgres_url=postgres_url,
        ingest_database=ingest_database,
        storage_plan=_pairs(storage or ["262144x32", "4194304x16", "16777216x4"], "--storage"),
        record_shapes=_pairs(records or ["1x16", "4x16", "16x16"], "--records"),
        record_seconds=record_seconds,
        profile_robots=profile_robots,
        profile_seconds=profile_seconds,
        disk_spool_robots=disk_spool_robots,
        quiet_wait_s=quiet_wait,
        out=out,
    )


@app.command("relay")
def relay(
    robots: Annotated[int, typer.Option(help="robots ingesting at once")] = 4,
    viewers: Annotated[
        list[int] | None,
        typer.Option(help="viewers per visit, one run each in order while the must holds"),
    ] = None,
    seconds: Annotated[float, typer.Option(help="seconds of capture per run")] = 20.0,
    quiet_wait: Annotated[
        float, typer.Option(help="seconds to wait for other processes to leave the cores")
    ] = 0.0,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "relay.json",
) -> None:
    """Live relay fan-out: V viewers per visit (each the four cameras over TLS WebSockets)
    while N robots ingest; frames at the viewers within 200 ms of capture, the recording."""
    from benchmarks.relay import run

    run(robots=robots, viewers=viewers or [2, 4, 8], seconds=seconds, quiet_wait_s=quiet_wait,
        out=out)  # fmt: skip


@app.command("viewer")
def viewer(
    receiver: Annotated[
        list[str] | None, typer.Option(help="browser (headless Chromium) and/or aiortc")
    ] = None,
    seconds: Annotated[float, typer.Option(help="seconds of capture per visit")] = 30.0,
    warmup: Annotated[float, typer.Option(help="seconds after the first frame left out")] = 2.0,
    profile: Annotated[str, typer.Option(help="telemed netem link profile")] = "wifi",
    clock: Annotated[
        list[str] | None, typer.Option(help="RTP timestamps: handover and/or capture")
    ] = None,
    keep: Annotated[Path | None, typer.Option(help="keep the runs' folders (logs) here")] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "viewer.json",
) -> None:
    """Live latency, robot capture to the frame decoded at the receiver (a counter drawn into
    the simulated cameras, read back), through the Wi-Fi link and the WebRTC bridge."""
    from benchmarks.viewer import RECEIVERS, run

    chosen = receiver or list(RECEIVERS)
    clocks = clock or ["handover", "capture"]
    bad = [r for r in chosen if r not in RECEIVERS] + [
        c for c in clocks if c not in ("capture", "handover")
    ]
    if bad:
        raise typer.BadParameter(f"unknown receiver or clock: {', '.join(bad)}")
    run(chosen, seconds, warmup, profile, out, keep, clocks)


@app.command("robot")
def robot(
    size: Annotated[
        list[str] | None, typer.Option(help="640x480, 720p, 1080p (repeatable; default all)")
    ] = None,
    seconds: Annotated[float, typer.Option(help="seconds of video rendered and run live")] = 15.0,
    throughput_seconds: Annotated[
        float, typer.Option(help="seconds of video of the unpaced x264 run")
    ] = 6.0,
    seed_sets: Annotated[
        int, typer.Option(help="sets of the unpaced seed-coder run (0: no run)")
    ] = 8,
    roi_fraction: Annotated[float, typer.Option(help="share of the picture in the ROI")] = 0.10,
    exact_fps: Annotated[
        float | None, typer.Option(help="exact-ROI pictures/s per camera (default: the robot's)")
    ] = None,
    preset: Annotated[str | None, typer.Option(help="x264 preset (default: the robot's)")] = None,
    quiet_wait: Annotated[
        float,
        typer.Option(help="seconds to wait, before each run, for other processes to leave"),
    ] = 0.0,
    keep: Annotated[Path | None, typer.Option(help="keep the rendered camera folders here")] = None,
    out: Annotated[Path, typer.Option(help="JSON results file")] = RESULTS / "robot.json",
) -> None:
    """The robot daemon's pipeline, four cameras from simulator-rendered files: frames/s,
    capture-to-sent/-received latency, exact-ROI rate, CPU per stage; the rendering apart."""
    from benchmarks.robot import SIZES, run

    sizes = size or list(SIZES)
    bad = [s for s in sizes if s not in SIZES]
    if bad:
        raise typer.BadParameter(f"unknown size: {', '.join(bad)} (640x480, 720p, 1080p)")
    if not 0.0 < roi_fraction <= 0.9:
        raise typer.BadParameter("--roi-fraction is a share of the picture, 0..0.9")
    run(
        sizes=sizes,
        seconds=seconds,
        throughput_seconds=throughput_seconds,
        seed_sets=seed_sets,
        roi_fraction=roi_fraction,
        exact_fps=exact_fps,
        preset=preset,
        quiet_wait_s=quiet_wait,
        keep=keep,
        clip=DATA / "video" / "Megamind.avi",
        out=out,
    )
