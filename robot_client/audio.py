"""The robot's audio: a microphone (or the simulator's synthetic voice) coded with Opus.

The seed lets the visit carry sound ("audio/video", deselectable): here the audio is one
more stream of the visit, ``audio``, its units Opus packets of 20 ms (RFC 6716, through PyAV's
libopus), carried in their own RTP session (RFC 7587, :mod:`shared.protocol.payload`),
spooled and acknowledged like the cameras' units.

Sources give :class:`AudioChunk` objects: 960 mono 16-bit samples at 48 kHz (20 ms) with the
capture time of their first sample on the robot's clock. Chunk ``k`` of a visit is unit
``k`` of the ``audio`` stream, and its capture time is ``start + k * 0.02`` s: the sample
clock is the timeline, so the RTP timestamps (samples) and the capture times agree and the
sender reports lip-sync the audio with the cameras.
"""

from __future__ import annotations

import asyncio
import fractions
import time
from dataclasses import dataclass
from typing import Any, Protocol

import av
import numpy as np
from numpy.typing import NDArray
from scipy.signal import lfilter

from robot_client.pipeline import EncodedUnit
from shared.codec.opus import SAMPLE_RATE
from shared.errors import ConfigurationError

#: Samples per chunk (one Opus frame of 20 ms).
CHUNK = 960
CHUNK_S = CHUNK / SAMPLE_RATE
STREAM = "audio"
#: Opus's bit rate for speech, bit/s (RFC 7587 section 3.1.1: 20-40 kbit/s for wideband+).
BIT_RATE = 32_000


@dataclass(frozen=True, slots=True)
class AudioChunk:
    """20 ms of mono sound.

    Attributes
    ----------
    samples : ndarray of int16, shape (960,)
        48 kHz samples.
    index : int
        The chunk's number in the visit (the ``audio`` stream's unit index).
    captured_at : float
        Unix seconds (robot clock) of the first sample.
    """

    samples: NDArray[np.int16]
    index: int
    captured_at: float


class AudioSource(Protocol):
    """What the daemon reads sound from."""

    async def read(self) -> AudioChunk | None:
        """The next chunk, when its 20 ms have been captured; ``None`` at the end."""
        ...

    def stop(self) -> None:
        """End the capture (the next :meth:`read` returns ``None``)."""
        ...


# --- the simulator's voice -----------------------------------------------------------------

#: Formant frequencies (Hz) of five vowels (a, e, i, o, u), an adult voice.
_VOWELS = ((730, 1090, 2440), (530, 1840, 2480), (270, 2290, 3010), (570, 840, 2410),
           (300, 870, 2240))  # fmt: skip


def _resonator(freq: float, bandwidth: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A two-pole resonator's filter coefficients (b, a) at 48 kHz."""
    r = np.exp(-np.pi * bandwidth / SAMPLE_RATE)
    theta = 2 * np.pi * freq / SAMPLE_RATE
    a = np.array([1.0, -2 * r * np.cos(theta), r * r])
    return np.array([a.sum()]), a


def synthetic_voice(seconds: float, seed: int = 0) -> NDArray[np.int16]:
    """A speech-like test signal: a glottal pulse train (pitch gliding 100-160 Hz) through
    vowel formants, in syllables of about 250 ms with pauses between phrases.

    Parameters
    ----------
    seconds : float
        Length, s.
    seed : int
        Chooses the sequence of vowels and the pitch contour.

    Returns
    -------
    ndarray of int16, shape (round(seconds * 48000),)
    """
    rng = np.random.default_rng(seed)
    n = round(seconds * SAMPLE_RATE)
    t = np.arange(n) / SAMPLE_RATE
    f0 = 130 + 30 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6.28))
    phase = np.cumsum(f0 / SAMPLE_RATE)
    pulses = np.diff(np.floor(phase), prepend=0.0)  # one impulse per glottal period
    out = np.zeros(n)
    syllable = round(0.25 * SAMPLE_RATE)
    zi: list[NDArray[np.float64]] = [np.zeros(2) for _ in range(3)]
    for start in range(0, n, syllable):
        part = pulses[start : start + syllable]
        vowel = _VOWELS[int(rng.integers(len(_VOWELS)))]
        shaped = np.zeros_like(part)
        for j, freq in enumerate(vowel):
            b, a = _resonator(freq, 80 + 40 * j)
            y, zi[j] = lfilter(b, a, part, zi=zi[j])
            shaped += y / (j + 1)
        envelope = np.sin(np.pi * np.arange(len(part)) / syllable) ** 0.5
        if (start // syllable) % 8 == 7:  # a pause every two seconds
            envelope[:] = 0.0
        out[start : start + len(part)] = shaped * envelope
    peak = float(np.max(np.abs(out))) or 1.0
    noise = rng.normal(0, 0.003, n)  # the room
    return np.clip((out / peak * 0.5 + noise) * 32767, -32768, 32767).astype(np.int16)


class SyntheticVoiceSource:
    """The simulator's microphone: :func:`synthetic_voice` played in real time.

    Parameters
    ----------
    seed : int
    start : float, optional
        Unix seconds of the first sample (by default the time of the first :meth:`read`).
    loop_s : float
        The voice repeats after this many seconds (one buffer, computed once).
    """

    def __init__(self, seed: int = 0, start: float | None = None, loop_s: float = 8.0) -> None:
        self._voice = synthetic_voice(loop_s, seed)
        self._start = start
        self._index = 0
        self._stopped = False

    async def read(self) -> AudioChunk | None:
        if self._stopped:
            return None
        if self._start is None:
            self._start = time.time()
        k = self._index
        captured_at = self._start + k * CHUNK_S
        delay = captured_at + CHUNK_S - time.time()
        if delay > 0:
            await asyncio.sleep(delay)
        if self._stopped:
            return None
        n = len(self._voice)
        offset = (k * CHUNK) % n
        chunk = np.take(self._voice, np.arange(offset, offset + CHUNK), mode="wrap")
        self._index += 1
        return AudioChunk(chunk, k, captured_at)

    def stop(self) -> None:
        self._stopped = True


class DeviceAudioSource:
    """A real microphone through FFmpeg's capture devices (PyAV): ``alsa:hw:1`` or
    ``pulse:default``. Samples are resampled to 48 kHz mono; the capture time of chunk ``k``
    is the time of the first sample read plus ``k`` chunks (the device's sample clock).

    Parameters
    ----------
    spec : str
        ``FORMAT:DEVICE``.
    """

    def __init__(self, spec: str) -> None:
        fmt, _, device = spec.partition(":")
        if not device:
            raise ConfigurationError(f"an audio device is FORMAT:DEVICE (alsa:hw:1), not {spec!r}")
        try:
            self._container = av.open(device, format=fmt, mode="r")
        except (av.FFmpegError, ValueError) as exc:
            raise ConfigurationError(f"cannot open the microphone {spec!r}: {exc}") from exc
        self._resampler = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
        self._frames = self._container.decode(audio=0)
        self._buffer = np.zeros(0, np.int16)
        self._index = 0
        self._start: float | None = None
        self._stopped = False

    def _next_chunk(self) -> NDArray[np.int16] | None:
        while len(self._buffer) < CHUNK:
            frame = next(self._frames, None)
            if frame is None:
                return None
            if self._start is None:
                self._start = time.time() - frame.samples / (frame.sample_rate or SAMPLE_RATE)
            for out in self._resampler.resample(frame):
                self._buffer = np.concatenate([self._buffer, out.to_ndarray().reshape(-1)])
        chunk, self._buffer = self._buffer[:CHUNK], self._buffer[CHUNK:]
        return chunk

    async def read(self) -> AudioChunk | None:
        if self._stopped:
            return None
        chunk = await asyncio.to_thread(self._next_chunk)
        if chunk is None or self._start is None:
            return None
        k = self._index
        self._index += 1
        return AudioChunk(chunk.astype(np.int16), k, self._start + k * CHUNK_S)

    def stop(self) -> None:
        self._stopped = True
        self._container.close()


def open_audio(spec: str, start: float | None = None) -> AudioSource | None:
    """The audio source a setting names: ``sim`` (the synthetic voice), ``off`` (no audio
    stream: the seed's deselection) or ``FORMAT:DEVICE`` (a microphone).

    Raises
    ------
    ConfigurationError
        For a device that cannot be opened.
    """
    if spec == "off":
        return None
    if spec == "sim":
        return SyntheticVoiceSource(start=start)
    return DeviceAudioSource(spec)


# --- coding --------------------------------------------------------------------------------


class OpusEncoder:
    """Chunks -> Opus packets (libopus through PyAV), one packet per 20 ms chunk.

    Packet ``k`` codes chunk ``k`` (libopus's 6.5 ms look-ahead delays the sound inside the
    packets, not their count) and becomes unit ``first_index + k``, captured ``k`` chunks
    after the first chunk; :meth:`flush` gives the last packet.

    Parameters
    ----------
    bit_rate : int
        bit/s.
    first_index : int
        The unit index of the first packet (a restarted daemon continues its visit's stream).
    """

    codec = "opus"

    def __init__(self, bit_rate: int = BIT_RATE, first_index: int = 0) -> None:
        ctx = av.CodecContext.create("libopus", "w")
        ctx.sample_rate = SAMPLE_RATE
        ctx.layout = "mono"
        ctx.format = "s16"
        ctx.bit_rate = bit_rate
        ctx.time_base = fractions.Fraction(1, SAMPLE_RATE)
        ctx.open()
        self._ctx = ctx
        self._first = first_index
        self._count = 0
        self._t0: float | None = None

    def request_key(self) -> None:
        """Every Opus packet is a decoder entry point: nothing to do."""

    def encode(self, chunk: AudioChunk) -> list[EncodedUnit]:
        """The packets the chunk completes (one, in practice), as ``audio`` units."""
        if self._t0 is None:
            self._t0 = chunk.captured_at
        frame = av.AudioFrame.from_ndarray(chunk.samples.reshape(1, -1), format="s16",
                                           layout="mono")  # fmt: skip
        frame.sample_rate = SAMPLE_RATE
        frame.pts = chunk.index * CHUNK
        return self._units(self._ctx.encode(frame))

    def flush(self) -> list[EncodedUnit]:
        """The packets libopus still holds (the end of the sound)."""
        return self._units(self._ctx.encode(None)) if self._t0 is not None else []

    def _units(self, packets: list[av.Packet[Any]]) -> list[EncodedUnit]:
        assert self._t0 is not None
        units = []
        for packet in packets:
            k = self._count
            self._count += 1
            units.append(
                EncodedUnit(STREAM, self._first + k, bytes(packet), True, self._t0 + k * CHUNK_S)
            )
        return units
