"""SRTP and SRTCP (RFC 3711) through libsrtp (pylibsrtp), keyed from the device key.

The seed's "pre-authentication with authorization-key pre-distribution", made concrete:

- every robot is enrolled with a 32-byte **device key** ``K`` (the server keeps a copy);
- a session starts with a fresh random 8-byte **salt**; the SRTP master key and salt of
  ``(salt, epoch, direction)`` are ``HKDF-SHA256(K, salt, "telemed/srtp/v1" | profile |
  direction | epoch)``; the three SSRCs of the session (media, RTX, FEC) are derived the same
  way, so a packet of any other SSRC, even one that authenticates, is dropped;
- the **key id** ``salt | epoch`` (10 bytes) travels in the clear in every SRTP packet as a
  one-byte RTP header extension (:data:`KEY_ID_EXTENSION`), covered by the packet's
  authentication tag; a receiver derives the keys of a key id it has not seen, and a packet
  that fails authentication never changes its state;
- the sender **rekeys** by moving to the next epoch on a schedule; a reconnect starts a new
  salt. Nothing needs a handshake, so a robot that changes access point (a new address)
  carries on: its packets still authenticate, and the receiver answers the new address.

What a receiver accepts (issue 13):

- keys are cached only once a packet authenticated under them, so a forged key id evicts
  nothing; the contexts (and replay windows) of the live salt's newest epoch and the
  :data:`KEEP_EPOCHS` before it are kept, older epochs refused without a derivation;
- the **live salt** is the announced one (``salt=``), or else the newest authenticated one:
  a salt never seen before that authenticates replaces it (a reconnect), and the replaced
  salt is retired, never accepted again;
- new key ids are derived at most :data:`DERIVE_RATE` a second per source host (the live
  salt's next epoch excepted), the rest dropped as ``srtp-key-limit``.

Sending: one outbound context per key id for its lifetime (a fresh one would restart the
SRTP/SRTCP index under a used key), never back to an older epoch, and the epoch never wraps:
at :data:`LAST_EPOCH` the sender stops rekeying and needs a new session (a new salt).

SRTCP packets carry no header extension; they are tried against the live salt's key ids,
newest first.
The default profile is AES-128-GCM (RFC 7714); AES_CM_128_HMAC_SHA1_80 is offered for
receivers that know only that (FFmpeg).
"""

from __future__ import annotations

import os
import struct
import time
from collections import Counter
from collections.abc import Hashable
from dataclasses import dataclass

import pylibsrtp
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from shared.protocol.errors import MalformedPacket
from shared.protocol.rtp import peek_header

#: The RTP header extension id (RFC 8285 one-byte form) of the key id.
KEY_ID_EXTENSION = 1
KEY_ID_SIZE = 10
DEVICE_KEY_SIZE = 32

PROFILES = {
    "aes-128-gcm": (pylibsrtp.Policy.SRTP_PROFILE_AEAD_AES_128_GCM, 16, 12),
    "aes-cm-128-hmac-sha1-80": (pylibsrtp.Policy.SRTP_PROFILE_AES128_CM_SHA1_80, 16, 14),
}
#: Epochs older than the newest one of a salt that are still accepted (packets in flight
#: across a rekey); their contexts are kept, older ones refused without a key derivation.
KEEP_EPOCHS = 3
#: The last epoch of a salt: the sender never rekeys past it (the epoch never wraps: a
#: wrapped epoch would bring back the keys of epoch 0); a new salt (a new session) follows.
LAST_EPOCH = 0xFFFF
#: From this epoch on the sender asks for a new session (:attr:`SrtpEndpoint.exhausted`).
EPOCH_MARGIN = 256
#: New key ids a source host may have derived: a token bucket per host (any port) of this
#: many a second, up to a burst (a real sender needs one per rekey and one per session).
#: A derivation costs about seven failed tags; forged key ids past it are dropped unchecked.
DERIVE_RATE = 2.0
DERIVE_BURST = 4.0
#: Hosts with a bucket (the least recently seen are forgotten first).
DERIVE_SOURCES = 4096
#: Contexts kept for key ids that no packet authenticated under yet.
UNVERIFIED_KEYS = 8
#: Directions: media from the robot ("sender") and feedback from the server ("receiver").
SENDER, RECEIVER = "sender", "receiver"

_ERRORS = {
    "authentication failure": "srtp-auth",
    "replay check failed (bad index)": "srtp-replay",
    "replay check failed (index too old)": "srtp-replay",
    "packet index is too old to consider": "srtp-replay",
}


def _hkdf(device_key: bytes, salt: bytes, info: bytes, size: int) -> bytes:
    return HKDF(algorithm=hashes.SHA256(), length=size, salt=salt, info=info).derive(device_key)


def check_device_key(device_key: bytes) -> bytes:
    """The device key, checked for length."""
    if len(device_key) != DEVICE_KEY_SIZE:
        raise ValueError(f"a device key is {DEVICE_KEY_SIZE} bytes, this one {len(device_key)}")
    return device_key


@dataclass(frozen=True, slots=True)
class SessionSsrcs:
    """The SSRCs of one session, derived from the device key and the salt."""

    media: int
    rtx: int
    fec: int
    feedback: int


def session_ssrcs(device_key: bytes, salt: bytes) -> SessionSsrcs:
    """SSRCs (media, RTX, FEC, the receiver's feedback) of the session of ``salt``."""
    raw = _hkdf(device_key, salt, b"telemed/ssrc/v1", 16)
    return SessionSsrcs(*struct.unpack("!IIII", raw))


def master_key(device_key: bytes, salt: bytes, epoch: int, direction: str, profile: str) -> bytes:
    """SRTP master key || master salt for one key id and direction."""
    _, key_len, salt_len = PROFILES[profile]
    info = f"telemed/srtp/v1/{profile}/{direction}/".encode() + struct.pack("!H", epoch)
    return _hkdf(device_key, salt, info, key_len + salt_len)


def key_id(salt: bytes, epoch: int) -> bytes:
    """The 10-byte key id carried in :data:`KEY_ID_EXTENSION`."""
    if not 0 <= epoch <= LAST_EPOCH:
        raise ValueError(f"an epoch is 16 bits, not {epoch}")
    return salt + struct.pack("!H", epoch)


def split_key_id(value: bytes) -> tuple[bytes, int]:
    """(salt, epoch) of a key id."""
    if len(value) != KEY_ID_SIZE:
        raise MalformedPacket("srtp-key-id", f"key id of {len(value)} bytes, expected 10")
    return value[:8], struct.unpack("!H", value[8:])[0]


def _session(material: bytes, profile: str, inbound: bool) -> pylibsrtp.Session:
    policy = pylibsrtp.Policy(
        key=material,
        ssrc_type=pylibsrtp.Policy.SSRC_ANY_INBOUND
        if inbound
        else pylibsrtp.Policy.SSRC_ANY_OUTBOUND,
        srtp_profile=PROFILES[profile][0],
    )
    policy.window_size = 1024
    return pylibsrtp.Session(policy)


class _TokenBuckets:
    """One token bucket per source host, the most recently used kept."""

    def __init__(self, rate: float, burst: float, size: int) -> None:
        self.rate, self.burst, self.size = rate, burst, size
        self._state: dict[Hashable, tuple[float, float]] = {}

    def take(self, source: Hashable, now: float) -> bool:
        tokens, last = self._state.pop(source, (self.burst, now))
        tokens = min(self.burst, tokens + max(0.0, now - last) * self.rate)
        taken = tokens >= 1.0
        self._state[source] = (tokens - 1.0 if taken else tokens, now)
        if len(self._state) > self.size:
            del self._state[next(iter(self._state))]
        return taken


def _host(source: object) -> Hashable:
    """A datagram's source host: ``(host, port, ...)`` -> ``host`` (a bucket per host)."""
    if isinstance(source, tuple) and source:
        return source[0]  # type: ignore[no-any-return]
    return source if isinstance(source, Hashable) else repr(source)


def _reason(exc: pylibsrtp.Error) -> str:
    return _ERRORS.get(str(exc), "srtp-error")


class EpochsExhausted(RuntimeError):
    """The salt's last epoch is in use: no further rekey, a new session (salt) is needed."""


class SrtpEndpoint:
    """Protects what one side sends and checks what it receives.

    Parameters
    ----------
    device_key : bytes
        The 32-byte pre-shared device key.
    direction : str
        :data:`SENDER` (the robot: it picks the salt and epochs) or :data:`RECEIVER`.
    profile : str
        A key of :data:`PROFILES`.
    salt : bytes, optional
        The sender's session salt (random when omitted). For a receiver, the one salt it
        accepts (announced on the control channel); without it the first authenticated
        salt is the live one, and an authenticated salt never seen before replaces it (a
        reconnect): the replaced salt is retired and never accepted again.

    Attributes
    ----------
    dropped : collections.Counter
        Refused packets by reason: ``srtp-auth``, ``srtp-replay``, ``srtp-key-id``
        (malformed or missing), ``srtp-old-key`` (an epoch no longer accepted),
        ``srtp-retired-salt`` (a session a reconnect replaced), ``unexpected-salt`` (not
        the announced one), ``srtp-key-limit`` (derivations paced) ...
    retired : set of bytes
        Receiver: the salts replaced by a reconnect (only authenticated salts enter it).
    """

    def __init__(
        self,
        device_key: bytes,
        direction: str,
        profile: str = "aes-128-gcm",
        salt: bytes | None = None,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"unknown SRTP profile {profile!r}: one of {', '.join(PROFILES)}")
        self.device_key = check_device_key(device_key)
        self.direction = direction
        self.peer = RECEIVER if direction == SENDER else SENDER
        self.profile = profile
        self.dropped: Counter[str] = Counter()
        self.salt: bytes | None = None
        self.epoch = 0
        self._out: pylibsrtp.Session | None = None
        #: Outbound contexts by key id, each created once and kept while it may be used:
        #: a fresh context restarts the SRTP/SRTCP index, so a key id is never keyed twice.
        self._outbound: dict[tuple[bytes, int], pylibsrtp.Session] = {}
        #: The newest epoch sent under, per salt: sending never goes back to an older one.
        self._sent_epoch: dict[bytes, int] = {}
        #: Inbound contexts by key id, cached only once a packet authenticated under them
        #: (a forged key id cannot evict a real one) and kept, with their replay windows,
        #: while their key id may be accepted: the live salt's newest epochs.
        self._in: dict[tuple[bytes, int], pylibsrtp.Session] = {}
        self._derivations = _TokenBuckets(DERIVE_RATE, DERIVE_BURST, DERIVE_SOURCES)
        #: Contexts derived for key ids no packet authenticated under yet, the most
        #: recently claimed last: never the cache, so they can evict only each other.
        self._unverified: dict[tuple[bytes, int], pylibsrtp.Session] = {}
        #: Receiver: the one salt accepted (announced), or None (a new salt may replace).
        self.fixed_salt = salt if direction == RECEIVER else None
        #: Receiver: salts replaced by a newer session; never accepted again.
        self.retired: set[bytes] = set()
        if direction == SENDER:
            self.rekey(salt or os.urandom(8), 0)
        elif salt is not None:
            self.rekey(salt, 0)  # SRs may come first; feedback needs no RTP first

    @property
    def ready(self) -> bool:
        """Whether outbound keys exist (a receiver needs one authenticated packet first)."""
        return self._out is not None

    @property
    def current_key_id(self) -> bytes:
        if self.salt is None:
            raise RuntimeError("no key id yet")
        return key_id(self.salt, self.epoch)

    def rekey(self, salt: bytes, epoch: int) -> None:
        """Switch the outbound keys to ``(salt, epoch)``.

        Raises
        ------
        ValueError
            For an epoch older than one already sent under with this salt (its context is
            gone, and a new one would start the SRTP/SRTCP index again under a used key),
            or a retired salt.
        """
        if salt in self.retired or not self._may_send_under(salt, epoch):
            raise ValueError(f"epoch {epoch} of this salt is spent: sending never goes back")
        ident = (salt, epoch)
        session = self._outbound.get(ident)
        if session is None:
            material = master_key(self.device_key, salt, epoch, self.direction, self.profile)
            session = self._outbound[ident] = _session(material, self.profile, inbound=False)
            for old in [k for k in self._outbound if k[0] == salt and k[1] < epoch]:
                del self._outbound[old]  # never used again (the epoch only moves forward)
            self._sent_epoch[salt] = epoch
        self.salt, self.epoch, self._out = salt, epoch, session
        if self.direction == SENDER:
            self._inbound(salt, self.epoch)  # the feedback of this key id

    def _may_send_under(self, salt: bytes, epoch: int) -> bool:
        if not 0 <= epoch <= LAST_EPOCH:
            raise ValueError(f"an epoch is 16 bits, not {epoch}")
        return epoch >= self._sent_epoch.get(salt, -1)

    @property
    def exhausted(self) -> bool:
        """Whether the salt nears its last epoch: the caller should start a new session
        (a new salt); past :data:`LAST_EPOCH` :meth:`next_epoch` refuses."""
        return self.epoch >= LAST_EPOCH - EPOCH_MARGIN

    def next_epoch(self) -> None:
        """Scheduled rekey (sender): the next epoch of the same salt.

        Raises
        ------
        EpochsExhausted
            At :data:`LAST_EPOCH`: the epoch never wraps; the keys stay as they are (still
            safe to send under: SRTP's index has 48 bits) until a new session replaces them.
        """
        if self.salt is None:
            raise RuntimeError("no session salt")
        if self.epoch >= LAST_EPOCH:
            raise EpochsExhausted(f"epoch {self.epoch:#x} is the last of this salt")
        self.rekey(self.salt, self.epoch + 1)

    def _derive_inbound(self, salt: bytes, epoch: int) -> pylibsrtp.Session:
        material = master_key(self.device_key, salt, epoch, self.peer, self.profile)
        return _session(material, self.profile, inbound=True)

    def _inbound(self, salt: bytes, epoch: int) -> pylibsrtp.Session:
        """The inbound context of one of our own key ids (the feedback of what we send)."""
        session = self._in.get((salt, epoch))
        if session is None:
            session = self._in[(salt, epoch)] = self._derive_inbound(salt, epoch)
            self._prune_inbound(salt)
        return session

    def _prune_inbound(self, salt: bytes) -> None:
        """Drop the contexts of epochs too old to be accepted any more (their packets are
        refused from then on, so no replay window is lost while its key id may pass)."""
        floor = max(e for s, e in self._in if s == salt) - KEEP_EPOCHS
        for ident in [k for k in self._in if k[0] == salt and k[1] < floor]:
            del self._in[ident]

    def _next_key_id(self) -> tuple[bytes, int] | None:
        """The key id of the live salt's next epoch (none before one is accepted)."""
        epochs = [e for s, e in self._in if s == self.salt]
        if self.salt is None or not epochs or max(epochs) >= LAST_EPOCH:
            return None
        return self.salt, max(epochs) + 1

    def _too_old(self, salt: bytes, epoch: int) -> bool:
        epochs = [e for s, e in self._in if s == salt]
        return bool(epochs) and epoch < max(epochs) - KEEP_EPOCHS

    def protect(self, packet: bytes) -> bytes:
        """SRTP-protect a serialized RTP packet (it must carry the current key id)."""
        assert self._out is not None
        return self._out.protect(packet)

    def protect_rtcp(self, packet: bytes) -> bytes:
        assert self._out is not None
        return self._out.protect_rtcp(packet)

    def unprotect(
        self, data: bytes, now: float | None = None, source: object = None
    ) -> tuple[bytes, bytes, int] | None:
        """Check and decrypt an SRTP packet.

        Parameters
        ----------
        data : bytes
            The datagram.
        now : float, optional
            The time, seconds (the monotonic clock when omitted): paces the key
            derivations a source may cause.
        source : optional
            Its source address (``(host, port)``): new key ids are derived for a host at
            most :data:`DERIVE_RATE` a second (burst :data:`DERIVE_BURST`), the others
            dropped as ``srtp-key-limit`` before any cryptography.

        Returns
        -------
        (bytes, bytes, int) or None
            The plain RTP packet, its salt and epoch; ``None`` (counted in :attr:`dropped`)
            when it is malformed, carries no key id, fails authentication or is a replay.
        """
        try:
            _, ext = peek_header(data)
            raw = ext.get(KEY_ID_EXTENSION)
            if raw is None:
                raise MalformedPacket("srtp-key-id", "SRTP packet without a key id")
            salt, epoch = split_key_id(raw)
        except MalformedPacket as exc:
            self.dropped[exc.reason] += 1
            return None
        if salt in self.retired:  # an earlier session: never again, whatever it carries
            self.dropped["srtp-retired-salt"] += 1
            return None
        if self.fixed_salt is not None and salt != self.fixed_salt:
            self.dropped["unexpected-salt"] += 1
            return None
        ident = (salt, epoch)
        session = self._in.get(ident)
        known = session is not None
        if session is None:
            if self._too_old(salt, epoch):  # its keys (and replay window) are gone
                self.dropped["srtp-old-key"] += 1
                return None
            session = self._unverified.pop(ident, None)
            if session is None:
                # The live salt's next epoch (the sender's next rekey) is never paced: a
                # flood from the robot's own address must not hold its rekey back.
                if ident != self._next_key_id():
                    when = time.monotonic() if now is None else now
                    if not self._derivations.take(_host(source), when):
                        self.dropped["srtp-key-limit"] += 1
                        return None
                session = self._derive_inbound(salt, epoch)
            # Kept aside (not in the cache) until a packet authenticates under it: copies of
            # a key id cost a tag check, not a derivation, and evict only each other. A
            # failed tag leaves a libsrtp context as it was (fresh until a packet passes).
            self._unverified[ident] = session
            while len(self._unverified) > UNVERIFIED_KEYS:
                del self._unverified[next(iter(self._unverified))]
        try:
            plain = session.unprotect(data)
        except pylibsrtp.Error as exc:
            self.dropped[_reason(exc)] += 1
            return None
        if not known:  # authenticated: now it may be cached
            if self.direction == RECEIVER and self.salt is not None and salt != self.salt:
                self._retire(self.salt)  # authenticated and new: a reconnect
            self._in[ident] = session
            self._unverified.pop(ident, None)
            self._prune_inbound(salt)
        if self.direction == RECEIVER:
            if (self.salt, self.epoch) != (salt, epoch) and self._may_send_under(salt, epoch):
                self.rekey(salt, epoch)  # answer with the keys of the newest key id seen
        return plain, salt, epoch

    def _retire(self, salt: bytes) -> None:
        """A newer session replaced ``salt``: its keys go, and it is refused from now on."""
        self.retired.add(salt)
        for ident in [k for k in self._unverified if k[0] == salt]:
            del self._unverified[ident]
        for ident in [k for k in self._in if k[0] == salt]:
            del self._in[ident]
        for ident in [k for k in self._outbound if k[0] == salt]:
            del self._outbound[ident]

    def unprotect_rtcp(self, data: bytes) -> bytes | None:
        """Check and decrypt an SRTCP packet against the known key ids of the live salt,
        newest first (SRTCP carries no key id)."""
        if self.salt is None:
            self.dropped["srtp-no-key"] += 1
            return None
        if not any(k[0] == self.salt for k in self._in):
            self._inbound(self.salt, self.epoch)
        reasons = []
        for ident in sorted((k for k in self._in if k[0] == self.salt), key=lambda k: -k[1]):
            try:
                plain = self._in[ident].unprotect_rtcp(data)
            except pylibsrtp.Error as exc:
                reasons.append(_reason(exc))
                continue
            return plain
        # a replay under one key id is the news; the other key ids' failures are expected
        reason = "srtp-replay" if "srtp-replay" in reasons else (reasons or ["srtp-no-key"])[0]
        self.dropped[reason] += 1
        return None
