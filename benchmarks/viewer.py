"""Benchmark ``viewer``: live latency from the robot's capture to the decoded frame at the
physician's end, through the Wi-Fi link.

The whole live path, real processes on loopback: ``telemed admin serve`` and ``telemed
server serve`` (TLS, the embedded SQLite database; :class:`benchmarks.server.Hospital`),
``telemed netem --profile wifi`` between the robot and the file server's media ports (the
server announces the emulator's ports, ``--media-announce``), and the robot daemon exactly
as ``telemed robot run --cameras sim --once`` runs it (four simulated 640x480 cameras at
15 frames/s and the audio), except that a frame counter is drawn into every camera's
pictures: 16 bits as black and white 16x16 cells in the top-left corner
(:func:`stamp`), outside the wound, and the capture time of each counter value is kept
(the robot's clock; the same machine's clock as everything else here). The viewer side is
this process: the physician signs in (``physician_client.client.sign_in``), a
:class:`physician_client.live.LiveBridge` subscribes to camera-1 at the file server's
relay (WebSocket over TLS), decodes the composite units and answers a WebRTC offer (VP8)
from

``browser``
    headless Chromium (``/usr/bin/chromium`` through Playwright): the page plays the track
    in a ``<video>``; for every frame it presents (``requestVideoFrameCallback``) it draws
    the frame into a canvas, reads the counter back and notes
    ``performance.timeOrigin + presentationTime`` (the frame decoded and handed to the
    compositor);
``aiortc``
    an aiortc peer connection in this process, which decodes the track itself
    (``track.recv()``) and reads the counter from the luma plane.

Latency = the time a counter value is first seen at the receiving end minus its capture
time. Frames of the first ``warmup_s`` seconds after the first one seen are left out (the
join: key unit request, jitter buffers filling). A captured frame never seen (skipped by
the bridge's newest-picture track, the VP8 encoder, or the browser) counts in ``seen``. The
bridge's own timing (:attr:`physician_client.live.RelayFeed.samples`) splits the path:
robot capture to the relay's queue (encoding, spool, Wi-Fi, jitter buffer, ingest), relay to
the bridge (TLS WebSocket), composite decode, and the rest (the bridge's VP8 encoding, RTP,
the receiver's jitter buffer and decoder).

Every process shares this machine's cores (and whatever else runs on them): the load
average is recorded beside the figures.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

#: The frame counter's layout: two rows of one guard cell and 8 bits (most significant
#: first), cells of CELL x CELL pixels from (X0, Y0). Row 0's guard is white, row 1's black.
CELL, X0, Y0, BITS_PER_ROW = 16, 8, 8, 8
WHITE, BLACK = 235, 16
#: The issue's must: live latency at most this at the 95th percentile (seconds).
MUST_P95_S = 0.400
AIM_P95_S = 0.250
RECEIVERS = ("browser", "aiortc")
VISIT_RE = re.compile(r"visit opened ([0-9a-f-]{36})")
CHROMIUM = "/usr/bin/chromium"


# --- the frame counter -------------------------------------------------------------------


def stamp(y: NDArray[np.uint8], value: int) -> NDArray[np.uint8]:
    """A copy of luma plane ``y`` with ``value`` (0..65535) drawn as the counter."""
    if not 0 <= value < 1 << (2 * BITS_PER_ROW):
        raise ValueError(f"counter value {value} does not fit 16 bits")
    out = y.copy()
    bits = [(value >> (15 - i)) & 1 for i in range(16)]
    for row in range(2):
        cells = [1 - row, *bits[row * BITS_PER_ROW : (row + 1) * BITS_PER_ROW]]
        for col, bit in enumerate(cells):
            x, yy = X0 + col * CELL, Y0 + row * CELL
            out[yy : yy + CELL, x : x + CELL] = WHITE if bit else BLACK
    return out


def read_stamp(luma: NDArray[np.uint8]) -> int | None:
    """The counter drawn by :func:`stamp`, read from a (decoded, lossy) luma plane; ``None``
    when the guard cells are not white and black."""
    value = 0
    for row in range(2):
        for col in range(BITS_PER_ROW + 1):
            x, yy = X0 + col * CELL + CELL // 4, Y0 + row * CELL + CELL // 4
            bit = int(float(luma[yy : yy + CELL // 2, x : x + CELL // 2].mean()) > 128)
            if col == 0:
                if bit != 1 - row:
                    return None
                continue
            value = (value << 1) | bit
    return value


class CounterSource:
    """A frame source whose pictures carry their frame index as the counter; the capture
    time of each index (camera 1) is written to ``stamps`` as JSON at :meth:`aclose`.

    Parameters
    ----------
    inner : FrameSource
        The robot's source (the simulator); everything else is delegated to it.
    stamps : Path
        Where the ``{index: captured_at}`` map goes.
    """

    def __init__(self, inner: Any, stamps: Path) -> None:
        self._inner = inner
        self._stamps_path = stamps
        self.stamps: dict[int, float] = {}
        #: camera-1 index -> (the daemon's hand-over to spool and send, its return)
        self.emits: dict[int, tuple[float, float]] = {}
        #: seconds of each spool transaction (the robot syncs it before sending live)
        self.spool_s: list[float] = []

    def __getattr__(self, name: str) -> Any:
        return getattr(self._inner, name)

    async def read(self) -> Any:
        pictures = await self._inner.read()
        if pictures is None:
            return None
        out = []
        for p in pictures:
            y, u, v = p.planes
            out.append(dataclasses.replace(p, planes=(stamp(y, p.index % 65536), u, v)))
            if p.camera == 1:
                self.stamps[int(p.index)] = float(p.captured_at)
        return out

    async def aclose(self) -> None:
        self._stamps_path.write_text(
            json.dumps({"captured": self.stamps, "emits": self.emits, "spool_s": self.spool_s})
        )
        await self._inner.aclose()


def _instrument(source: CounterSource) -> None:
    """Time the daemon's spool-then-send step (``VisitRun._emit``) for camera-1 and every
    spool transaction: where the robot's part of the latency goes (diagnostics only; left
    out if the daemon changes shape)."""
    from robot_client.daemon import VisitRun
    from robot_client.spool import Spool

    emit = getattr(VisitRun, "_emit", None)
    put = getattr(Spool, "put_units", None)
    if emit is None or put is None:
        return

    async def timed_emit(self: Any, units: list[Any]) -> None:
        t0 = time.time()
        await emit(self, units)
        t1 = time.time()
        for u in units:
            if getattr(u, "stream", None) == "camera-1":
                source.emits[int(u.index)] = (t0, t1)

    def timed_put(self: Any, *args: Any, **kw: Any) -> Any:
        t0 = time.perf_counter()
        try:
            return put(self, *args, **kw)
        finally:
            source.spool_s.append(time.perf_counter() - t0)

    VisitRun._emit = timed_emit  # type: ignore[method-assign]
    Spool.put_units = timed_put  # type: ignore[method-assign]


def robot_main(argv: list[str]) -> None:
    """``python -m benchmarks.viewer robot STAMPS ARGS...``: ``telemed robot run ARGS`` with
    the counter drawn into the cameras."""
    stamps = Path(argv[0])
    import robot_client.sources as sources
    from robot_client.cli import app

    real = sources.open_source

    def open_counted(spec: str, **kw: Any) -> Any:
        source = CounterSource(real(spec, **kw), stamps)
        _instrument(source)
        return source

    sources.open_source = open_counted  # the CLI looks it up when the visit starts
    app(["run", *argv[1:]], prog_name="telemed robot")


# --- the receivers -------------------------------------------------------------------------

PAGE = """<!doctype html><html><body>
<video id="v" autoplay muted playsinline></video><canvas id="c" width="160" height="48"></canvas>
<script>
const CELL = $CELL, X0 = $X0, Y0 = $Y0, BITS = $BITS;
window.samples = []; window.unreadable = 0;
function readCounter(img) {
  let value = 0;
  for (let row = 0; row < 2; row++) {
    for (let col = 0; col <= BITS; col++) {
      const x0 = X0 + col * CELL + CELL / 4, y0 = Y0 + row * CELL + CELL / 4;
      let sum = 0, n = 0;
      for (let y = y0; y < y0 + CELL / 2; y++) for (let x = x0; x < x0 + CELL / 2; x++) {
        const i = (y * img.width + x) * 4;
        sum += 0.299 * img.data[i] + 0.587 * img.data[i + 1] + 0.114 * img.data[i + 2]; n++;
      }
      const bit = sum / n > 128 ? 1 : 0;
      if (col === 0) { if (bit !== 1 - row) return null; continue; }
      value = value * 2 + bit;
    }
  }
  return value;
}
async function start() {
  const pc = new RTCPeerConnection();
  window.pc = pc;
  pc.addTransceiver('video', {direction: 'recvonly'});
  const video = document.getElementById('v'), canvas = document.getElementById('c');
  const ctx = canvas.getContext('2d', {willReadFrequently: true});
  pc.ontrack = (e) => {
    video.srcObject = new MediaStream([e.track]);
    const onFrame = (now, md) => {
      ctx.drawImage(video, 0, 0, video.videoWidth, video.videoHeight);
      const value = readCounter(ctx.getImageData(0, 0, canvas.width, canvas.height));
      if (value === null) window.unreadable++;
      else window.samples.push([value, performance.timeOrigin + md.presentationTime,
                                performance.timeOrigin + md.expectedDisplayTime]);
      video.requestVideoFrameCallback(onFrame);
    };
    video.requestVideoFrameCallback(onFrame);
  };
  await pc.setLocalDescription(await pc.createOffer());
  await new Promise((resolve) => {
    if (pc.iceGatheringState === 'complete') resolve();
    pc.onicegatheringstatechange = () => pc.iceGatheringState === 'complete' && resolve();
  });
  const answer = await window.telemedAnswer(pc.localDescription.sdp);
  await pc.setRemoteDescription({type: 'answer', sdp: answer});
}
</script></body></html>
"""
for _name, _value in (("CELL", CELL), ("X0", X0), ("Y0", Y0), ("BITS", BITS_PER_ROW)):
    PAGE = PAGE.replace(f"${_name}", str(_value))

Seen = list[tuple[int, float]]
Answer = Callable[[str], Awaitable[str]]


async def browser_view(answer: Answer, until: Callable[[], bool]) -> dict[str, Any]:
    """Headless Chromium plays the live view until ``until()``; the counters it presented."""
    from playwright.async_api import async_playwright

    async with async_playwright() as pw:
        browser = await pw.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=[
                "--disable-features=WebRtcHideLocalIpsWithMdns",
                "--autoplay-policy=no-user-gesture-required",
            ],
        )
        try:
            page = await browser.new_page()
            await page.route(
                "http://127.0.0.1:9/viewer-bench",
                lambda route: route.fulfill(body=PAGE, content_type="text/html"),
            )
            await page.goto("http://127.0.0.1:9/viewer-bench")
            await page.expose_function("telemedAnswer", answer)
            await page.evaluate("start()")
            while not until():  # noqa: ASYNC110 (the robot's log is the event)
                await asyncio.sleep(0.25)
            samples = await page.evaluate("window.samples")
            unreadable = await page.evaluate("window.unreadable")
            version = browser.version
        finally:
            await browser.close()
    seen = [(int(v), float(t) / 1000.0) for v, t, _ in samples]
    return {"seen": seen, "unreadable": int(unreadable), "browser": f"Chromium {version}"}


async def aiortc_view(answer: Answer, until: Callable[[], bool]) -> dict[str, Any]:
    """An aiortc peer connection decodes the live view until ``until()``."""
    import av
    from aiortc import RTCPeerConnection, RTCSessionDescription
    from aiortc.mediastreams import MediaStreamError, MediaStreamTrack

    pc = RTCPeerConnection()
    tracks: asyncio.Queue[MediaStreamTrack] = asyncio.Queue()
    pc.on("track", tracks.put_nowait)
    seen: Seen = []
    unreadable = 0
    try:
        pc.addTransceiver("video", direction="recvonly")
        await pc.setLocalDescription(await pc.createOffer())
        sdp = await answer(pc.localDescription.sdp)
        await pc.setRemoteDescription(RTCSessionDescription(sdp, "answer"))
        track = await asyncio.wait_for(tracks.get(), 30)
        while not until():
            try:
                frame = await asyncio.wait_for(track.recv(), 1.0)
            except TimeoutError:
                continue
            except MediaStreamError:
                break
            now = time.time()
            assert isinstance(frame, av.VideoFrame)
            luma = np.asarray(frame.to_ndarray(format="yuv420p")[: frame.height], np.uint8)
            value = read_stamp(luma)
            if value is None:
                unreadable += 1
            else:
                seen.append((value, now))
    finally:
        await pc.close()
    return {"seen": seen, "unreadable": unreadable, "browser": None}


# --- one run ---------------------------------------------------------------------------------


def _q(values: list[float]) -> dict[str, float | None]:
    """p50 / p95 / p99 / max / mean of seconds, in ms."""
    if not values:
        return {"p50": None, "p95": None, "p99": None, "max": None, "mean": None}
    a = np.asarray(values) * 1000.0
    return {
        "p50": round(float(np.percentile(a, 50)), 1),
        "p95": round(float(np.percentile(a, 95)), 1),
        "p99": round(float(np.percentile(a, 99)), 1),
        "max": round(float(a.max()), 1),
        "mean": round(float(a.mean()), 1),
    }


def _text(path: Path) -> str:
    """A small file's text ('' before it exists)."""
    try:
        return path.read_text(errors="replace")
    except FileNotFoundError:
        return ""


def _loadavg() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


async def _watch(
    h: Any, receiver: str, robot: subprocess.Popen[bytes], log: Path, clock: str
) -> dict[str, Any]:
    from benchmarks.server import STAFF_PASSWORD
    from physician_client.client import PhysicianClient, sign_in
    from physician_client.live import LiveBridge

    ca = _text(Path(h.ca))
    session = await sign_in(h.server_url, "dr.bench", STAFF_PASSWORD, ca_pem=ca)
    visit = None
    deadline = time.monotonic() + 180
    while visit is None:
        found = VISIT_RE.search(_text(log))
        if found:
            visit = found.group(1)
        elif robot.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the robot never opened its visit: {_text(log)[-1500:]}")
        else:
            await asyncio.sleep(0.1)
    client = PhysicianClient(session)
    bridge = LiveBridge(client, clock="handover" if clock == "handover" else "capture")

    async def answer(sdp: str) -> str:
        answer_sdp, _ = await bridge.answer(visit, 1, sdp, "offer")
        return answer_sdp

    def done() -> bool:
        return robot.poll() is not None or "camera-1: " in _text(log)

    try:
        view = await (browser_view if receiver == "browser" else aiortc_view)(answer, done)
        feeds = [feed for feed, _ in bridge.views.values()]
        samples = [dataclasses.asdict(s) for f in feeds for s in f.samples]
        handed = [(i, t) for _, track in bridge.views.values() for i, t in track.handed]
        stats = bridge.stats()
    finally:
        await bridge.aclose()
        await client.aclose()
    return {"visit": visit, **view, "bridge_samples": samples, "handed": handed,
            "bridge": stats}  # fmt: skip


def measure(
    receiver: str, root: Path, profile: str, visit_s: float, warmup_s: float, clock: str
) -> dict[str, Any]:
    """One visit watched by ``receiver``: the latencies and their parts."""
    from benchmarks.server import Hospital
    from shared.net.udp import free_udp_ports

    h = Hospital(root, None, max_visits=1)
    first = free_udp_ports(10)
    h.env["TELEMED_SERVER_MEDIA_ANNOUNCE"] = f"127.0.0.1:{first}-{first + 9}"
    robot: subprocess.Popen[bytes] | None = None
    try:
        h.setup(robots=1)
        h.start()
        h._spawn("netem", ["netem", "--listen", f"127.0.0.1:{first}-{first + 9}",
                           "--to", f"127.0.0.1:{h.media_first}-{h.media_first + 9}",
                           "--duration", str(visit_s + 600), "--profile", profile,
                           "--seed", "2027"])  # fmt: skip
        h.book(0, 0)
        stamps, log = root / "stamps.json", root / "robot.log"
        cred = h.robots[0]["credentials"]
        with open(log, "wb") as out:
            robot = subprocess.Popen(  # noqa: S603 (our own interpreter)
                [sys.executable, "-m", "benchmarks.viewer", "robot", str(stamps),
                 "--credentials", cred, "--workdir", str(root / "robot"), "--cameras", "sim",
                 "--once", "--visit-seconds", str(visit_s)],
                stdout=out, stderr=subprocess.STDOUT, env=h.env, start_new_session=True,
            )  # fmt: skip
        load_before = _loadavg()
        watched = asyncio.run(_watch(h, receiver, robot, log, clock))
        robot.wait(600)
        load_after = _loadavg()
        robot_side = json.loads(stamps.read_text())
        captured = {int(k): float(v) for k, v in robot_side["captured"].items()}
        watched["emits"] = {int(k): tuple(v) for k, v in robot_side["emits"].items()}
        watched["spool_s"] = [float(x) for x in robot_side["spool_s"]]
    finally:
        if robot is not None and robot.poll() is None:
            robot.kill()
        h.stop()
    result = summarise(receiver, profile, captured, watched, warmup_s, load_before, load_after)
    return {**result, "rtp_clock": clock}


def summarise(
    receiver: str,
    profile: str,
    captured: dict[int, float],
    watched: dict[str, Any],
    warmup_s: float,
    load_before: list[float],
    load_after: list[float],
) -> dict[str, Any]:
    """Latencies of the counters first seen, after the warm-up, and the path's parts."""
    first_seen: dict[int, float] = {}
    for value, t in watched["seen"]:
        first_seen.setdefault(value, t)
    if not first_seen:
        raise RuntimeError(f"the {receiver} receiver saw no frame")
    start = min(captured[i] for i in first_seen if i in captured) + warmup_s
    window = [i for i, t in captured.items() if t >= start]
    latencies = sorted(first_seen[i] - captured[i] for i in window if i in first_seen)
    parts: dict[str, list[float]] = {"robot_to_relay": [], "relay_to_bridge": [],
                                     "decode": [], "bridge_to_receiver": [],
                                     "robot_capture_to_emit": [], "robot_spool_and_send": [],
                                     "sent_to_relay": []}  # fmt: skip
    emits = watched.get("emits", {})
    handed = dict(watched["handed"])
    for s in watched["bridge_samples"]:
        i = int(s["index"])
        if i not in captured or captured[i] < start:
            continue
        parts["robot_to_relay"].append(s["relayed_at"] - captured[i])
        if i in emits:
            t0, t1 = emits[i]
            parts["robot_capture_to_emit"].append(t0 - captured[i])
            parts["robot_spool_and_send"].append(t1 - t0)
            parts["sent_to_relay"].append(s["relayed_at"] - t1)
        parts["relay_to_bridge"].append(s["received_at"] - s["relayed_at"])
        parts["decode"].append(s["decoded_at"] - s["received_at"])
        if i in first_seen and i in handed:
            parts["bridge_to_receiver"].append(first_seen[i] - s["decoded_at"])
    q = _q(latencies)
    return {
        "receiver": receiver,
        "browser": watched.get("browser"),
        "profile": profile,
        "visit": watched["visit"],
        "frames_captured_in_window": len(window),
        "frames_seen_in_window": len(latencies),
        "seen_fraction": round(len(latencies) / len(window), 4) if window else None,
        "unreadable_frames": watched["unreadable"],
        "latency_ms": q,
        "must_p95_ms": MUST_P95_S * 1000,
        "must_met": q["p95"] is not None and q["p95"] <= MUST_P95_S * 1000,
        "aim_met": q["p95"] is not None and q["p95"] <= AIM_P95_S * 1000,
        "parts_ms": {k: _q(v) for k, v in parts.items()},
        "robot_spool_transactions": {
            "count": len(watched.get("spool_s", [])),
            **_q(watched.get("spool_s", [])),
        },  # fmt: skip
        "bridge": watched["bridge"],
        "load_average_before": load_before,
        "load_average_after": load_after,
    }


def run(
    receivers: list[str],
    visit_s: float,
    warmup_s: float,
    profile: str,
    out: Path,
    keep: Path | None = None,
    clocks: list[str] | None = None,
) -> dict[str, Any]:
    """Each receiver watches one visit per RTP clock (``capture``, ``handover``: see
    :class:`physician_client.live.RelayVideoTrack`); print the table, write the JSON."""
    from benchmarks.server import machine

    report: dict[str, Any] = {
        "benchmark": "viewer",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine(),
        "setup": {
            "cameras": "sim: 4 x 640x480 at 15 fps (+ audio), counter drawn into each",
            "viewed": "camera-1",
            "link": f"telemed netem --profile {profile} (robot <-> file server media)",
            "codec_to_receiver": "VP8 (aiortc, the physician client's LiveBridge)",
            "visit_s": visit_s,
            "warmup_s": warmup_s,
            "latency": "first time a counter is seen at the receiver minus its capture "
            "(the robot's clock, the same machine's)",
        },
        "runs": [],
    }
    for receiver in receivers:
        for clock in clocks or ["handover", "capture"]:
            with contextlib.ExitStack() as stack:
                if keep is not None:
                    root = keep / f"{receiver}-{clock}"
                    root.mkdir(parents=True, exist_ok=True)
                else:
                    root = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-v-")))
                result = measure(receiver, root, profile, visit_s, warmup_s, clock)
            report["runs"].append(result)
            _print(result)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    return report


def _print(r: dict[str, Any]) -> None:
    q = r["latency_ms"]
    verdict = "met" if r["must_met"] else "NOT met"
    print(f"{r['receiver']:8s} ({r['browser'] or 'aiortc'}), {r['profile']}, "
          f"RTP clock {r['rtp_clock']}: "
          f"{r['frames_seen_in_window']}/{r['frames_captured_in_window']} frames seen, "
          f"latency p50 {q['p50']} ms, p95 {q['p95']} ms, p99 {q['p99']} ms, "
          f"max {q['max']} ms; must (p95 <= 400 ms) {verdict}")  # fmt: skip
    for name, part in r["parts_ms"].items():
        print(f"    {name:22s} p50 {part['p50']} ms, p95 {part['p95']} ms")
    sp = r["robot_spool_transactions"]
    print(f"    robot spool transactions: {sp['count']}, p50 {sp['p50']} ms, p95 {sp['p95']} ms")


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "robot":
        robot_main(sys.argv[2:])
    else:
        raise SystemExit("usage: python -m benchmarks.viewer robot STAMPS ARGS...")
