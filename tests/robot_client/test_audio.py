"""The robot's audio: the synthetic voice, Opus packets numbered and dated by the sample
clock, decodable back to the voice; the seed's deselection."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from robot_client.audio import (
    CHUNK,
    AudioChunk,
    OpusEncoder,
    SyntheticVoiceSource,
    open_audio,
    synthetic_voice,
)
from shared.codec.opus import decode_opus
from shared.errors import ConfigurationError


def _chunks(voice: np.ndarray, start: float) -> list[AudioChunk]:
    n = len(voice) // CHUNK
    return [AudioChunk(voice[k * CHUNK : (k + 1) * CHUNK], k, start + k * 0.02) for k in range(n)]


def test_the_voice_is_speech_like() -> None:
    v = synthetic_voice(4.0, seed=3).astype(float)
    assert v.shape == (4 * 48_000,)
    spectrum = np.abs(np.fft.rfft(v)) ** 2
    freqs = np.fft.rfftfreq(len(v), 1 / 48_000)
    speech_band = spectrum[(freqs > 80) & (freqs < 4000)].sum() / spectrum.sum()
    assert speech_band > 0.8  # voiced energy, not noise
    frames = v[: len(v) // 960 * 960].reshape(-1, 960)
    loud = np.sqrt((frames**2).mean(axis=1))
    assert (loud < 0.05 * loud.max()).mean() > 0.05  # pauses between phrases
    assert not np.array_equal(synthetic_voice(1.0, seed=1), synthetic_voice(1.0, seed=2))


def test_one_packet_per_chunk_numbered_and_dated_from_the_first() -> None:
    enc = OpusEncoder(first_index=120)
    units = [u for c in _chunks(synthetic_voice(2.0), 5000.0) for u in enc.encode(c)]
    units += enc.flush()
    assert [u.index for u in units] == list(range(120, 120 + 101))
    assert all(u.stream == "audio" and u.key for u in units)
    assert [u.captured_at for u in units] == pytest.approx([5000.0 + k * 0.02 for k in range(101)])
    kbps = sum(len(u.data) for u in units) * 8 / 2.0 / 1000
    assert 20 < kbps < 50  # 32 kbit/s speech
    assert max(len(u.data) for u in units) <= 1275


def test_the_packets_decode_back_to_the_voice() -> None:
    voice = synthetic_voice(2.0, seed=5)
    enc = OpusEncoder()
    packets = [u.data for c in _chunks(voice, 0.0) for u in enc.encode(c)]
    packets += [u.data for u in enc.flush()]
    pcm = decode_opus(packets)
    assert pcm.dtype == np.int16 and len(pcm) == len(packets) * CHUNK
    lag = 312  # libopus's pre-skip at 48 kHz
    corr = np.corrcoef(voice.astype(float), pcm[lag : lag + len(voice)].astype(float))[0, 1]
    assert corr > 0.85
    with pytest.raises(ValueError, match="not an Opus packet"):
        decode_opus([b"\xff" * 3])


def test_the_synthetic_microphone_plays_in_real_time_and_stops() -> None:
    async def main() -> list[tuple[AudioChunk, float]]:
        src = SyntheticVoiceSource(start=time.time())
        got = []
        for _ in range(10):
            chunk = await src.read()
            assert chunk is not None
            got.append((chunk, time.time()))
        src.stop()
        assert await src.read() is None
        return got

    timed = asyncio.run(main())
    got = [c for c, _ in timed]
    assert [c.index for c in got] == list(range(10))
    # each chunk only once its 20 ms are captured
    assert all(at >= c.captured_at + 0.02 - 1e-3 for c, at in timed)
    assert np.diff([c.captured_at for c in got]) == pytest.approx([0.02] * 9, abs=1e-6)


def test_audio_off_is_no_source_and_a_bad_device_a_clear_error() -> None:
    assert open_audio("off") is None
    assert isinstance(open_audio("sim"), SyntheticVoiceSource)
    with pytest.raises(ConfigurationError, match="FORMAT:DEVICE"):
        open_audio("alsa")
    with pytest.raises(ConfigurationError, match="cannot open the microphone"):
        open_audio("alsa:hw:97")
