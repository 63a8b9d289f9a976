"""Envelope encryption of stored objects with AES-256-GCM (``cryptography``'s AEAD).

Each object gets a fresh 32-byte data key; the data key encrypts the plaintext and is itself
wrapped by the key-encryption key (``keys/kek.key``). Object format (bytes)::

    b"TMO1"
    | wrapped-key length    u16, big-endian (60)
    | wrapped key           wrap nonce (12, random) | AES-GCM(KEK, data key) | tag (16)
    | nonce                 12, random
    | ciphertext | tag (16) AES-GCM(data key, plaintext)

Both encryptions take the same associated data, which binds the object to its place:
``b"TMO1" | u16 len | object_id (UTF-8) | u16 len | visit_id (UTF-8)``. An object copied under
another id or visit, or altered in any bit, fails to open. Nothing here beyond this
composition of the library's AEAD.
"""

from __future__ import annotations

import hashlib
import os
import struct

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM

from file_server.storage.base import IntegrityError

MAGIC = b"TMO1"
KEY_BYTES = 32
NONCE_BYTES = 12
TAG_BYTES = 16
WRAPPED_KEY_BYTES = NONCE_BYTES + KEY_BYTES + TAG_BYTES
_U16 = struct.Struct(">H")
HEADER_BYTES = len(MAGIC) + _U16.size
OVERHEAD_BYTES = HEADER_BYTES + WRAPPED_KEY_BYTES + NONCE_BYTES + TAG_BYTES
"""Sealed size minus plaintext size, in bytes (94)."""


def _field(value: str, name: str) -> bytes:
    raw = value.encode("utf-8")
    if len(raw) > 0xFFFF:
        raise ValueError(f"{name} is longer than 65535 bytes")
    return _U16.pack(len(raw)) + raw


def _associated_data(object_id: str, visit_id: str) -> bytes:
    return MAGIC + _field(object_id, "object_id") + _field(visit_id, "visit_id")


def _check_kek(kek: bytes) -> AESGCM:
    if len(kek) != KEY_BYTES:
        raise ValueError(f"the KEK must be {KEY_BYTES} bytes, not {len(kek)}")
    return AESGCM(kek)


def seal_object(kek: bytes, object_id: str, visit_id: str, plaintext: bytes) -> bytes:
    """Encrypt ``plaintext`` under a fresh data key wrapped by ``kek``.

    Parameters
    ----------
    kek : bytes
        The 32-byte key-encryption key.
    object_id, visit_id : str
        Bound as associated data: :func:`open_object` needs the same values.
    plaintext : bytes
        The object's content (any length, including 0).

    Returns
    -------
    bytes
        The sealed object, ``len(plaintext) + OVERHEAD_BYTES`` bytes.
    """
    wrapper = _check_kek(kek)
    aad = _associated_data(object_id, visit_id)
    data_key = AESGCM.generate_key(bit_length=KEY_BYTES * 8)
    wrap_nonce = os.urandom(NONCE_BYTES)
    wrapped = wrap_nonce + wrapper.encrypt(wrap_nonce, data_key, aad)
    nonce = os.urandom(NONCE_BYTES)
    body = AESGCM(data_key).encrypt(nonce, plaintext, aad)
    return b"".join((MAGIC, _U16.pack(len(wrapped)), wrapped, nonce, body))


def open_object(kek: bytes, object_id: str, visit_id: str, data: bytes) -> bytes:
    """Decrypt an object made by :func:`seal_object`.

    Raises
    ------
    IntegrityError
        If the object is truncated, of an unknown format, or fails authentication (wrong
        KEK, another object id or visit, or altered).
    ValueError
        If ``kek`` is not 32 bytes.
    """
    wrapper = _check_kek(kek)
    if len(data) < OVERHEAD_BYTES:
        raise IntegrityError(f"sealed object is truncated ({len(data)} bytes)")
    if data[: len(MAGIC)] != MAGIC:
        raise IntegrityError("sealed object has an unknown format (bad magic)")
    (wrapped_len,) = _U16.unpack_from(data, len(MAGIC))
    if wrapped_len != WRAPPED_KEY_BYTES:
        raise IntegrityError(
            f"sealed object has an unknown format (wrapped key of {wrapped_len} bytes)"
        )
    aad = _associated_data(object_id, visit_id)
    view = memoryview(data)
    wrapped = view[HEADER_BYTES : HEADER_BYTES + WRAPPED_KEY_BYTES]
    nonce_at = HEADER_BYTES + WRAPPED_KEY_BYTES
    try:
        data_key = wrapper.decrypt(wrapped[:NONCE_BYTES], wrapped[NONCE_BYTES:], aad)
        return AESGCM(data_key).decrypt(
            view[nonce_at : nonce_at + NONCE_BYTES], view[nonce_at + NONCE_BYTES :], aad
        )
    except InvalidTag as exc:
        raise IntegrityError(
            "sealed object failed authentication (wrong key, object id or visit, or altered)"
        ) from exc


def sha256_hex(data: bytes) -> str:
    """The SHA-256 of ``data`` as 64 lowercase hex digits."""
    return hashlib.sha256(data).hexdigest()
