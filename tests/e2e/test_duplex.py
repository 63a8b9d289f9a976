"""The duplex end to end: admin service, file server and a simulated robot as processes
(``tests/e2e/hospital.py``), TLS on loopback. A test-side WebRTC peer plays the part of the
physician's browser: a synthetic camera (dark left half, bright right half, a bar moving
along the top) and a 1 kHz tone as its microphone, offered to the physician client's
:class:`~physician_client.duplex.DuplexBridge`, which re-encodes them (H.264, Opus) and sends
them through the file server to the robot. Afterwards the robot's recording decodes to
pictures of that pattern and to sound whose spectrum peaks at the tone. A physician outside
the care team is refused (and audited), so is a second call beside the first, and so is a
call to a visit that is no longer live.
"""

from __future__ import annotations

import asyncio
import fractions
import re
import time
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import AudioStreamTrack, VideoStreamTrack

from physician_client.client import PhysicianClient, sign_in
from physician_client.duplex import DuplexBridge, DuplexRefused, DuplexUnavailable, Uplink
from tests.e2e.hospital import DOCTOR_PW, Hospital, media_audit

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"])]

OTHER_PW = "e2e-other-physician-passphrase-1"
VISIT_RE = re.compile(r"visit opened ([0-9a-f-]{36})")
TONE_HZ = 1000.0
#: Pictures the bridge should have coded before the physician hangs up.
PICTURES = 40


class Pattern(VideoStreamTrack):
    """640x360: luma 40 on the left half, 200 on the right, a bar (120) moving along the
    top 40 rows, 8 px a frame."""

    def __init__(self) -> None:
        super().__init__()
        self.count = 0

    async def recv(self) -> av.VideoFrame:
        pts, time_base = await self.next_timestamp()
        y = np.full((360, 640), 40, np.uint8)
        y[:, 320:] = 200
        x = (self.count * 8) % 600
        y[:40, x : x + 40] = 120
        self.count += 1
        yuv = np.concatenate([y.ravel(), np.full(2 * 180 * 320, 128, np.uint8)])
        frame = av.VideoFrame.from_ndarray(yuv.reshape(540, 640), format="yuv420p")
        frame.pts, frame.time_base = pts, time_base
        return frame


class Tone(AudioStreamTrack):
    """A 1 kHz sine at 48 kHz mono, in real time (20 ms frames)."""

    async def recv(self) -> av.AudioFrame:
        rate, samples = 48_000, 960
        if hasattr(self, "_timestamp"):
            self._timestamp += samples
            wait = self._start + self._timestamp / rate - time.time()
            await asyncio.sleep(wait)
        else:
            self._start = time.time()
            self._timestamp = 0
        t = (self._timestamp + np.arange(samples)) / rate
        pcm = (0.3 * 32767 * np.sin(2 * np.pi * TONE_HZ * t)).astype(np.int16)
        frame = av.AudioFrame.from_ndarray(pcm.reshape(1, -1), format="s16", layout="mono")
        frame.pts, frame.sample_rate = self._timestamp, rate
        frame.time_base = fractions.Fraction(1, rate)
        return frame


async def _visit_id(h: Hospital, limit: float = 120) -> str:
    end = time.monotonic() + limit
    while time.monotonic() < end:
        found = VISIT_RE.search(h.log("robot-0"))
        if found:
            return found.group(1)
        if h.procs["robot-0"].poll() is not None:
            raise AssertionError(f"robot exited: {h.log('robot-0')[-1500:]}")
        await asyncio.sleep(0.1)
    raise AssertionError("the robot never opened its visit")


async def _offer() -> tuple[RTCPeerConnection, str]:
    peer = RTCPeerConnection()
    peer.addTransceiver(Pattern(), direction="sendonly")
    peer.addTransceiver(Tone(), direction="sendonly")
    await peer.setLocalDescription(await peer.createOffer())
    return peer, peer.localDescription.sdp


async def _scenario(h: Hospital) -> dict[str, Any]:
    ca = h.ca.read_text()
    doctor = PhysicianClient(await sign_in(h.server_url, "dr.e2e", DOCTOR_PW, ca_pem=ca))
    other = PhysicianClient(await sign_in(h.server_url, "dr.other", OTHER_PW, ca_pem=ca))
    visit = await _visit_id(h)
    out: dict[str, Any] = {"visit": visit}
    outsider = DuplexBridge(other)
    peer, sdp = await _offer()
    with pytest.raises(DuplexRefused) as refused:
        await outsider.answer(visit, sdp, "offer")
    out["refused"] = refused.value.detail
    await peer.close()
    await outsider.aclose()
    bridge = DuplexBridge(doctor)
    peer, sdp = await _offer()
    try:
        answer, kind = await bridge.answer(visit, sdp, "offer")
        await peer.setRemoteDescription(RTCSessionDescription(answer, kind))
        with pytest.raises(DuplexRefused) as busy:  # one call per bedside
            await Uplink(doctor, visit).open()
        out["busy"] = busy.value.detail
        call = bridge.calls[visit]
        for _ in range(900):  # until enough pictures were coded (a bounded wait, not timed)
            if call.video.index >= PICTURES or call.uplink.ended is not None:
                break
            await asyncio.sleep(0.1)
        out["sent"] = call.stats()
    finally:
        await bridge.aclose()
        await peer.close()
    out["result"] = await asyncio.to_thread(h.robot_result, 0)
    peer, sdp = await _offer()
    with pytest.raises(DuplexUnavailable) as ended:  # the visit is over
        await DuplexBridge(doctor).answer(visit, sdp, "offer")
    out["not_live"] = ended.value.detail
    await peer.close()
    await doctor.aclose()
    await other.aclose()
    return out


def _bar_x(y: np.ndarray) -> int:
    row = y[5:35].mean(axis=0)
    return int(np.argmax(np.abs(row - np.where(np.arange(640) < 320, 40, 200))))


def test_the_physician_is_seen_and_heard_at_the_bedside(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=1)
        other_id = h.js("admin", "user", "add", "dr.other", "--role", "physician", "--name",
                        "Dr Other", "--workdir", str(h.workdir),
                        env={"TELEMED_NEW_PASSWORD": OTHER_PW})["id"]  # fmt: skip
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=20)
        out = asyncio.run(_scenario(h))
    finally:
        h.stop()
    visit = out["visit"]
    assert out["result"]["complete"] and out["result"]["visit"] == visit, out["result"]
    assert out["refused"].endswith("no such visit among those you may see"), out["refused"]
    assert "another physician" in out["busy"], out["busy"]
    assert "not-live" in out["not_live"], out["not_live"]
    sent = out["sent"]
    assert sent["pictures"] >= PICTURES and sent["audio_packets"] > 50, sent
    robot_log = h.log("robot-0")
    assert f"duplex call of visit {visit} ended" in robot_log, robot_log[-2000:]
    files = sorted((tmp_path / "robot-0" / "duplex").glob("*.mkv"))
    assert [f.name for f in files] == [f"{visit}-1.mkv"]
    assert files[0].stat().st_mode & 0o777 == 0o600  # PHI: the robot's own
    with av.open(str(files[0])) as f:
        pictures = [fr.to_ndarray(format="gray") for fr in f.decode(video=0)]
    with av.open(str(files[0])) as f:
        pcm = np.concatenate([fr.to_ndarray().reshape(-1) for fr in f.decode(audio=0)])
    # the pictures: most of those coded arrived (nothing is dropped on loopback), each the
    # pattern (not blank), the bar moving from picture to picture
    assert len(pictures) >= 0.8 * sent["video"], (len(pictures), sent)
    assert pictures[0].shape == (360, 640)
    for y in pictures[len(pictures) // 2 :]:
        body = y[60:].astype(np.float64)
        assert body[:, 20:300].mean() < 70 and body[:, 340:620].mean() > 170
        assert body.std() > 50
    assert len({_bar_x(y) for y in pictures}) >= 10
    # the sound: the tone, as long as what was sent
    assert len(pcm) >= 0.8 * sent["audio"] * 960, (len(pcm), sent)
    spectrum = np.abs(np.fft.rfft(pcm.astype(np.float64)))
    peak = float(np.argmax(spectrum[1:]) + 1) * 48_000 / len(pcm)
    assert abs(peak - TONE_HZ) < 10, peak
    print(f"duplex: {len(pictures)} pictures recorded of {sent['video']} sent, "
          f"{len(pcm) / 48_000:.1f} s of sound (peak {peak:.0f} Hz); bridge {sent}")  # fmt: skip
    assert float(np.sqrt(np.mean(pcm.astype(np.float64) ** 2))) > 1000
    entries = asyncio.run(media_audit(db_url, visit))
    calls = [(str(e.actor_id), e.outcome) for e in entries
             if (e.detail or {}).get("channel") == "duplex"]  # fmt: skip
    assert calls.count((h.ids["doctor"], "success")) == 1, calls
    assert calls.count((other_id, "denied")) == 1, calls
    for name in ("server", "robot-0"):
        assert "MRN-E2E-1" not in h.log(name) and "Doe" not in h.log(name)
