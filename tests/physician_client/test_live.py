"""The physician's live bridge: an aiortc peer connection in this process plays the browser
(it offers recvonly video); the bridge subscribes to a real relay on loopback, decodes the
composite units and answers; the pictures arrive over WebRTC with the source's content."""

from __future__ import annotations

import asyncio
import time
import uuid

import numpy as np
import pytest
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamTrack

from physician_client.client import PhysicianClient
from physician_client.live import LiveBridge, LiveRefused
from physician_client.session import Session
from shared.errors import InputError
from tests.file_server.live_server import LiveServer, code_pictures, live_server

__all__ = ["live_server"]

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


def _client(s: LiveServer, who: str) -> PhysicianClient:
    now = time.time()
    session = Session(
        hospital="test",
        server_url=s.url,
        admin_url="http://admin.test",
        username=who,
        ca_pem=None,
        access_token=s.token(who),
        access_expires_at=now + 600,
        refresh_token="unused",
        refresh_expires_at=now + 3600,
    )
    return PhysicianClient(session)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0**2 / mse)


async def _offer(pc: RTCPeerConnection) -> str:
    pc.addTransceiver("video", direction="recvonly")
    await pc.setLocalDescription(await pc.createOffer())
    return pc.localDescription.sdp


async def test_browser_gets_decoded_pictures(live_server: LiveServer) -> None:
    s = live_server
    coded = code_pictures(90, gop=15)
    client = _client(s, "doc1")
    bridge = LiveBridge(client)
    browser = RTCPeerConnection()
    tracks: asyncio.Queue[MediaStreamTrack] = asyncio.Queue()
    browser.on("track", tracks.put_nowait)
    feeding: asyncio.Task[None] | None = None
    try:
        sdp = await _offer(browser)
        answer, kind = await bridge.answer(str(s.visit_id), 1, sdp, "offer")
        assert kind == "answer" and "VP8" in answer and "H264" not in answer
        await browser.setRemoteDescription(RTCSessionDescription(answer, kind))
        track = await asyncio.wait_for(tracks.get(), 10)

        async def feed() -> None:
            for i in range(len(coded.units)):
                s.offer(i, coded.units[i], coded.keys[i])
                await asyncio.sleep(1 / 15)

        feeding = asyncio.create_task(feed())
        frames = []
        while len(frames) < 12:
            frame = await asyncio.wait_for(track.recv(), 20)
            frames.append(frame)
        pts = [f.pts for f in frames]
        assert pts == sorted(pts)
        for frame in frames[-4:]:
            y = frame.to_ndarray(format="yuv420p")[: frame.height]
            assert y.shape == coded.pictures[0][0].shape
            assert float(y.std()) > 20  # real content, not a blank or green frame
            best = max(_psnr(y, p[0]) for p in coded.pictures)
            assert best > 24, best  # it is one of the source pictures (after two codecs)
        (view,) = bridge.stats()
        assert view["stream"] == "camera-1" and view["decoded"] >= 12 and view["errors"] == 0
        feed_ = next(iter(bridge.views.values()))[0]
        assert feed_.samples and all(
            x.captured_at <= x.received_at <= x.decoded_at for x in feed_.samples
        )
    finally:
        if feeding is not None:
            feeding.cancel()
        await browser.close()
        await bridge.aclose()
        await client.aclose()
    assert not bridge.views
    await asyncio.sleep(0.1)
    assert s.relay.stats()["live_viewers"] == 0  # the bridge unsubscribed


async def test_refused_views_and_bad_offers(live_server: LiveServer) -> None:
    s = live_server
    other = _client(s, "doc2")
    doctor = _client(s, "doc1")
    bridges = [LiveBridge(other), LiveBridge(doctor)]
    browser = RTCPeerConnection()
    try:
        sdp = await _offer(browser)
        with pytest.raises(LiveRefused, match="no such visit among those you may see"):
            await bridges[0].answer(str(s.visit_id), 1, sdp, "offer")
        with pytest.raises(InputError):
            await bridges[1].answer(str(s.visit_id), 5, sdp, "offer")
        with pytest.raises(InputError):
            await bridges[1].answer("not-a-visit", 1, sdp, "offer")
        with pytest.raises(InputError):
            await bridges[1].answer(str(s.visit_id), 1, sdp, "answer")
        with pytest.raises(LiveRefused):
            await bridges[1].answer(str(uuid.uuid4()), 1, sdp, "offer")
        assert not bridges[0].views and not bridges[1].views
    finally:
        await browser.close()
        for b in bridges:
            await b.aclose()
        await other.aclose()
        await doctor.aclose()
