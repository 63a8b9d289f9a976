"""``telemed stream send|receive`` (one camera session of a synthetic stream) and
``telemed netem`` (the network emulator between two port pairs, or two ranges of them).

This is the composition root of :mod:`shared.net`: the synthetic test stream
(:mod:`shared.sim.stream`) enters here and nowhere else in the package."""

from __future__ import annotations

import asyncio
import contextlib
import json
import signal
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from shared.errors import InputError

stream_app = typer.Typer(help="Test RTP sessions (SRTP, FEC, NACK).", no_args_is_help=True)
netem_app = typer.Typer(help="Network emulator between two UDP port pairs.")


def parse_address(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) -> (host, port); RTCP uses PORT+1."""
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65535:
        raise InputError(
            f"{what} must be HOST:PORT with PORT 1-65534 (RTCP is PORT+1), got {text!r}"
        )
    return host, int(port)


def parse_port_range(text: str, what: str) -> tuple[str, int, int]:
    """``HOST:PORT`` (one pair: PORT, PORT+1) or ``HOST:FIRST-LAST`` (a range of pairs:
    FIRST even, LAST odd) -> (host, first port, number of pairs)."""
    host, sep, ports = text.rpartition(":")
    first, dash, last = ports.partition("-")
    if not dash:
        h, port = parse_address(text, what)
        return h, port, 1
    host = host.strip("[]")
    if not sep or not host or not first.isdigit() or not last.isdigit():
        raise InputError(f"{what} must be HOST:PORT or HOST:FIRST-LAST, got {text!r}")
    lo, hi = int(first), int(last)
    if not 0 < lo < hi <= 65535 or lo % 2 or hi % 2 == 0:
        raise InputError(
            f"{what} range must be FIRST-LAST of RTP/RTCP pairs (FIRST even, LAST odd, "
            f"1-65535), got {text!r}"
        )
    return host, lo, (hi - lo + 1) // 2


def read_key(path: Path) -> bytes:
    """The 32-byte device key file."""
    try:
        key = path.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read key file {path}: {exc.strerror}") from None
    if len(key) != 32:
        raise InputError(f"key file {path} holds {len(key)} bytes; a device key is 32 random bytes")
    return key


def _fec(value: str) -> str | float:
    if value in ("auto", "off"):
        return value
    try:
        ratio = float(value)
    except ValueError:
        ratio = -1.0
    if not 0.0 < ratio <= 1.0:
        raise InputError(f"--fec must be auto, off or a parity ratio in (0, 1], got {value!r}")
    return ratio


def _print(result: dict[str, Any]) -> None:
    json.dump(result, sys.stdout, sort_keys=True)
    sys.stdout.write("\n")


def _profile(srtp_profile: str) -> str:
    from shared.protocol.srtp import PROFILES

    if srtp_profile not in PROFILES:
        raise InputError(f"--srtp-profile must be one of {', '.join(PROFILES)}")
    return srtp_profile


@stream_app.command("send")
def send(
    to: Annotated[str, typer.Option(help="receiver HOST:PORT (RTP; RTCP on PORT+1)")],
    key_file: Annotated[Path, typer.Option(help="the 32-byte device key")],
    duration: Annotated[float, typer.Option(help="seconds of frames to send")],
    fec: Annotated[str, typer.Option(help="auto, off, or a fixed parity ratio")] = "auto",
    nack: Annotated[bool, typer.Option("--nack/--no-nack", help="answer NACKs")] = True,
    bitrate: Annotated[float, typer.Option(help="stream bit/s")] = 4e6,
    fps: Annotated[float, typer.Option(help="frames per second")] = 30.0,
    drain: Annotated[float, typer.Option(help="seconds to answer NACKs after the end")] = 1.0,
    srtp_profile: Annotated[str, typer.Option(help="SRTP profile")] = "aes-128-gcm",
    srtp: Annotated[bool, typer.Option("--srtp/--no-srtp", help="test-only: plain RTP")] = True,
) -> None:
    """Send one camera session; prints frames_sent, packets_sent, fec_packets, rtx_packets."""
    from shared.net.endpoints import StreamPlan, send_stream
    from shared.protocol.session import SenderConfig
    from shared.sim.stream import SyntheticStream

    address = parse_address(to, "--to")
    key = read_key(key_file)
    if not 0 < duration <= 86400 or not 0 < fps <= 240 or not 1e3 <= bitrate <= 1e9:
        raise InputError("--duration 0-86400 s, --fps 0-240 and --bitrate 1e3-1e9 bit/s")
    cfg = SenderConfig(fec=_fec(fec), nack=nack, srtp=srtp, profile=_profile(srtp_profile))
    plan = StreamPlan(duration, SyntheticStream(bitrate=bitrate, fps=fps), drain=max(0.0, drain))
    _print(asyncio.run(send_stream(address, key, plan, cfg)))


@stream_app.command("receive")
def receive(
    listen: Annotated[str, typer.Option(help="HOST:PORT to listen on (RTCP on PORT+1)")],
    key_file: Annotated[Path, typer.Option(help="the 32-byte device key")],
    duration: Annotated[float, typer.Option(help="seconds to listen at most (ends at BYE)")],
    deadline_ms: Annotated[float, typer.Option(help="frame completion deadline")] = 200.0,
    nack: Annotated[bool, typer.Option("--nack/--no-nack", help="send NACKs")] = True,
    srtp_profile: Annotated[str, typer.Option(help="SRTP profile")] = "aes-128-gcm",
    srtp: Annotated[bool, typer.Option("--srtp/--no-srtp", help="test-only: plain RTP")] = True,
) -> None:
    """Receive one camera session until BYE, ``--duration``, or SIGTERM / SIGINT; prints
    frames_complete, frames_late, frames_lost, packets_lost_before_repair,
    packets_lost_after_repair (and more)."""
    from shared.net.endpoints import receive_stream
    from shared.protocol.session import ReceiverConfig

    address = parse_address(listen, "--listen")
    key = read_key(key_file)
    if not 0 < duration <= 86400 or not 0 < deadline_ms <= 10_000:
        raise InputError("--duration must be 0-86400 s and --deadline-ms 0-10000")
    cfg = ReceiverConfig(
        deadline=deadline_ms / 1000, nack=nack, srtp=srtp, profile=_profile(srtp_profile)
    )

    async def run() -> dict[str, Any]:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        return await receive_stream(address, key, duration, cfg, stop=stop)

    try:
        result = asyncio.run(run())
    except OSError as exc:
        raise InputError(f"cannot listen on {listen}: {exc.strerror}") from None
    _print(result)


@netem_app.callback(invoke_without_command=True)
def netem(
    listen: Annotated[
        str,
        typer.Option(help="HOST:PORT the sender sends to (and PORT+1), or HOST:FIRST-LAST"),
    ],
    to: Annotated[
        str, typer.Option(help="HOST:PORT of the receiver (and PORT+1), or HOST:FIRST-LAST")
    ],
    duration: Annotated[float, typer.Option(help="seconds to run")],
    profile: Annotated[
        str, typer.Option(help="wifi, wimax, epon, lte, none, random-P, bursty-P-B")
    ] = "none",
    delay_ms: Annotated[float | None, typer.Option(help="override the one-way delay")] = None,
    rate_mbps: Annotated[float | None, typer.Option(help="override the bottleneck rate")] = None,
    handover_every: Annotated[
        float | None, typer.Option(help="override the mean seconds between handover gaps (0: none)")
    ] = None,
    handover_gap: Annotated[
        float | None, typer.Option(help="override the mean handover gap, seconds")
    ] = None,
    seed: Annotated[int | None, typer.Option(help="random seed")] = None,
) -> None:
    """Relay a session's two ports, or a range of session port pairs, through emulated
    links (both directions, every port its own; handover gaps on all at once); prints the
    per-link counts at the end (after ``--duration``, or at SIGTERM / SIGINT)."""
    from dataclasses import replace

    from shared.net.netem import Relay
    from shared.net.netem import profile as named

    if not 0 < duration <= 86400:
        raise InputError("--duration must be 0-86400 s")
    if (delay_ms is not None and not 0 <= delay_ms <= 10_000) or (
        rate_mbps is not None and not rate_mbps > 0
    ):
        raise InputError("--delay-ms must be 0-10000 and --rate-mbps positive")
    if (handover_every is not None and not 0 <= handover_every <= 86400) or (
        handover_gap is not None and not 0 < handover_gap <= 3600
    ):
        raise InputError("--handover-every must be 0-86400 s and --handover-gap 0-3600 s")
    try:
        link = named(profile)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    if delay_ms is not None:
        link = replace(link, delay=delay_ms / 1000)
    if rate_mbps is not None:
        link = replace(link, rate_bps=rate_mbps * 1e6)
    if handover_every is not None:
        link = replace(link, handover_every=handover_every)
    if handover_gap is not None:
        link = replace(link, handover_gap=handover_gap)
    if link.handover_every > 0 and link.handover_gap <= 0:
        raise InputError("handover gaps need --handover-gap (the profile has none)")
    a_host, a_port, pairs = parse_port_range(listen, "--listen")
    b_host, b_port, b_pairs = parse_port_range(to, "--to")
    if pairs != b_pairs:
        raise InputError(
            f"--listen relays {2 * pairs} ports and --to {2 * b_pairs}: give the same count"
        )
    a, b = (a_host, a_port), (b_host, b_port)

    async def run() -> dict[str, Any]:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        async with Relay(a, b, link, seed=seed, pairs=pairs) as relay:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(stop.wait(), duration)
            return relay.stats()

    try:
        _print(asyncio.run(run()))
    except OSError as exc:
        raise InputError(f"cannot listen on {listen}: {exc.strerror}") from None
