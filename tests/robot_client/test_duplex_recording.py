"""The robot's duplex sink without a network: units in, a Matroska file out (H.264 remuxed,
the sound as FLAC), private (0600), and key pictures asked for where the pictures have a
gap or the first one is not a key picture."""

from __future__ import annotations

import asyncio
import fractions
from pathlib import Path

import av
import numpy as np

from physician_client.duplex import fit
from robot_client.duplex import AUDIO_BEFORE_VIDEO, DuplexSink, Recording, call_path
from shared.codec.x264 import X264Encoder
from shared.protocol import duplex

T0 = 1_700_000_000.0


def _opus_packets(seconds: float, hz: float) -> list[bytes]:
    ctx = av.CodecContext.create("libopus", "w")
    ctx.sample_rate, ctx.layout, ctx.format, ctx.bit_rate = 48_000, "mono", "s16", 32_000
    ctx.time_base = fractions.Fraction(1, 48_000)
    ctx.open()
    n = round(seconds * 48_000 / 960) * 960
    tone = (8000 * np.sin(2 * np.pi * hz * np.arange(n) / 48_000)).astype(np.int16)
    out = []
    for k in range(n // 960):
        frame = av.AudioFrame.from_ndarray(tone[k * 960 : (k + 1) * 960].reshape(1, -1),
                                           format="s16", layout="mono")  # fmt: skip
        frame.sample_rate, frame.pts = 48_000, k * 960
        out += [bytes(p) for p in ctx.encode(frame)]
    return out


def _pictures(count: int) -> list[tuple[bytes, bool]]:
    enc = X264Encoder(320, 180, 15, bitrate=300_000, preset="veryfast", gop=10, threads=1)
    out = []
    for i in range(count):
        y = np.full((180, 320), 40, np.uint8)
        y[:, 160:] = 200
        y[:30, (i * 10) % 300 : (i * 10) % 300 + 20] = 120
        chroma = np.full((90, 160), 128, np.uint8)
        out.append(enc.encode_planes([y, chroma, chroma.copy()]))
    return out


def test_units_become_a_private_matroska_file(tmp_path: Path) -> None:
    path = call_path(tmp_path / "duplex", "v1")
    assert path.name == "v1-1.mkv" and (tmp_path / "duplex").stat().st_mode & 0o777 == 0o700
    rec = Recording(path)
    audio = _opus_packets(2.0, 1000.0)
    pictures = _pictures(30)
    asks = []
    for i, (data, key) in enumerate(pictures):
        if i == 12:  # a picture the physician's client dropped
            continue
        asks.append(rec.add(duplex.DuplexUnit("video", i, key, T0 + i / 15, data)))
        for k in range(i * 50 // 15, (i + 1) * 50 // 15):
            rec.add(duplex.DuplexUnit("audio", k, True, T0 + k * 0.02, audio[k]))
    rec.close()
    assert path.stat().st_mode & 0o777 == 0o600
    assert call_path(tmp_path / "duplex", "v1").name == "v1-2.mkv"
    assert asks[12] and not any(asks[:12])  # the gap asks for a key picture
    assert rec.counts["video"] == 29 and rec.counts["gaps"] == 1
    with av.open(str(path)) as f:
        assert [s.type for s in f.streams] == ["video", "audio"]
        frames = list(f.decode(video=0))
    assert 20 <= len(frames) <= 29
    y = frames[5].to_ndarray(format="gray").astype(float)
    assert y.shape == (180, 320)
    assert y[60:, :140].mean() < 70 and y[60:, 180:].mean() > 170
    with av.open(str(path)) as f:
        pcm = np.concatenate([fr.to_ndarray().reshape(-1) for fr in f.decode(audio=0)])
    spectrum = np.abs(np.fft.rfft(pcm.astype(float)))
    assert abs(np.argmax(spectrum) * 48_000 / len(pcm) - 1000) < 5
    assert len(pcm) >= 1.5 * 48_000


def test_sound_without_pictures_is_recorded(tmp_path: Path) -> None:
    path = tmp_path / "sound.mkv"
    rec = Recording(path)
    assert rec.add(duplex.DuplexUnit("video", 0, False, T0, b"\x00\x00\x00\x01\x41"))  # no key
    for k, packet in enumerate(_opus_packets(1.0, 440.0)):
        rec.add(duplex.DuplexUnit("audio", k, True, T0 + k * 0.02, packet))
    assert rec.counts["audio"] < AUDIO_BEFORE_VIDEO  # still held: no picture yet
    rec.close()
    with av.open(str(path)) as f:
        assert [s.type for s in f.streams] == ["audio"]
        pcm = np.concatenate([fr.to_ndarray().reshape(-1) for fr in f.decode(audio=0)])
    assert len(pcm) > 0.8 * 48_000


def test_the_wire_format_round_trips() -> None:
    unit = duplex.DuplexUnit("audio", 7, True, T0, b"opus")
    assert duplex.parse(duplex.pack(unit)) == unit
    assert duplex.pack(unit)[:1] == b"A"


def test_pictures_fit_in_640x360() -> None:
    assert fit(640, 480) == (480, 360)
    assert fit(1280, 720) == (640, 360)
    assert fit(320, 240) == (320, 240)


async def test_a_new_call_waits_for_the_last_to_end(tmp_path: Path) -> None:
    async def token() -> str:
        return "t"

    sink = DuplexSink(tmp_path, "http://server.test", None, token)
    order: list[tuple[str, str]] = []
    release = asyncio.Event()

    async def call(visit: str) -> None:
        order.append(("start", visit))
        if visit == "a":
            await release.wait()
        order.append(("end", visit))

    sink._call = call  # type: ignore[method-assign]
    sink.start("a")
    sink.start("b")  # the physician called again while the first call was still ending
    for _ in range(5):
        await asyncio.sleep(0)
    assert order == [("start", "a")]
    release.set()
    for _ in range(20):
        await asyncio.sleep(0)
    assert order == [("start", "a"), ("end", "a"), ("start", "b"), ("end", "b")]
    sink.start("c")
    await sink.aclose()  # ends what runs (nothing is left waiting)
