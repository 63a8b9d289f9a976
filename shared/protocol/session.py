"""One camera's RTP session, sans-IO: the sender (robot) and the receiver (file server).

The sender cuts access units into RTP packets (:mod:`~shared.protocol.payload`), adds
Reed-Solomon parity per frame (:mod:`~shared.protocol.fec`, redundancy following the loss its
receiver reports), keeps a history for retransmission (:mod:`~shared.protocol.rtx`) and
protects everything with SRTP (:mod:`~shared.protocol.srtp`). The receiver authenticates,
repairs with FEC first and NACKs what FEC cannot rebuild, assembles frames within their
deadline (:mod:`~shared.protocol.jitter`), asks for a key frame (PLI) when one is lost, and
reports reception (RR) so the sender can adapt: its FEC redundancy, and, where the caller
gives the sender a :class:`~shared.protocol.ratecontrol.RateController` (:attr:`SenderSession.
rate`), the encoder's target bit rate (each report's fraction lost, its round trip, and the
throughput since the previous report).

Every method takes the current time (seconds, the Unix clock) and returns the datagrams to
send; the asyncio shells in :mod:`shared.net` own the sockets and the timers. Completed
frames leave the receiver through a callback (:class:`ReceivedFrame`), in frame order.
"""

from __future__ import annotations

import logging
import os
import random
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Self

from shared.protocol import fec as fec_code
from shared.protocol import rtcp
from shared.protocol.errors import MalformedPacket
from shared.protocol.jitter import Frame, JitterBuffer
from shared.protocol.nack import NackScheduler
from shared.protocol.payload import (
    MAX_OPUS_PACKET,
    fragment_au,
    opus_fragment,
    opus_timestamp,
    opus_timestamp_base,
    packetize_h264,
    parse_fragment,
    split_annexb,
)
from shared.protocol.ratecontrol import RateController
from shared.protocol.rtp import (
    AUDIO_CLOCK_HZ,
    VIDEO_CLOCK_HZ,
    RtpPacket,
    parse_rtp,
    peek_header,
    seq_delta,
)
from shared.protocol.rtx import SendHistory, unwrap_rtx, wrap_rtx
from shared.protocol.srtp import (
    KEY_ID_EXTENSION,
    LAST_EPOCH,
    RECEIVER,
    SENDER,
    EpochsExhausted,
    SessionSsrcs,
    SrtpEndpoint,
    key_id,
    session_ssrcs,
    split_key_id,
)
from shared.protocol.stats import ReceptionStats, ntp_from_unix, round_trip_s
from shared.protocol.sync import MediaClock

log = logging.getLogger(__name__)

#: Bytes an RTP packet spends besides its payload: header 12, key-id extension 16, SRTP tag
#: 16 (GCM), and the larger of RTX's OSN (2) and FEC's header + symbol header (12 + 7).
PACKET_OVERHEAD = 12 + 16 + 16 + 19
#: Seconds between the receiver's polls while it is busy (:attr:`ReceiverSession.busy`).
BUSY_POLL_S = 0.005


@dataclass(slots=True)
class SessionConfig:
    """What both ends of a session agree on (the SDP of a real deployment).

    Attributes
    ----------
    payload_type, rtx_payload_type, fec_payload_type : int
        Media (access units), RTX and FEC payload types.
    clock_hz : int
        Media clock.
    mtu : int
        Largest RTP datagram, bytes (UDP payload).
    srtp : bool
        SRTP on (off only for interoperability tests with plain-RTP receivers).
    profile : str
        SRTP profile.
    payload_format : str
        ``"au"`` (our access-unit format, :mod:`~shared.protocol.payload`), ``"h264"``
        (RFC 6184, for standard receivers; the sender side only: access units are Annex B)
        or ``"opus"`` (RFC 7587: one Opus packet per RTP packet, the frame number from the
        timestamp; both ends).
    frame_samples : int
        Opus only: media clock ticks per frame (960: 20 ms at 48 kHz).
    """

    payload_type: int = 96
    rtx_payload_type: int = 97
    fec_payload_type: int = 118
    clock_hz: int = VIDEO_CLOCK_HZ
    mtu: int = 1200
    srtp: bool = True
    profile: str = "aes-128-gcm"
    payload_format: str = "au"
    frame_samples: int = 960

    @classmethod
    def audio(cls, **changes: Any) -> Self:
        """The configuration of an audio session: Opus (RFC 7587), payload type 111, 48 kHz."""
        return cls(payload_type=111, clock_hz=AUDIO_CLOCK_HZ, payload_format="opus", **changes)

    @property
    def max_payload(self) -> int:
        return self.mtu - PACKET_OVERHEAD


@dataclass(slots=True)
class SenderConfig(SessionConfig):
    """The sender's choices.

    Attributes
    ----------
    fec : str or float
        ``"auto"`` (parity from the reported loss), ``"off"``, or a fixed parity ratio.
    nack : bool
        Answer NACKs with RTX.
    max_block : int
        Most media packets per FEC block (a frame is split into blocks of at most this).
    fec_residual : float, optional
        Target probability that a block is beyond FEC at the estimated loss; by default
        0.1 with NACK (retransmission repairs the rest, cheaper than parity) and 0.001
        without (FEC alone must do it).
    min_loss : float
        Floor of the loss estimate FEC plans for (bursts hide from a mean).
    rekey_interval : float
        Seconds between scheduled rekeys (the next epoch).
    cname : str
        RTCP CNAME.
    """

    fec: str | float = "auto"
    nack: bool = True
    max_block: int = 48
    fec_residual: float | None = None
    min_loss: float = 0.03
    rekey_interval: float = 600.0
    cname: str = "robot@telemed"
    history: int = 8192


@dataclass(slots=True)
class ReceiverConfig(SessionConfig):
    """The receiver's choices.

    Attributes
    ----------
    deadline : float
        Seconds from a frame's first packet by which it must be complete.
    nack : bool
        Send NACKs.
    nack_hold : float
        Seconds to wait for reordering and FEC before a first NACK.
    report_interval : float
        Seconds between receiver reports.
    tail_wait : float
        Seconds of silence after which the missing tail of an open frame is NACKed.
    keep_frames : bool
        Test-only (virtual-time runs): also keep every frame leaving the jitter buffer, with
        its fate, in :attr:`ReceiverSession.frames` (unbounded; services take frames through
        the ``on_frame`` callback instead).
    """

    deadline: float = 0.2
    nack: bool = True
    nack_hold: float = 0.012
    report_interval: float = 0.25
    tail_wait: float = 0.03
    keep_frames: bool = False


def _protect(srtp: SrtpEndpoint | None, salt: bytes, epoch: int, packet: RtpPacket) -> bytes:
    packet.extensions[KEY_ID_EXTENSION] = key_id(salt, epoch)
    data = packet.serialize()
    return srtp.protect(data) if srtp is not None else data


class SenderSession:
    """The robot's side of one camera's session.

    Parameters
    ----------
    device_key : bytes
        The robot's 32-byte device key.
    config : SenderConfig
    now : float
        Start time, Unix seconds.
    salt : bytes, optional
        Session salt (fresh random when omitted; a reconnect makes a new session).
    """

    def __init__(
        self, device_key: bytes, config: SenderConfig, now: float, salt: bytes | None = None
    ) -> None:
        self.config = config
        self.salt = salt or os.urandom(8)
        self.srtp = (
            SrtpEndpoint(device_key, SENDER, config.profile, self.salt) if config.srtp else None
        )
        self.ssrcs: SessionSsrcs = session_ssrcs(device_key, self.salt)
        self.epoch = 0
        self._rekeyed = now
        self._seq = int.from_bytes(os.urandom(2), "big")
        self._rtx_seq = int.from_bytes(os.urandom(2), "big")
        self._fec_seq = int.from_bytes(os.urandom(2), "big")
        self._ts0 = int.from_bytes(os.urandom(4), "big")
        self._t0 = now
        self._anchored = False
        self._frame = 0
        self.history = SendHistory(config.history)
        self.loss_estimate = config.min_loss
        self._reported_highest = -1
        self.rtt: float | None = None
        #: The rate controller the receiver reports drive (:mod:`~shared.protocol.
        #: ratecontrol`), set by the caller (the robot keeps one per camera across its
        #: sessions); None: no rate adaptation.
        self.rate: RateController | None = None
        self._report_at: tuple[float, int] | None = None  # (time, wire octets) of the last RR
        self.key_frame_requested = False
        self.counts: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self._warned = False

    @property
    def new_session_needed(self) -> bool:
        """Whether the salt nears its last epoch (about 453 days of 10-minute rekeys): the
        caller should end this session and start a new one (a new salt, announced on the
        control channel) at a convenient point. At the last epoch rekeying stops (the
        epoch never wraps) and the session carries on under the last key id."""
        return self.srtp is not None and self.srtp.exhausted

    # --- media -------------------------------------------------------------------------

    def timestamp(self, now: float) -> int:
        """The RTP timestamp of wall-clock time ``now``."""
        return (self._ts0 + round((now - self._t0) * self.config.clock_hz)) & 0xFFFFFFFF

    def _wire(self, packet: RtpPacket) -> bytes:
        self.counts["packets_sent"] += 1
        data = _protect(self.srtp, self.salt, self.epoch, packet)
        self.counts["wire_octets"] += len(data)
        return data

    def _parity(self, k: int) -> int:
        mode = self.config.fec
        if mode == "off":
            return 0
        if mode == "auto":
            given = self.config.fec_residual
            residual = given if given is not None else (0.1 if self.config.nack else 0.001)
            loss = max(self.loss_estimate, self.config.min_loss)
            return fec_code.parity_count(k, loss, residual)
        return max(1, round(float(mode) * k))

    def send_frame(
        self,
        au: bytes,
        key: bool,
        now: float,
        frame: int | None = None,
        capture_time: float | None = None,
    ) -> list[bytes]:
        """RTP datagrams (media, then FEC) of one access unit.

        Parameters
        ----------
        au : bytes
            The access unit.
        key : bool
            A decoder refresh point (clears :attr:`key_frame_requested`).
        now : float
            Unix seconds, the time of sending.
        frame : int, optional
            The source frame index; the payload carries ``frame & 0xFFFF``. By default the
            session numbers frames itself (one more than the previous frame).
        capture_time : float, optional
            Unix seconds on this clock at which the frame was captured: its RTP timestamp
            (``now`` when omitted).

        Returns
        -------
        list of bytes
            The datagrams for the RTP socket.
        """
        if self.srtp is not None and now - self._rekeyed >= self.config.rekey_interval:
            self._rekeyed = now
            try:
                self.srtp.next_epoch()
            except EpochsExhausted:
                self.counts["rekeys_refused"] += 1  # the keys stay: no key id is reused
            else:
                self.epoch = self.srtp.epoch
                self.counts["rekeys"] += 1
            if self.new_session_needed and not self._warned:
                self._warned = True
                log.warning(
                    "SRTP epoch %#x of %#x: this session needs replacing (a new salt)",
                    self.epoch,
                    LAST_EPOCH,
                )
        if key:
            self.key_frame_requested = False
        ts = self.timestamp(now if capture_time is None else capture_time)
        if frame is not None:
            self._frame = frame
        if self.config.payload_format == "opus":
            return self._send_opus(au, now, capture_time)
        if self.config.payload_format == "h264":
            payloads = packetize_h264(split_annexb(au), self.config.max_payload)
        else:
            payloads = fragment_au(au, self._frame & 0xFFFF, key, self.config.max_payload)
        self._frame += 1
        packets = []
        for i, payload in enumerate(payloads):
            packet = RtpPacket(
                self.config.payload_type,
                self._seq,
                ts,
                self.ssrcs.media,
                payload,
                marker=i == len(payloads) - 1,
            )
            self._seq = (self._seq + 1) & 0xFFFF
            packets.append(packet)
        out = []
        for packet in packets:
            out.append(self._wire(packet))
            self.history.add(packet, now)
        self.counts["octets_sent"] += len(au)
        out.extend(self._fec(packets))
        self.counts["frames_sent"] += 1
        return out

    @property
    def anchored(self) -> bool:
        """Whether the media clock is set: always, but for an Opus session before its
        first frame (:meth:`anchor`)."""
        return self.config.payload_format != "opus" or self._anchored

    def anchor(self, frame: int, capture_time: float) -> int:
        """Opus: tie the media clock to frame ``frame`` captured at ``capture_time`` (Unix
        seconds), so that sender reports map the sample-counting timestamps to capture
        times; returns the frame's RTP timestamp. Done by every Opus frame; a shell calls
        it before the first one to send a valid SR ahead of it."""
        ts = opus_timestamp(opus_timestamp_base(self.ssrcs.media), frame,
                            self.config.frame_samples)  # fmt: skip
        self._ts0, self._t0, self._anchored = ts, capture_time, True
        return ts

    def _send_opus(self, packet_data: bytes, now: float, capture_time: float | None) -> list[bytes]:
        """One Opus packet (RFC 7587): the payload as it is, the timestamp counting samples
        from the session's base; the media clock re-anchors on it, so the sender reports
        map these timestamps to the capture clock (lip sync through RTCP)."""
        if not packet_data or len(packet_data) > min(MAX_OPUS_PACKET, self.config.max_payload):
            raise ValueError(f"an Opus packet of {len(packet_data)} bytes does not fit")
        ts = self.anchor(self._frame, now if capture_time is None else capture_time)
        first = self.counts["frames_sent"] == 0
        self._frame += 1
        packet = RtpPacket(self.config.payload_type, self._seq, ts, self.ssrcs.media,
                           packet_data, marker=first)  # fmt: skip
        self._seq = (self._seq + 1) & 0xFFFF
        out = [self._wire(packet)]
        self.history.add(packet, now)
        self.counts["octets_sent"] += len(packet_data)
        out.extend(self._fec([packet]))
        self.counts["frames_sent"] += 1
        return out

    def _fec(self, packets: list[RtpPacket]) -> list[bytes]:
        out: list[bytes] = []
        size = self.config.max_block
        n_blocks = -(-len(packets) // size)
        per = -(-len(packets) // n_blocks)  # even blocks: 60 packets -> 30 + 30, not 48 + 12
        for start in range(0, len(packets), per):
            block = packets[start : start + per]
            m = self._parity(len(block))
            if not m:
                continue
            for payload in fec_code.encode_parity(block, m):
                packet = RtpPacket(
                    self.config.fec_payload_type,
                    self._fec_seq,
                    block[0].timestamp,
                    self.ssrcs.fec,
                    payload,
                )
                self._fec_seq = (self._fec_seq + 1) & 0xFFFF
                out.append(self._wire(packet))
                self.counts["fec_packets"] += 1
        return out

    # --- feedback ----------------------------------------------------------------------

    def on_rtcp(self, data: bytes, now: float) -> list[bytes]:
        """Handle feedback; returns RTX datagrams (for the RTP socket)."""
        plain = self.srtp.unprotect_rtcp(data) if self.srtp is not None else data
        if plain is None:
            return []
        try:
            packets = rtcp.parse_compound(plain)
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
            return []
        out: list[bytes] = []
        for p in packets:
            if isinstance(p, rtcp.Nack):
                if p.media_ssrc == self.ssrcs.media and p.sender_ssrc == self.ssrcs.feedback:
                    self.counts["nacks_received"] += len(p.lost)
                    out.extend(self._retransmit(p.lost, now))
                else:
                    self.dropped["unknown-ssrc"] += 1
            elif isinstance(p, rtcp.PictureLossIndication | rtcp.FullIntraRequest):
                if p.media_ssrc == self.ssrcs.media:
                    self.key_frame_requested = True
                    self.counts["key_frame_requests"] += 1
            elif isinstance(p, rtcp.ReceiverReport | rtcp.SenderReport):
                for block in p.reports:
                    if block.ssrc == self.ssrcs.media:
                        self._report(block, now)
        return out

    def _report(self, block: rtcp.ReportBlock, now: float) -> None:
        rtt = round_trip_s(block, now)
        if rtt is not None:
            self.rtt = rtt if self.rtt is None else self.rtt + (rtt - self.rtt) / 4.0
        if block.highest_sequence != self._reported_highest:  # an interval with packets
            self._reported_highest = block.highest_sequence
            loss = block.fraction_lost / 256.0
            self.loss_estimate += (loss - self.loss_estimate) * 0.3
            self._adapt(loss, rtt, now)

    def _adapt(self, loss: float, rtt: float | None, now: float) -> None:
        """Hand a report with packets to the rate controller, with the throughput since the
        previous one: the datagrams sent meanwhile (media, FEC, RTX, bytes on the wire)
        less the fraction lost, per second (the report's interval lags the sending by
        about a one-way delay: an estimate)."""
        octets = self.counts["wire_octets"]
        throughput = None
        if self._report_at is not None and now - self._report_at[0] > 0.05:
            sent_bps = (octets - self._report_at[1]) * 8 / (now - self._report_at[0])
            throughput = sent_bps * (1.0 - loss)
        if self._report_at is None or throughput is not None:
            self._report_at = (now, octets)
        if self.rate is not None:
            self.rate.update(loss, now, rtt, throughput)

    def _retransmit(self, lost: list[int], now: float) -> list[bytes]:
        if not self.config.nack:
            return []
        out = []
        min_interval = 0.5 * self.rtt if self.rtt is not None else 0.01
        for seq in lost:
            packet = self.history.resend(seq, now, min_interval)
            if packet is None:
                continue
            rtx = wrap_rtx(packet, self.ssrcs.rtx, self.config.rtx_payload_type, self._rtx_seq)
            self._rtx_seq = (self._rtx_seq + 1) & 0xFFFF
            out.append(self._wire(rtx))
            self.counts["rtx_packets"] += 1
        return out

    def report(self, now: float) -> bytes:
        """SR + SDES CNAME compound (for the RTCP socket).

        An Opus session that has sent no frame yet sends an empty RR instead (RFC 3550
        6.4: SRs are for active senders): its timestamps count samples from its first
        frame, so an SR before that would map them to a wrong capture time."""
        sdes = rtcp.SourceDescription({self.ssrcs.media: self.config.cname})
        if not self.anchored:
            return self._rtcp([rtcp.ReceiverReport(self.ssrcs.media), sdes])
        sr = rtcp.SenderReport(
            self.ssrcs.media,
            ntp_from_unix(now),
            self.timestamp(now),
            self.counts["packets_sent"],
            self.counts["octets_sent"],
        )
        return self._rtcp([sr, sdes])

    def bye(self) -> bytes:
        """BYE for the session's SSRCs."""
        s = self.ssrcs
        return self._rtcp([rtcp.Bye([s.media, s.rtx, s.fec])])

    def _rtcp(self, packets: list[rtcp.RtcpPacket]) -> bytes:
        data = rtcp.serialize_compound(packets)
        return self.srtp.protect_rtcp(data) if self.srtp is not None else data

    def stats(self) -> dict[str, Any]:
        c = self.counts
        media = c["packets_sent"] - c["fec_packets"] - c["rtx_packets"]
        return {
            "frames_sent": c["frames_sent"],
            "packets_sent": c["packets_sent"],
            "fec_packets": c["fec_packets"],
            "rtx_packets": c["rtx_packets"],
            "overhead": round((c["fec_packets"] + c["rtx_packets"]) / media, 4) if media else 0.0,
            "nacks_received": c["nacks_received"],
            "key_frame_requests": c["key_frame_requests"],
            "rekeys": c["rekeys"],
            "rekeys_refused": c["rekeys_refused"],
            "new_session_needed": self.new_session_needed,
            "loss_estimate": round(self.loss_estimate, 4),
            "rtt_ms": None if self.rtt is None else round(self.rtt * 1000, 2),
            "rate": None if self.rate is None else self.rate.stats(),
            "dropped": dict(self.dropped + (self.srtp.dropped if self.srtp else Counter())),
        }


@dataclass(frozen=True, slots=True)
class ReceivedFrame:
    """One access unit as the receiver hands it out.

    Attributes
    ----------
    data : bytes
        The access unit exactly as the sender's caller gave it.
    index : int
        The source frame index (the payload's 16-bit frame number, extended around the
        stream's first index).
    key : bool
        A decoder refresh point.
    rtp_timestamp : int
        The frame's RTP timestamp.
    capture_time : float or None
        Unix seconds on the sender's clock at which it was captured, through the RTCP
        sender report's NTP/RTP pair (``None`` before the first sender report).
    arrival : float
        Unix seconds on the receiver's clock at which it completed.
    on_time : bool
        Completed within the deadline (``complete``); ``False``: ``late``.
    """

    data: bytes
    index: int
    key: bool
    rtp_timestamp: int
    capture_time: float | None
    arrival: float
    on_time: bool


class Reservoir:
    """A uniform random sample of at most ``size`` values (Vitter's algorithm R): bounded
    memory for the percentiles of a stream of any length, exact while it is shorter.

    Parameters
    ----------
    size : int
        Values kept.
    seed : int
        Random seed of the sampling (reproducible statistics).
    """

    def __init__(self, size: int = 4096, seed: int = 0) -> None:
        self.size = size
        self.values: list[float] = []
        self.seen = 0
        self._rng = random.Random(seed)  # noqa: S311 (sampling, not a secret)

    def __len__(self) -> int:
        return len(self.values)

    def add(self, value: float) -> None:
        """Offer one value."""
        self.seen += 1
        if len(self.values) < self.size:
            self.values.append(value)
            return
        slot = self._rng.randrange(self.seen)
        if slot < self.size:
            self.values[slot] = value

    def quantile(self, q: float) -> float | None:
        """The ``q`` quantile (0-1) of the sample; ``None`` when empty."""
        if not self.values:
            return None
        ordered = sorted(self.values)
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


FrameCallback = Callable[[ReceivedFrame], None]


@dataclass(slots=True)
class _Stream:
    """The receiver's state of one sender session (one salt)."""

    salt: bytes
    ssrcs: SessionSsrcs
    config: ReceiverConfig
    reception: ReceptionStats
    clock: MediaClock
    jitter: JitterBuffer
    nack: NackScheduler
    packets: dict[int, RtpPacket] = field(default_factory=dict)
    seen: set[int] = field(default_factory=set)
    repaired: set[int] = field(default_factory=set)
    blocks: dict[int, fec_code.FecBlockState] = field(default_factory=dict)
    block_of: dict[int, int] = field(default_factory=dict)
    highest: int = -1
    base: int = -1
    floor: int = -1
    unique: int = 0
    originals: int = 0
    last_arrival: float = 0.0

    def extend(self, seq: int) -> int:
        if self.highest < 0:
            return seq + (1 << 16)  # start one cycle up so early reordering stays positive
        return self.highest + seq_delta(seq, self.highest & 0xFFFF)


class ReceiverSession:
    """The file server's side of one camera's session.

    Parameters
    ----------
    device_key : bytes
        The enrolled robot's device key.
    config : ReceiverConfig
    now : float
        Start time, Unix seconds.
    salt : bytes, optional
        The session's 8-byte salt, announced on the control channel: only packets of this
        salt are accepted (the others are dropped as ``unexpected-salt`` before anything
        else looks at them). Without it, the first authenticated salt starts the stream and
        a new one replaces it (a reconnect).
    first_index : int
        The stream's first frame index: 16-bit frame numbers extend around it.
    on_frame : callable, optional
        Called with every frame that completes (on time or late), once, in frame order
        (a frame completed after it was given up comes when it completes). Frames that
        never complete are counted, not handed out. An exception from it is logged once
        and counted (``consumer_errors``); the session carries on.
    """

    def __init__(
        self,
        device_key: bytes,
        config: ReceiverConfig,
        now: float,
        *,
        salt: bytes | None = None,
        first_index: int = 0,
        on_frame: FrameCallback | None = None,
    ) -> None:
        if config.payload_format not in ("au", "opus"):
            raise ValueError(
                "the receiver reads the access-unit and Opus formats (H.264 is for players)"
            )
        if salt is not None and len(salt) != 8:
            raise ValueError(f"a session salt is 8 bytes, this one {len(salt)}")
        if first_index < 0:
            raise ValueError(f"first_index must be >= 0, got {first_index}")
        self.device_key = device_key
        self.config = config
        self.srtp = (
            SrtpEndpoint(device_key, RECEIVER, config.profile, salt=salt) if config.srtp else None
        )
        self.expected_salt = salt
        self.on_frame = on_frame
        self.stream: _Stream | None = None
        self.peer_rtp: Any = None
        self.peer_rtcp: Any = None
        self.bye = False
        #: Set when a frame completed (the shell may :meth:`poll` at once, not at its timer).
        self.frame_completed = False
        self.counts: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        #: Frame latency (completion minus capture), seconds: a bounded sample.
        self.latency = Reservoir()
        self.frames: list[tuple[Frame, str]] = []
        self._pending_rtcp: list[tuple[bytes, Any]] = []
        self._next_report = now + config.report_interval
        self._last_pli = 0.0
        self._totals: Counter[str] = Counter()
        self._jitter = 0.0
        self._rtt: float | None = None
        self._origin = first_index
        if salt is not None:
            self.stream = self._new_stream(salt)

    # --- input -------------------------------------------------------------------------

    def on_rtp(self, data: bytes, addr: Any, now: float) -> None:
        """One datagram from the RTP socket."""
        if self.expected_salt is not None and not self._expected(data):
            return
        if self.srtp is not None:
            checked = self.srtp.unprotect(data, now, addr)
            if checked is None:
                return
            plain, salt, _ = checked
        else:
            plain, salt = data, b""
        try:
            packet = parse_rtp(plain)
            if self.srtp is None:
                salt, _ = split_key_id(packet.extensions.get(KEY_ID_EXTENSION, b""))
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
            return
        stream = self._stream_for(salt, now)
        s = stream.ssrcs
        if packet.ssrc not in (s.media, s.rtx, s.fec):
            self.dropped["unknown-ssrc"] += 1
            return
        stream.last_arrival = now
        # Authenticated, new (SRTP's replay window) and of the live salt (the SRTP endpoint
        # refuses retired and unannounced salts): only such a packet moves the peer.
        if addr != self.peer_rtp:
            if self.peer_rtp is not None:
                self.counts["address_changes"] += 1
            self.peer_rtp = addr
        try:
            if packet.ssrc == s.media:
                if packet.payload_type != self.config.payload_type:
                    raise MalformedPacket("payload-type", f"payload type {packet.payload_type}")
                self._media(stream, packet, now, "original")
            elif packet.ssrc == s.rtx:
                self.counts["rtx_received"] += 1
                self._media(
                    stream, unwrap_rtx(packet, s.media, self.config.payload_type), now, "rtx"
                )
            else:
                self._parity(stream, packet, now)
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
        self._prune(stream)  # bounded state with FEC off too

    def _expected(self, data: bytes) -> bool:
        """Whether a datagram carries the announced salt (read from the clear header, so a
        foreign session never touches the SRTP state or the peer address)."""
        try:
            _, extensions = peek_header(data)
            salt, _ = split_key_id(extensions.get(KEY_ID_EXTENSION, b""))
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
            return False
        if salt != self.expected_salt:
            self.dropped["unexpected-salt"] += 1
            return False
        return True

    def _new_stream(self, salt: bytes) -> _Stream:
        cfg = self.config
        return _Stream(
            salt,
            session_ssrcs(self.device_key, salt),
            cfg,
            ReceptionStats(cfg.clock_hz),
            MediaClock(cfg.clock_hz),
            JitterBuffer(cfg.deadline, origin=self._origin),
            NackScheduler(hold=cfg.nack_hold),
        )

    def _stream_for(self, salt: bytes, now: float) -> _Stream:
        stream = self.stream
        if stream is not None and stream.salt == salt:
            return stream
        if stream is not None:  # the robot reconnected with a new session: close the old
            self._close(stream, now)
            self.counts["sessions"] += 1
        self.stream = self._new_stream(salt)
        for data, addr in self._pending_rtcp:  # SRs that came before the first key id
            self.on_rtcp(data, addr, now)
        self._pending_rtcp.clear()
        return self.stream

    def _media(self, st: _Stream, packet: RtpPacket, now: float, how: str) -> None:
        ext = st.extend(packet.sequence)
        if ext in st.seen or ext < st.floor:
            if how == "original" and ext in st.repaired:
                # repaired before the original showed up (reordering): it was not lost
                st.repaired.discard(ext)
                st.originals += 1
                st.reception.update(packet.sequence, packet.timestamp, now)
                self.counts["late_originals"] += 1
            else:
                self.counts["duplicates"] += 1
            return
        if self.config.payload_format == "opus":
            fragment = opus_fragment(packet.payload, packet.timestamp,
                                     opus_timestamp_base(st.ssrcs.media),
                                     self.config.frame_samples)  # fmt: skip
        else:
            fragment = parse_fragment(packet.payload)
        st.seen.add(ext)
        st.unique += 1
        if how != "original":
            st.repaired.add(ext)
        self.counts[f"packets_{how}"] += 1
        if how == "original":
            st.originals += 1
            st.reception.update(packet.sequence, packet.timestamp, now)
        st.nack.arrived(ext, now, retransmission=how == "rtx")
        if st.base < 0 or ext < st.base:
            st.base = ext
        deadline = now + self.config.deadline
        if ext > st.highest:
            if st.highest >= 0 and self.config.nack:
                for gap in range(max(st.highest + 1, ext - 1024), ext):
                    st.nack.add(gap, now, deadline)
            st.highest = ext
        frame = st.jitter.push(fragment, ext, packet.timestamp, now)
        st.packets[ext] = packet
        if frame is not None:
            self._completed(st, frame, now)
        base = st.block_of.get(ext)
        if base is not None:
            self._recover(st, base, now)

    def _completed(self, st: _Stream, frame: Frame, now: float) -> None:
        self.frame_completed = True
        capture = st.clock.capture_time(frame.timestamp)
        if capture is not None:
            self.latency.add(now - capture)
        for s in range(frame.first_seq, frame.first_seq + frame.count):
            st.packets.pop(s, None)

    def _deliver(self, st: _Stream, frame: Frame, fate: str) -> None:
        """A frame leaves the jitter buffer: to :attr:`frames` (test runs) and, when it
        completed, to the ``on_frame`` callback."""
        if self.config.keep_frames:
            self.frames.append((frame, fate))
        if fate == "lost" or frame.completed is None:
            return
        self.counts["frames_delivered"] += 1
        if self.on_frame is None:
            return
        received = ReceivedFrame(
            frame.data,
            frame.number,
            frame.key,
            frame.timestamp,
            st.clock.capture_time(frame.timestamp),
            frame.completed,
            fate == "complete",
        )
        try:
            self.on_frame(received)
        except Exception:  # the consumer's bug must not stop the session: count, say once
            self.counts["consumer_errors"] += 1
            if self.counts["consumer_errors"] == 1:
                log.exception("frame consumer failed (further failures only counted)")

    def _parity(self, st: _Stream, packet: RtpPacket, now: float) -> None:
        parity = fec_code.parse_parity(packet.payload)
        if parity.media_ssrc != st.ssrcs.media:
            raise MalformedPacket("fec-ssrc", "FEC packet protecting another SSRC")
        self.counts["fec_received"] += 1
        base = st.extend(parity.base)
        block = st.blocks.get(base)
        if block is None:
            block = st.blocks[base] = fec_code.FecBlockState(parity.k, parity.m, parity.media_ssrc)
            deadline = now + self.config.deadline
            for r in range(parity.k):
                st.block_of[base + r] = base
                if base + r not in st.seen and self.config.nack:
                    st.nack.add(base + r, now, deadline)
            if base + parity.k - 1 > st.highest:
                st.highest = base + parity.k - 1
        elif (block.k, block.m) != (parity.k, parity.m):
            raise MalformedPacket("fec-block", "FEC packets of one block disagree on its shape")
        block.parity[parity.index] = parity.symbol
        self._recover(st, base, now)

    def _recover(self, st: _Stream, base: int, now: float) -> None:
        block = st.blocks.get(base)
        if block is None or block.done or not block.parity:
            return
        data = {
            r: fec_code.symbol_of(st.packets[base + r])
            for r in range(block.k)
            if base + r in st.packets
        }
        have = sum(1 for r in range(block.k) if base + r in st.seen)
        if have == block.k:
            block.done = True
            return
        if have != len(data):
            return  # part of the block left with a completed frame: nothing left to rebuild
        rebuilt = fec_code.recover(block.k, block.m, data, block.parity)
        if rebuilt is None:
            return
        block.done = True
        for r, symbol in rebuilt.items():
            packet = fec_code.packet_of(symbol, (base + r) & 0xFFFF, st.ssrcs.media)
            self._media(st, packet, now, "fec")

    def _prune(self, st: _Stream) -> None:
        horizon = st.highest - 8192
        while len(st.blocks) > 512:  # the oldest first (seconds past any deadline)
            base = next(iter(st.blocks))
            block = st.blocks.pop(base)
            for r in range(block.k):
                st.block_of.pop(base + r, None)
        if len(st.seen) > 16384:
            st.seen = {s for s in st.seen if s >= horizon}
            st.repaired = {s for s in st.repaired if s >= horizon}
            st.packets = {s: p for s, p in st.packets.items() if s >= horizon}
            st.floor = horizon

    def on_rtcp(self, data: bytes, addr: Any, now: float) -> None:
        """One datagram from the RTCP socket."""
        if self.srtp is not None:
            if self.stream is None:
                if len(self._pending_rtcp) < 8:
                    self._pending_rtcp.append((data, addr))
                return
            plain = self.srtp.unprotect_rtcp(data)
            if plain is None:
                return
        else:
            plain = data
        try:
            packets = rtcp.parse_compound(plain)
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
            return
        st = self.stream
        if st is None:
            return
        for p in packets:
            # authenticated under the live salt's keys and new (SRTCP's replay window)
            if isinstance(p, rtcp.SenderReport) and p.ssrc == st.ssrcs.media:
                st.reception.last_sr_ntp = p.ntp
                st.reception.last_sr_arrival = now
                st.clock.update(p.ntp, p.rtp_timestamp)
                self.peer_rtcp = addr
            elif isinstance(p, rtcp.ReceiverReport) and p.ssrc == st.ssrcs.media:
                self.peer_rtcp = addr  # an Opus sender before its first frame
            elif isinstance(p, rtcp.Bye) and st.ssrcs.media in p.ssrcs:
                self.bye = True

    # --- output ------------------------------------------------------------------------

    def poll(self, now: float) -> list[bytes]:
        """Due feedback (NACK, PLI, RR) for the RTCP socket; hands the frames that leave
        the jitter buffer to ``on_frame`` and counts them."""
        self.frame_completed = False
        st = self.stream
        if st is None:
            return []
        out: list[rtcp.RtcpPacket] = []
        if self.config.nack:
            if now - st.last_arrival > self.config.tail_wait:
                self._tail(st, now)
            lost = st.nack.due(now, lambda ready: self._needed(st, ready))
            for i in range(0, len(lost), 64):
                out.append(
                    rtcp.Nack(
                        st.ssrcs.feedback, st.ssrcs.media, [s & 0xFFFF for s in lost[i : i + 64]]
                    )
                )
        for frame, fate in st.jitter.pop(now):
            self._deliver(st, frame, fate)
            if fate == "lost" and now - self._last_pli > 0.1:
                self._last_pli = now
                out.append(rtcp.PictureLossIndication(st.ssrcs.feedback, st.ssrcs.media))
                self.counts["plis_sent"] += 1
        if now >= self._next_report:
            self._next_report = now + self.config.report_interval
            out.append(
                rtcp.ReceiverReport(st.ssrcs.feedback, [st.reception.report(st.ssrcs.media, now)])
            )
        return self._feedback(out)

    def key_frame_request(self, now: float) -> list[bytes]:
        """A PLI now (a physician asked for a key frame), for the RTCP socket; empty
        before the stream is known or while there is no path to the sender yet."""
        st = self.stream
        if st is None:
            return []
        self._last_pli = now
        self.counts["plis_sent"] += 1
        return self._feedback([rtcp.PictureLossIndication(st.ssrcs.feedback, st.ssrcs.media)])

    def _feedback(self, out: list[rtcp.RtcpPacket]) -> list[bytes]:
        if not out:
            return []
        if self.peer_rtcp is None or (self.srtp is not None and not self.srtp.ready):
            self.counts["feedback_without_path"] += len(out)
            return []
        data = rtcp.serialize_compound(out)
        self.counts["rtcp_sent"] += 1
        return [self.srtp.protect_rtcp(data) if self.srtp is not None else data]

    def _tail(self, st: _Stream, now: float) -> None:
        """The stream went quiet: fragments past the highest sequence number of frames still
        open were lost at the end of a burst (no later packet revealed the gap)."""
        for frame in st.jitter.frames.values():
            if frame.completed is None:
                for s in frame.missing():
                    if s > st.highest:
                        st.nack.add(s, now - st.nack.hold, frame.first_arrival + st.jitter.deadline)

    def _needed(self, st: _Stream, ready: list[int]) -> list[int]:
        """Of the due missing packets, those FEC cannot rebuild: per known block, as many
        as it still lacks (the first ones) on a first request and all of them on a retry;
        packets of unknown blocks all."""
        out: list[int] = []
        by_block: dict[int, list[int]] = {}
        for s in ready:
            base = st.block_of.get(s)
            if base is None:
                out.append(s)
            else:
                by_block.setdefault(base, []).append(s)
        for base, seqs in by_block.items():
            block = st.blocks[base]
            have = sum(1 for r in range(block.k) if base + r in st.seen) + len(block.parity)
            need = max(0, block.k - have)
            if need and any(st.nack.missing[s].tries for s in seqs):
                need = len(seqs)  # a retry: ask for all, one burst must not kill them all
            out.extend(seqs[:need])
        return sorted(out)

    @property
    def busy(self) -> bool:
        """Whether :meth:`poll` has work within :data:`BUSY_POLL_S`: frames open in the
        jitter buffer (or a late one to hand out) or missing packets to NACK. An idle
        session needs a poll only for its next receiver report; a packet that makes it
        busy again should bring the next poll forward (the asyncio shell does)."""
        st = self.stream
        return st is not None and (st.jitter.pending or bool(st.nack.missing))

    def next_wakeup(self, now: float) -> float:
        """When :meth:`poll` should run next: every :data:`BUSY_POLL_S` while frames are
        open or packets missing (:attr:`busy`), else at the next receiver report."""
        times = [self._next_report]
        if self.busy:
            times.append(now + BUSY_POLL_S)
        if self.stream is not None:
            due = self.stream.nack.next_due()
            if due is not None:
                times.append(due)
        return max(now, min(times))

    def _close(self, st: _Stream, now: float) -> None:
        for frame, fate in st.jitter.pop(now, flush=True):
            self._deliver(st, frame, fate)
        self._totals.update(self._figures(st))
        self._jitter = st.reception.jitter
        self._rtt = st.nack.rtt if self.counts["packets_rtx"] else None
        following = st.jitter.next_number
        if following is not None:
            self._origin = following  # a reconnect carries on from here

    @staticmethod
    def _figures(st: _Stream) -> Counter[str]:
        js = st.jitter.stats
        expected = st.highest - st.base + 1 if st.base >= 0 else 0
        return Counter(
            {
                "frames_complete": js.complete,
                "frames_late": js.late,
                "frames_lost": js.lost,
                "frames_skipped": js.gaps,
                "packets_expected": expected,
                "packets_lost_before_repair": expected - st.originals,
                "packets_lost_after_repair": expected - st.unique,
            }
        )

    def delivery(self) -> dict[str, int]:
        """What the ``on_frame`` side saw: frames handed out, frame numbers the sender
        skipped (gaps at the source, not lost), consumer exceptions."""
        skipped = self._totals["frames_skipped"]
        if self.stream is not None:
            skipped += self.stream.jitter.stats.gaps
        return {
            "frames_delivered": self.counts["frames_delivered"],
            "frames_skipped": skipped,
            "consumer_errors": self.counts["consumer_errors"],
        }

    def finish(self, now: float) -> dict[str, Any]:
        """End of the stream: flush the jitter buffer (complete frames still held go to
        ``on_frame``) and return the statistics (:meth:`stats`)."""
        if self.stream is not None:
            self._close(self.stream, now)
            self.stream = None
        return self.stats()

    def stats(self) -> dict[str, Any]:
        """The statistics so far (frames still in the jitter buffer are not yet counted).

        Returns
        -------
        dict
            ``frames_complete``, ``frames_late``, ``frames_lost``,
            ``packets_lost_before_repair``, ``packets_lost_after_repair``,
            ``packets_expected`` ..., latencies in ms, ``dropped`` by reason.
        """
        t = self._totals.copy()
        jitter, rtt = self._jitter, self._rtt
        st = self.stream
        if st is not None:
            t.update(self._figures(st))
            jitter = st.reception.jitter
            rtt = st.nack.rtt if self.counts["packets_rtx"] else None

        def pct(q: float) -> float | None:
            value = self.latency.quantile(q)
            return None if value is None else round(value * 1000, 2)

        c = self.counts
        return {
            "frames_complete": t["frames_complete"],
            "frames_late": t["frames_late"],
            "frames_lost": t["frames_lost"],
            "packets_lost_before_repair": t["packets_lost_before_repair"],
            "packets_lost_after_repair": t["packets_lost_after_repair"],
            "packets_expected": t["packets_expected"],
            "packets_received": c["packets_original"],
            "packets_recovered_fec": c["packets_fec"],
            "packets_recovered_rtx": c["packets_rtx"],
            "fec_received": c["fec_received"],
            "rtx_received": c["rtx_received"],
            "duplicates": c["duplicates"],
            "late_originals": c["late_originals"],
            "plis_sent": c["plis_sent"],
            "address_changes": c["address_changes"],
            "jitter_ms": round(jitter * 1000 / self.config.clock_hz, 2),
            "rtt_ms": round(rtt * 1000, 1) if rtt is not None else None,
            "latency_ms_p50": pct(0.5),
            "latency_ms_p99": pct(0.99),
            "dropped": dict(self.dropped + (self.srtp.dropped if self.srtp else Counter())),
        }
