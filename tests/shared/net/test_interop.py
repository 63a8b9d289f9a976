"""External checks: tshark dissects a captured session as RTP with no malformed packets and
continuous sequence numbers; FFmpeg (through PyAV, an independent RTP/SRTP receiver reading
an SDP file) receives and decodes our RFC 6184 H.264 stream."""

from __future__ import annotations

import asyncio
import base64
import os
import queue
import shutil
import socket
import subprocess
import threading
import time
from collections import defaultdict
from pathlib import Path

import av
import numpy as np
import pytest

from shared.codec.x264 import X264Encoder
from shared.net.endpoints import StreamPlan, free_udp_ports, receive_stream, send_stream
from shared.protocol.session import ReceiverConfig, SenderConfig, SenderSession
from shared.protocol.srtp import SENDER, master_key
from shared.sim.stream import SyntheticStream
from tests.shared.net.ready import wait_bound, wait_bound_async

TSHARK = shutil.which("tshark")
needs_tshark = pytest.mark.skipif(
    TSHARK is None and not os.environ.get("CI"),
    reason="tshark not installed (apt-get install tshark)",
)


#: Seconds tshark may take to start capturing (it says so on stderr), and to write the
#: session's last packets to its file: limits on a wait that ends at the signal, not sleeps.
CAPTURE_START_S = 60.0
CAPTURE_DRAIN_S = 20.0


def _wait_capturing(
    capture: subprocess.Popen[str], pcap: Path, probe_port: int, timeout: float
) -> None:
    """Return once tshark captures: it has said ``Capturing on ...`` and a probe datagram to
    ``probe_port`` (in its filter) is in its file. The line alone comes a moment too early
    (the session's first few dozen packets were missing from the file). Fail clearly at
    ``timeout`` or when tshark exits first; its stderr is drained by a thread from then on."""
    lines: queue.Queue[str | None] = queue.Queue()
    said: list[str] = []

    def pump() -> None:
        assert capture.stderr is not None
        for line in capture.stderr:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    end = time.monotonic() + timeout
    while not any(line.startswith("Capturing on") for line in said):
        try:
            line = lines.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            raise AssertionError(
                f"tshark did not start capturing within {timeout} s: {''.join(said)[-1000:]}"
            ) from None
        if line is None:
            capture.wait(timeout=10)
            raise AssertionError(
                f"tshark exited ({capture.returncode}) before capturing: {''.join(said)[-1000:]}"
            )
        said.append(line)
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        while _count(pcap, probe_port) == 0:
            if capture.poll() is not None:
                raise AssertionError(f"tshark exited ({capture.returncode}): {''.join(said)}")
            if time.monotonic() > end:
                raise AssertionError(f"tshark captured no probe to {probe_port} in {timeout} s")
            probe.sendto(b"probe", ("127.0.0.1", probe_port))
            time.sleep(0.1)


def _count(pcap: Path, port: int) -> int:
    """UDP packets to ``port`` in the capture file so far (a file being written may end
    mid-packet: those before it count)."""
    assert TSHARK is not None
    if not pcap.exists():
        return 0
    out = subprocess.run(  # noqa: S603 (tshark, our arguments)
        [TSHARK, "-r", str(pcap), "-Y", f"udp.dstport=={port}", "-T", "fields", "-e",
         "frame.number"],
        capture_output=True, text=True, check=False, timeout=60,
    )  # fmt: skip
    return len(out.stdout.split())


def _wait_captured(pcap: Path, port: int, packets: int, timeout: float) -> None:
    """Wait until the capture file holds ``packets`` packets to ``port`` (dumpcap writes
    them a moment after they pass), at most ``timeout`` s; what is missing then, the test's
    count shows."""
    end = time.monotonic() + timeout
    while _count(pcap, port) < packets and time.monotonic() < end:
        time.sleep(0.2)


async def _session(port: int, srtp: bool) -> tuple[dict, dict]:
    key = os.urandom(32)
    plan = StreamPlan(3.0, SyntheticStream(bitrate=2e6), drain=0.3)
    rx_cfg, tx_cfg = ReceiverConfig(srtp=srtp), SenderConfig(srtp=srtp)
    receiver = asyncio.create_task(receive_stream(("127.0.0.1", port), key, 10.0, rx_cfg))
    await wait_bound_async(port, port + 1)
    sent = await send_stream(("127.0.0.1", port), key, plan, tx_cfg)
    return sent, await receiver


@needs_tshark
@pytest.mark.parametrize("srtp", [True, False], ids=["srtp", "plain"])
def test_tshark_dissects_the_session_cleanly(tmp_path: Path, srtp: bool) -> None:
    """RTP on PORT must dissect cleanly either way; RTCP on PORT+1 too when plain (SRTCP's
    encrypted body is, rightly, not RTCP to tshark)."""
    assert TSHARK is not None, "CI must install tshark"
    port = free_udp_ports(12)
    pcap = tmp_path / "session.pcapng"
    capture = subprocess.Popen(
        [
            TSHARK,
            "-q",
            "-i",
            "lo",
            "-f",
            f"udp port {port} or udp port {port + 1} or udp port {port + 2}",  # + 2: probes
            "-w",
            str(pcap),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        _wait_capturing(capture, pcap, port + 2, CAPTURE_START_S)
        sent, got = asyncio.run(_session(port, srtp))
        _wait_captured(pcap, port, sent["packets_sent"], CAPTURE_DRAIN_S)
    finally:
        capture.terminate()
        capture.wait(timeout=10)
    assert got["frames_complete"] == sent["frames_sent"] == 90

    def fields(*extra: str) -> list[str]:
        out = subprocess.run(
            [TSHARK, "-r", str(pcap), "-d", f"udp.port=={port},rtp", *extra],
            capture_output=True, text=True, check=True, timeout=60,
        )  # fmt: skip
        return [line for line in out.stdout.splitlines() if line.strip()]

    bad = "(_ws.malformed || _ws.expert.severity >= error)"
    assert fields("-Y", f"udp.port=={port} && {bad}") == []
    if not srtp:
        assert fields("-Y", f"udp.port=={port + 1} && {bad}") == []
        assert len(fields("-Y", f"rtcp.pt == 201 && udp.srcport=={port + 1}")) > 5  # our RRs
    rows = fields(
        "-Y",
        f"rtp && udp.dstport=={port}",
        "-T",
        "fields",
        "-e",
        "rtp.ssrc",
        "-e",
        "rtp.seq",
        "-e",
        "rtp.p_type",
    )
    assert len(rows) == sent["packets_sent"]
    by_ssrc: dict[str, list[int]] = defaultdict(list)
    for row in rows:
        ssrc, seq, _ = row.split("\t")
        by_ssrc[ssrc].append(int(seq))
    assert len(by_ssrc) == 2  # media and FEC (no loss here: no RTX)
    for seqs in by_ssrc.values():
        assert all((b - a) & 0xFFFF == 1 for a, b in zip(seqs, seqs[1:], strict=False))


def test_ffmpeg_receives_and_decodes_our_srtp_h264(tmp_path: Path) -> None:
    """FFmpeg's SRTP knows AES_CM_128_HMAC_SHA1_80 only: that profile here (GCM is our
    default); media SSRC only (a standard receiver ignores our FEC/RTX streams)."""
    port = free_udp_ports(12)
    key, salt = os.urandom(32), os.urandom(8)
    profile = "aes-cm-128-hmac-sha1-80"
    material = base64.b64encode(master_key(key, salt, 0, SENDER, profile)).decode()
    sdp = tmp_path / "camera.sdp"
    sdp.write_text(
        "v=0\r\no=- 0 0 IN IP4 127.0.0.1\r\ns=telemed camera\r\nc=IN IP4 127.0.0.1\r\nt=0 0\r\n"
        f"m=video {port} RTP/SAVP 102\r\na=rtpmap:102 H264/90000\r\n"
        "a=fmtp:102 packetization-mode=1\r\n"
        f"a=crypto:1 AES_CM_128_HMAC_SHA1_80 inline:{material}\r\n"
    )
    decoded: list[tuple[int, int]] = []
    errors: list[str] = []

    def receive() -> None:
        options = {"protocol_whitelist": "file,udp,rtp,crypto,srtp", "reorder_queue_size": "64"}
        try:
            with av.open(str(sdp), format="sdp", options=options) as container:
                for frame in container.decode(video=0):
                    decoded.append((frame.width, frame.height))
        except Exception as exc:  # reported below
            errors.append(repr(exc))

    threading.Thread(target=receive, daemon=True).start()
    wait_bound(port)  # FFmpeg's RTP socket: it receives from here on

    cfg = SenderConfig(
        payload_type=102, payload_format="h264", fec="off", nack=False, profile=profile
    )
    tx = SenderSession(key, cfg, time.time(), salt=salt)
    encoder = X264Encoder(320, 240, 30, bitrate=1e6, preset="ultrafast", gop=15)
    rtp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rtcp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rng = np.random.default_rng(0)
    image = rng.integers(0, 255, (240, 320, 3), np.uint8)
    rtcp.sendto(tx.report(time.time()), ("127.0.0.1", port + 1))
    for i in range(60):
        au, is_key = encoder.encode(np.roll(image, 3 * i, axis=1))
        for datagram in tx.send_frame(au, is_key, time.time()):
            rtp.sendto(datagram, ("127.0.0.1", port))
        time.sleep(1 / 30)
    deadline = time.time() + 5
    while len(decoded) < 59 and time.time() < deadline:
        time.sleep(0.1)
    rtp.close()
    rtcp.close()
    assert not errors
    assert len(decoded) >= 58 and set(decoded) == {(320, 240)}
