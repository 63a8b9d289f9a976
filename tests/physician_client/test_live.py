"""The physician's live bridge: an aiortc peer connection in this process plays the browser
(it offers recvonly video); the bridge subscribes to a real relay on loopback, decodes the
composite units and answers; the pictures arrive over WebRTC with the source's content."""

from __future__ import annotations

import asyncio
import time
import uuid
from fractions import Fraction

import numpy as np
import pytest
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamError, MediaStreamTrack

from physician_client.client import PhysicianClient
from physician_client.live import LiveBridge, LiveRefused, RelayAudioTrack
from physician_client.session import Session
from shared.codec.composite import CompositeEncoder
from shared.errors import InputError
from shared.protocol import live
from tests.file_server.live_server import Coded, H, LiveServer, W, code_pictures, live_server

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


def _camera_pictures(cam: int, n: int) -> Coded:
    """Camera ``cam``'s own moving pictures (a dark band where no other camera has one),
    coded as :func:`code_pictures` codes them: one key unit first."""
    yy, xx = np.mgrid[0:H, 0:W]
    enc = CompositeEncoder(W, H, codec="x264", qp=30, gop=n, bframes=0)
    mask = ((yy - H / 2) ** 2 / (H / 4) ** 2 + (xx - W / 2) ** 2 / (W / 5) ** 2) <= 1.0
    pictures, units = [], []
    for k in range(n):
        y = ((xx * 2 + yy * 3 + 5 * k) % 200 + 30).astype(np.uint8)
        y[:, cam * 22 : cam * 22 + 14] = 16
        u = np.full((H // 2, W // 2), 90 + 20 * cam, np.uint8)
        v = np.full((H // 2, W // 2), 150, np.uint8)
        pictures.append([y, u, v])
        units += enc.encode([y, u, v], mask if k == 0 else None)
    units += enc.flush()
    return Coded(pictures, [u.data for u in units], [u.key for u in units])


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


async def test_one_connection_carries_four_cameras_and_the_audio(live_server: LiveServer) -> None:
    """The visit's offer (four recvonly video sections, one audio): each camera arrives on
    the mid the answer names, with its own stream's pictures, and the robot's Opus units
    reach the browser's audio track as sound (passed through, decoded there)."""
    from robot_client.audio import CHUNK, AudioChunk, OpusEncoder, synthetic_voice

    s = live_server
    per_camera = 30
    coded = [_camera_pictures(cam, per_camera) for cam in range(4)]
    voice = synthetic_voice(3.0)
    encoder = OpusEncoder()
    opus = []
    for k in range(len(voice) // CHUNK):
        chunk = AudioChunk(voice[k * CHUNK : (k + 1) * CHUNK], k, time.time() + k * 0.02)
        opus += [u.data for u in encoder.encode(chunk)]
    client = _client(s, "doc1")
    bridge = LiveBridge(client)
    browser = RTCPeerConnection()
    tracks: dict[str, MediaStreamTrack] = {}
    arrived = asyncio.Event()

    @browser.on("track")
    def _track(track: MediaStreamTrack) -> None:
        for t in browser.getTransceivers():
            if t.receiver.track is track and t.mid is not None:
                tracks[t.mid] = track
        if len(tracks) == 5:
            arrived.set()

    feeding: asyncio.Task[None] | None = None
    try:
        for _ in range(4):
            browser.addTransceiver("video", direction="recvonly")
        browser.addTransceiver("audio", direction="recvonly")
        await browser.setLocalDescription(await browser.createOffer())
        got = await bridge.answer_visit(str(s.visit_id), browser.localDescription.sdp, "offer")
        assert got.type == "answer" and "opus" in got.sdp.lower()
        assert sorted(got.streams.values()) == ["audio", "camera-1", "camera-2", "camera-3",
                                                "camera-4"]  # fmt: skip
        assert len(got.streams) == 5
        await browser.setRemoteDescription(RTCSessionDescription(got.sdp, got.type))
        await asyncio.wait_for(arrived.wait(), 10)
        assert s.relay.stats()["live_viewers"] == 5  # one subscription per stream

        async def feed() -> None:
            for step in range(3 * per_camera + 60):
                if step < len(opus):
                    s.offer(step, opus[step], True, stream="audio")
                if step % 3 == 0 and step // 3 < per_camera:
                    i = step // 3
                    for cam in range(4):
                        s.offer(
                            i, coded[cam].units[i], coded[cam].keys[i], stream=f"camera-{cam + 1}"
                        )
                await asyncio.sleep(0.02)

        feeding = asyncio.create_task(feed())
        for mid, stream in got.streams.items():
            track = tracks[mid]
            if stream == "audio":
                assert track.kind == "audio"
                pcm = []
                while len(pcm) < 40:  # 0.8 s of sound
                    frame = await asyncio.wait_for(track.recv(), 20)
                    pcm.append(frame.to_ndarray().reshape(-1).astype(np.float64))
                sound = np.concatenate(pcm[10:])
                assert float(np.sqrt(np.mean(sound**2))) > 300, "the voice arrived silent"
                continue
            assert track.kind == "video"
            cam = int(stream.split("-")[1]) - 1
            for _ in range(4):
                frame = await asyncio.wait_for(track.recv(), 20)
            y = frame.to_ndarray(format="yuv420p")[: frame.height]
            psnr = [max(_psnr(y, p[0]) for p in c.pictures) for c in coded]
            assert int(np.argmax(psnr)) == cam, (stream, psnr)  # its own camera's pictures
            assert psnr[cam] > 24, (stream, psnr)
        streams = {v["stream"] for v in bridge.stats()}
        assert streams == {"camera-1", "camera-2", "camera-3", "camera-4", "audio"}
        (audio,) = [v for v in bridge.stats() if v["stream"] == "audio"]
        assert audio["units"] > 0 and audio["ended"] is None
    finally:
        if feeding is not None:
            feeding.cancel()
        await browser.close()
        await bridge.aclose()
        await client.aclose()
    assert not bridge.visits
    await asyncio.sleep(0.1)
    assert s.relay.stats()["live_viewers"] == 0


async def test_visit_offer_with_fewer_sections(live_server: LiveServer) -> None:
    """An offer of one video section and no audio gets camera-1 only; the other streams are
    not subscribed. An offer without video is refused."""
    s = live_server
    client = _client(s, "doc1")
    bridge = LiveBridge(client)
    browser = RTCPeerConnection()
    audio_only = RTCPeerConnection()
    try:
        sdp = await _offer(browser)
        got = await bridge.answer_visit(str(s.visit_id), sdp, "offer")
        assert list(got.streams.values()) == ["camera-1"]
        assert [v["stream"] for v in bridge.stats()] == ["camera-1"]
        await asyncio.sleep(0.1)
        assert s.relay.stats()["live_viewers"] == 1
        audio_only.addTransceiver("audio", direction="recvonly")
        await audio_only.setLocalDescription(await audio_only.createOffer())
        with pytest.raises(InputError, match="no video section"):
            await bridge.answer_visit(str(s.visit_id), audio_only.localDescription.sdp, "offer")
        with pytest.raises(InputError):
            await bridge.answer_visit(str(s.visit_id), sdp, "answer")
        assert len(bridge.visits) == 1
    finally:
        await browser.close()
        await audio_only.close()
        await bridge.aclose()
        await client.aclose()


async def test_audio_track_passes_opus_units_through(backend: str) -> None:
    """The audio track hands aiortc the units' bytes unchanged, stamped at 48 kHz from their
    indices (a unit the relay dropped leaves its 20 ms gap); an ended feed ends the track."""
    units = [live.LiveUnit(i, True, 0.0, 0.0, None, bytes([0xF8, i])) for i in (7, 8, 10)]

    class Feed:
        async def unit_next(self) -> live.LiveUnit:
            if not units:
                raise MediaStreamError
            return units.pop(0)

    track = RelayAudioTrack(Feed())  # type: ignore[arg-type]
    got = [await track.recv() for _ in range(3)]
    assert [bytes(p) for p in got] == [bytes([0xF8, i]) for i in (7, 8, 10)]
    assert [p.pts for p in got] == [0, 960, 2880]
    assert all(p.time_base == Fraction(1, 48_000) for p in got)
    with pytest.raises(MediaStreamError):
        await track.recv()
    track.stop()
    with pytest.raises(MediaStreamError):
        await track.recv()
