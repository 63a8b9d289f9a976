"""Envelope encryption at rest with AES-256-GCM (``cryptography``'s AEAD).

Sealed format (bytes)::

    b"TMS1" | nonce (12 bytes, random) | ciphertext || tag (16 bytes)

``context`` is bound as associated data (e.g. ``b"robot-device-key:<robot id>"``), so a
sealed value copied onto another record does not open.
"""

from __future__ import annotations

import os

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

MAGIC = b"TMS1"
NONCE_BYTES = 12
TAG_BYTES = 16


class SealError(ValueError):
    """A sealed value is malformed, was tampered with, or belongs to another context/key."""


def seal(kek: bytes, plaintext: bytes, context: bytes) -> bytes:
    """Encrypt and authenticate ``plaintext`` under the 32-byte ``kek``."""
    nonce = os.urandom(NONCE_BYTES)
    return MAGIC + nonce + AESGCM(kek).encrypt(nonce, plaintext, context)


def unseal(kek: bytes, sealed: bytes, context: bytes) -> bytes:
    """Decrypt a value made by :func:`seal`; raise :class:`SealError` on any defect."""
    if len(sealed) < len(MAGIC) + NONCE_BYTES + TAG_BYTES:
        raise SealError("sealed value is truncated")
    if not sealed.startswith(MAGIC):
        raise SealError("sealed value has an unknown format")
    nonce = sealed[len(MAGIC) : len(MAGIC) + NONCE_BYTES]
    try:
        return AESGCM(kek).decrypt(nonce, sealed[len(MAGIC) + NONCE_BYTES :], context)
    except InvalidTag as exc:
        raise SealError(
            "sealed value failed authentication (wrong key, context or tampered)"
        ) from exc
