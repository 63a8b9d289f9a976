"""Rate adaptation wired through the daemon: a camera's session reports 20 % loss, its
controller lowers the target, the daemon hands it to the encoder, the lossy units shrink,
and the exact ROI's bytes stay what they were."""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import uuid
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from robot_client.agenda import AdminLink
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.daemon import VisitRun
from robot_client.pipeline import CameraEncoder, centred_ellipse
from robot_client.sources import Picture
from robot_client.spool import Spool
from shared.codec.layers import X264Layer
from shared.protocol.session import ReceiverConfig, ReceiverSession
from shared.security.tls import ensure_local_tls

W, H, FPS = 320, 240, 30.0
KEY = bytes(range(32))


class _Files:
    """A stand-in file source: four 320x240 cameras at 30 frames/s (never read here)."""

    fps, width, height, cameras = FPS, W, H, 4
    rig: dict[str, Any] = {}


def _bank() -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """30 pictures of noise (costly at any QP), shown in a loop: picture i is bank[i % 30],
    so an exact picture later in the test has the same pixels as one earlier."""
    rng = np.random.default_rng(5)
    out = []
    for _ in range(30):
        y = rng.integers(16, 235, (H, W), dtype=np.uint8)
        c = rng.integers(100, 156, (H // 2, W // 2), dtype=np.uint8)
        out.append((y, c, c.copy()))
    return out


async def _visit(tmp_path: Path, **settings: Any) -> tuple[VisitRun, Spool, AdminLink]:
    ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
    creds = Credentials(
        uuid.uuid4(), "r", "s", KEY, ca, "https://127.0.0.1:9", "https://127.0.0.1:9"
    )
    config = RobotSettings(workdir=tmp_path, audio="off", sensors="off",
                           x264_preset="ultrafast", **settings)  # fmt: skip
    admin = AdminLink(creds, creds.admin_url)
    spool = Spool(tmp_path / "spool", KEY)
    booking = {"id": str(uuid.uuid4()), "starts_at": "2027-03-01T09:00:00+00:00"}
    run = VisitRun(config, creds, admin, spool, _Files(), booking, creds.server_url)  # type: ignore[arg-type]
    return run, spool, admin


async def _close(run: VisitRun, spool: Spool, admin: AdminLink) -> None:
    await run._close_senders(drain=0.0)
    await run.http.aclose()
    await admin.aclose()
    for pool in (run.pool, run.analysis, run.measurer, run.spool_writer):
        pool.shutdown(wait=True)
    spool.close()


class _Link:
    """The control channel's open_stream answer, pointing at a socket of ours."""

    def __init__(self, port: int) -> None:
        self.port = port

    async def request(self, _kind: Any, **_fields: Any) -> Any:
        return SimpleNamespace(host="127.0.0.1", port=self.port, salt=os.urandom(8).hex())


def test_off_setting_keeps_constant_qp(tmp_path: Path) -> None:
    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, rate_adaptation=False)
        try:
            run._make_encoders()
            assert run.rates == {}
            assert all(e.lossy_bitrate is None for e in run.encoders.values())
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_seed_coder_gets_no_controller(tmp_path: Path) -> None:
    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, lossy_codec="seed")
        try:
            run._make_encoders()
            assert run.rates == {}
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_rate_bounds_checked() -> None:
    with pytest.raises(ValueError, match="rate_min_bps"):
        RobotSettings(rate_min_bps=2e6, rate_max_bps=1e6)


def test_twenty_percent_loss_lowers_the_lossy_rate(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="robot_client.daemon")

    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, rate_max_bps=2e6, rate_min_bps=100e3)
        sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sink.bind(("127.0.0.1", 0))
        try:
            run._make_encoders()
            assert set(run.rates) == {"camera-1", "camera-2", "camera-3", "camera-4"}
            enc = run.encoders["camera-1"]
            assert isinstance(enc, CameraEncoder)
            assert enc.lossy_bitrate == 2e6
            await run._open_stream(_Link(sink.getsockname()[1]), "camera-1", enc)  # type: ignore[arg-type]
            sender = run.senders["camera-1"]
            ctl = run.rates["camera-1"]
            assert sender.session.rate is ctl  # the daemon gave the session the controller
            await _drive(run, enc, sender.session, ctl)
        finally:
            sink.close()
            await _close(run, spool, admin)

    asyncio.run(main())
    changes = [r.getMessage() for r in caplog.records if "lossy layer" in r.getMessage()]
    assert changes and all(m.startswith("camera-1: lossy layer ") for m in changes)
    assert "decrease-loss" in changes[0] and " -> " in changes[0]


async def _drive(run: VisitRun, enc: CameraEncoder, tx: Any, ctl: Any) -> None:
    """8 s of camera 1 in virtual time: its units through the live session, every fifth
    datagram lost on the way to a receiver session whose RTCP comes back."""
    bank = _bank()
    roi = centred_ellipse(W, H, 0.10)
    rx = ReceiverSession(KEY, ReceiverConfig(), 0.0, salt=tx.salt)
    t0 = 1_800_000_000.0
    lossy: list[int] = []
    caps: list[float] = []  # the cap in force at each picture
    exact: dict[int, list[int]] = {}
    count = 0
    for i in range(int(8 * FPS)):
        now = t0 + i / FPS
        run._adapt_rates()  # what the capture loop does before each set
        before_lossy, before_exact = enc.stats.lossy_bytes, enc.stats.lossless_bytes
        n_exact = enc.stats.exact_pictures
        units = enc.encode(Picture(bank[i % 30], now, 1, i, False), roi)
        lossy.append(enc.stats.lossy_bytes - before_lossy)
        assert enc.lossy_layer.bitrate is not None
        caps.append(enc.lossy_layer.bitrate)
        if enc.stats.exact_pictures > n_exact:
            exact.setdefault(i % 30, []).append(enc.stats.lossless_bytes - before_exact)
        for u in units:
            for d in tx.send_frame(u.data, u.key, now, frame=u.index, capture_time=now):
                count += 1
                if count % 5 != 3:  # 20 % lost
                    rx.on_rtp(d, ("robot", 1), now + 0.02)
        if i % 15 == 0:  # a sender report every 0.5 s
            rx.on_rtcp(tx.report(now), ("robot", 2), now + 0.02)
        for fb in rx.poll(now + 0.021):
            tx.on_rtcp(fb, now + 0.04)
    first, last = np.mean(lossy[5:30]), np.mean(lossy[-30:])
    assert ctl.decreases >= 5 and ctl.increases == 0
    assert enc.lossy_bitrate is not None and enc.lossy_bitrate < 0.5 * 2e6
    assert enc.lossy_layer.restarts >= 3
    # the coded lossy pictures follow: the last second well under the first
    assert last < 0.6 * first, (first, last)
    # within x264's VBV bound: a second's bits at most the cap's second plus its buffer
    layer = enc.lossy_layer
    assert isinstance(layer, X264Layer)
    vbv_s = layer.vbv_s
    assert last * 8 * FPS <= max(caps[-30:]) * (1 + vbv_s), (last, max(caps[-30:]))
    # the exact ROI is untouched: the same pixels, the same lossless bytes, before and after
    repeated = [sizes for sizes in exact.values() if len(sizes) > 1]
    assert repeated and all(len(set(sizes)) == 1 for sizes in repeated)


def test_key_requests_limited_per_camera() -> None:
    from robot_client.daemon import KeyRequests

    forced: list[str] = []

    class _Enc:
        def __init__(self, name: str) -> None:
            self.name = name

        def request_key(self) -> None:
            forced.append(self.name)

    clock = [100.0]
    keys = KeyRequests({s: _Enc(s) for s in ("camera-1", "camera-2")}, 0.5, lambda: clock[0])
    keys.request("camera-1")  # the first: at once
    clock[0] = 100.1
    keys.request("camera-1")  # within 0.5 s: waits
    keys.request("camera-1")  # still the one waiting
    keys.request("camera-2")  # another camera: at once
    assert forced == ["camera-1", "camera-2"]
    clock[0] = 100.4
    keys.due()
    assert forced == ["camera-1", "camera-2"]  # 0.4 s after camera 1's: not yet
    clock[0] = 100.5
    keys.due()
    assert forced == ["camera-1", "camera-2", "camera-1"]
    keys.due()  # served once
    assert len(forced) == 3 and keys.forced == 3 and keys.deferred == 1
