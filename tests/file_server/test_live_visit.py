"""The live relay during a real visit: admin service, file server and a simulated robot as
processes (``tests/e2e/hospital.py``), TLS on loopback, the robot's media through `telemed
netem` on the Wi-Fi profile. A physician of the care team watches camera-1 as it is captured
(the units byte for byte what the manifest lists afterwards, not held back by a viewer that
stopped reading) and through the physician client's WebRTC bridge (decoded pictures); a second
viewer stops reading; a physician outside the care team is refused and audited; the
recording is whole; the physician is told when the visit is stored completely.
"""

from __future__ import annotations

import asyncio
import hashlib
import re
import socket
import ssl
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamTrack
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from physician_client.client import PhysicianClient, sign_in
from physician_client.live import LiveBridge
from shared.protocol import live
from tests.e2e.hospital import DOCTOR_PW, Hospital, frames, free_udp_range, media_audit

pytestmark = [pytest.mark.slow, pytest.mark.parametrize("backend", ["sqlite"])]

OTHER_PW = "e2e-other-physician-passphrase-1"
PORTS_PER_VISIT = 10  # five RTP/RTCP pairs: four cameras and the audio
RECENT = 8  # the units handed to the encoder last that the browser's last picture may be
VISIT_RE = re.compile(r"visit opened ([0-9a-f-]{36})")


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


def _y4m_luma(data: bytes) -> np.ndarray:
    head, _, rest = data.partition(b"\n")
    fields = {t[:1]: t[1:] for t in head.split()[1:]}
    w, h = int(fields[b"W"]), int(fields[b"H"])
    body = rest.partition(b"\n")[2]
    return np.frombuffer(body, np.uint8, w * h).reshape(h, w)


def _url(h: Hospital, visit: str, stream: str = "camera-1") -> str:
    return h.server_url.replace("https://", "wss://") + f"/visits/{visit}/live/{stream}"


async def _subscribe(
    h: Hospital, token: str, visit: str, tls: ssl.SSLContext, **kw: Any
) -> ClientConnection:
    ws = await connect(_url(h, visit), ssl=tls, additional_headers={
        "Authorization": f"Bearer {token}"}, open_timeout=20, **kw)  # fmt: skip
    hello = live.parse_text(str(await asyncio.wait_for(ws.recv(), 20)))
    assert hello["type"] == "hello", hello
    return ws


async def _watch(ws: ClientConnection) -> tuple[list[live.LiveUnit], list[dict[str, Any]], int]:
    """Every unit and text message until the server closes; the close code. Each unit's
    ``relayed_at`` is replaced by when it arrived here (same machine, same clock)."""
    units, texts = [], []
    try:
        async for message in ws:
            if isinstance(message, bytes):
                units.append(replace(live.parse_unit(message), relayed_at=time.time()))
            else:
                texts.append(live.parse_text(message))
    except ConnectionClosed:
        pass
    assert ws.close_code is not None
    return units, texts, ws.close_code


async def _browser_frames(bridge: LiveBridge, visit: str, want: int) -> tuple[list[Any], list[int]]:
    """The browser's first ``want`` pictures, and the units the bridge had handed to its VP8
    encoder when the last came in (their indices, oldest first)."""
    browser = RTCPeerConnection()
    tracks: asyncio.Queue[MediaStreamTrack] = asyncio.Queue()
    browser.on("track", tracks.put_nowait)
    try:
        browser.addTransceiver("video", direction="recvonly")
        await browser.setLocalDescription(await browser.createOffer())
        sdp, kind = await bridge.answer(visit, 1, browser.localDescription.sdp, "offer")
        await browser.setRemoteDescription(RTCSessionDescription(sdp, kind))
        track = await asyncio.wait_for(tracks.get(), 20)
        got = []
        while len(got) < want:
            got.append(await asyncio.wait_for(track.recv(), 20))
        handed = bridge.views[next(iter(bridge.views))][1].handed
        return got, list(dict.fromkeys(index for index, _ in handed))
    finally:
        await browser.close()


async def _stored_notice(client: PhysicianClient, visit: str) -> dict[str, Any]:
    """Store and forward: asked while the visit is live (not there yet), then long-polled
    with the cursor until the server says the visit is stored completely."""
    first = await client.stored_visits()
    assert visit not in [v["visit"] for v in first["visits"]], first
    cursor = first["cursor"]
    for _ in range(30):
        page = await client.stored_visits(cursor, wait=20)
        for notice in page["visits"]:
            if notice["visit"] == visit:
                return dict(notice)
        cursor = page["cursor"]
    raise AssertionError("no notice that the visit was stored")


async def _scenario(h: Hospital) -> dict[str, Any]:
    ca = h.ca.read_text()
    tls = ssl.create_default_context(cadata=ca)
    doctor = await sign_in(h.server_url, "dr.e2e", DOCTOR_PW, ca_pem=ca)
    other = await sign_in(h.server_url, "dr.other", OTHER_PW, ca_pem=ca)
    visit = await _visit_id(h)
    fast = await _subscribe(h, doctor.access_token, visit, tls)
    watching = asyncio.create_task(_watch(fast))
    sock = socket.socket()  # a viewer that stops reading: tiny receive buffer
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", h.server_port))
    sock.setblocking(False)
    stalled = await _subscribe(h, doctor.access_token, visit, tls, sock=sock,
                               server_hostname="127.0.0.1", max_queue=1)  # fmt: skip
    refused = await connect(_url(h, visit), ssl=tls, additional_headers={
        "Authorization": f"Bearer {other.access_token}"})  # fmt: skip
    with pytest.raises(ConnectionClosed) as info:
        await asyncio.wait_for(refused.recv(), 20)
    assert info.value.rcvd is not None
    refusal = (info.value.rcvd.code, info.value.rcvd.reason)
    await refused.close()
    client = PhysicianClient(doctor)
    bridge = LiveBridge(client)
    noticed = asyncio.create_task(_stored_notice(client, visit))
    try:
        try:
            pictures, handed = await _browser_frames(bridge, visit, want=10)
            view = bridge.stats()[0]
        finally:
            await bridge.aclose()
        result = await asyncio.to_thread(h.robot_result, 0)
        notice = await asyncio.wait_for(noticed, 120)
        async with PhysicianClient(other) as outsider:
            others = (await outsider.stored_visits())["visits"]
        units, texts, code = await asyncio.wait_for(watching, 60)
        stalled.transport.abort()
        await asyncio.wait_for(stalled.wait_closed(), 10)
        # the browser's last picture is one of the last units handed to the encoder before it
        # came in: which one depends on the encoder's and the path's delay (on a loaded CI
        # machine the last unit handed when the bridge was closed, later, was not it: 8 dB)
        stored = [await client.frame(visit, "camera-1", i, "y4m") for i in handed[-RECENT:]]
    finally:
        await client.aclose()
    return {"visit": visit, "result": result, "units": units, "texts": texts, "code": code,
            "notice": notice, "others": others,
            "refusal": refusal, "pictures": pictures, "view": view,
            "stored_y": [_y4m_luma(s.data) for s in stored]}  # fmt: skip


def test_live_views_of_a_running_visit(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    announce = free_udp_range(40)  # the robot's media reach the server through the Wi-Fi link
    link: subprocess.Popen[bytes] | None = None
    try:
        h.setup(robots=1)
        other_id = h.js("admin", "user", "add", "dr.other", "--role", "physician", "--name",
                        "Dr Other", "--workdir", str(h.workdir),
                        env={"TELEMED_NEW_PASSWORD": OTHER_PW})["id"]  # fmt: skip
        h.start_admin()
        h.start_server("--media-announce", f"127.0.0.1:{announce}-{announce + 39}")
        link = subprocess.Popen(  # noqa: S603
            [sys.executable, "-m", "shared.cli_entry", "netem", "--listen",
             f"127.0.0.1:{announce}-{announce + PORTS_PER_VISIT - 1}", "--to",
             f"127.0.0.1:{h.media_first}-{h.media_first + PORTS_PER_VISIT - 1}",
             "--profile", "wifi", "--duration", "300", "--seed", "3"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        h.book(0)
        h.start_robot(0, seconds=10)
        out = asyncio.run(_scenario(h))
        result, visit = out["result"], out["visit"]
        assert result["complete"] and result["visit"] == visit, result
        server, robot = h.manifests(visit)
        fs = frames(server)
        assert fs == frames(robot)  # every unit stored once, whatever the viewers did
        # the notice came once every captured unit was held, and says how many
        assert out["notice"]["frames"] == {s: len(units) for s, units in fs.items()}
        assert out["notice"]["patient_id"] == h.ids["patient"]
        assert visit not in [v["visit"] for v in out["others"]]  # not the other's patient
        stored = dict(fs["camera-1"])
        units = out["units"]
        assert units, out["texts"]
        for u in units:  # what the viewer got is what the manifest lists, byte for byte
            assert stored[u.index] == hashlib.sha256(u.data).hexdigest(), u.index
        # the fast viewer beside a stalled one is not held back by it: the relay would block
        # on the stalled socket for the rest of the visit (seconds) if it sent to viewers in
        # turn, so the fast viewer's median lag stays well under a second. How prompt the relay
        # is (the 200 ms figure) is measured by `telemed bench relay`, not asserted here: a
        # loaded CI machine gave 79-99 % within 200 ms for the same code.
        lags = sorted(u.relayed_at - u.captured_at for u in units)
        prompt = sum(lag <= 0.200 for lag in lags) / len(lags)
        print(f"fast viewer: {100 * prompt:.1f} % of {len(units)} units within 200 ms, "
              f"median {1000 * lags[len(lags) // 2]:.0f} ms")  # fmt: skip
        assert lags[len(lags) // 2] < 1.0, lags
        assert not all(u.key for u in units)  # not dropped to key frames only
        assert units[0].key
        indices = [u.index for u in units]
        assert indices == sorted(set(indices))
        after_join = [i for i, _ in fs["camera-1"] if i >= indices[0]]
        assert len(indices) >= 0.9 * len(after_join), (len(indices), len(after_join))
        assert out["code"] == live.CLOSE_NORMAL and out["texts"][-1]["type"] == "end"
        assert out["refusal"] == (live.CLOSE_POLICY, "no such visit among those you may see")
        last = out["pictures"][-1]
        y = last.to_ndarray(format="yuv420p")[: last.height].astype(np.float64)
        psnrs = []
        for stored_y in out["stored_y"]:
            want = stored_y.astype(np.float64)
            assert y.shape == want.shape == (480, 640)
            # a real picture, not a blank one (the skin's texture: the wound is ~0.2 % of it)
            assert float(want.std()) > 1.0 and float(want.max() - want.min()) > 20
            psnrs.append(10 * np.log10(255**2 / max(float(np.mean((y - want) ** 2)), 1e-9)))
        assert max(psnrs) > 30, psnrs  # the browser shows what the server stored (VP8 on top)
        assert out["view"]["decoded"] >= 10 and out["view"]["errors"] == 0
        entries = asyncio.run(media_audit(db_url, visit))
        live_reads = [(str(e.actor_id), e.outcome) for e in entries
                      if (e.detail or {}).get("view") == "live"]  # fmt: skip
        assert live_reads.count((h.ids["doctor"], "success")) == 3  # fast, stalled, bridge
        assert live_reads.count((other_id, "denied")) == 1
        assert all(str(e.patient_id) == h.ids["patient"] for e in entries)
        assert "MRN-E2E-1" not in h.log("server") and "Doe" not in h.log("server")
    finally:
        if link is not None and link.poll() is None:
            link.kill()
            link.wait(10)
        h.stop()
