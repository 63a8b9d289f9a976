"""Envelope encryption of stored objects."""

from __future__ import annotations

import hashlib
import os
import struct

import pytest

from file_server.storage.base import IntegrityError
from file_server.storage.sealing import (
    HEADER_BYTES,
    MAGIC,
    OVERHEAD_BYTES,
    WRAPPED_KEY_BYTES,
    open_object,
    seal_object,
    sha256_hex,
)

KEK = bytes(range(32))
OID, VISIT = "3f0c9d2e-0000-4000-8000-000000000001", "visit-42"


@pytest.mark.parametrize("size", [0, 1, 15, 16, 17, 4096, 1 << 20])
def test_round_trip(size: int) -> None:
    plaintext = os.urandom(size)
    sealed = seal_object(KEK, OID, VISIT, plaintext)
    assert len(sealed) == size + OVERHEAD_BYTES
    assert sealed.startswith(MAGIC)
    assert struct.unpack_from(">H", sealed, 4) == (WRAPPED_KEY_BYTES,)
    assert open_object(KEK, OID, VISIT, sealed) == plaintext


def test_every_flipped_bit_is_detected() -> None:
    sealed = seal_object(KEK, OID, VISIT, b"access unit bytes")
    for i in range(len(sealed) * 8):
        damaged = bytearray(sealed)
        damaged[i // 8] ^= 1 << (i % 8)
        with pytest.raises(IntegrityError):
            open_object(KEK, OID, VISIT, bytes(damaged))


@pytest.mark.parametrize(
    ("kek", "object_id", "visit_id"),
    [
        (KEK, "3f0c9d2e-0000-4000-8000-000000000002", VISIT),
        (KEK, OID, "visit-43"),
        (KEK, VISIT, OID),  # swapped
        (bytes(32), OID, VISIT),
    ],
    ids=["other-object", "other-visit", "swapped", "other-kek"],
)
def test_opened_elsewhere_fails(kek: bytes, object_id: str, visit_id: str) -> None:
    sealed = seal_object(KEK, OID, VISIT, b"frame")
    with pytest.raises(IntegrityError, match="failed authentication"):
        open_object(kek, object_id, visit_id, sealed)


def test_associated_data_is_unambiguous() -> None:
    sealed = seal_object(KEK, "ab", "c", b"frame")
    with pytest.raises(IntegrityError):
        open_object(KEK, "a", "bc", sealed)


def test_each_seal_has_a_fresh_data_key() -> None:
    a = seal_object(KEK, OID, VISIT, b"same plaintext")
    b = seal_object(KEK, OID, VISIT, b"same plaintext")
    assert a != b
    wrapped = slice(HEADER_BYTES, HEADER_BYTES + WRAPPED_KEY_BYTES)
    assert a[wrapped] != b[wrapped]
    assert a[HEADER_BYTES + WRAPPED_KEY_BYTES :] != b[HEADER_BYTES + WRAPPED_KEY_BYTES :]


def test_defects_have_clear_messages() -> None:
    sealed = seal_object(KEK, OID, VISIT, b"frame")
    with pytest.raises(IntegrityError, match="truncated"):
        open_object(KEK, OID, VISIT, sealed[: OVERHEAD_BYTES - 1])
    with pytest.raises(IntegrityError, match="truncated"):
        open_object(KEK, OID, VISIT, b"")
    with pytest.raises(IntegrityError, match="unknown format"):
        open_object(KEK, OID, VISIT, b"TMO2" + sealed[4:])
    with pytest.raises(IntegrityError, match="unknown format"):
        open_object(KEK, OID, VISIT, sealed[:4] + b"\x00\x3d" + sealed[6:])
    with pytest.raises(IntegrityError, match="failed authentication"):
        open_object(KEK, OID, VISIT, sealed[:-1])


def test_kek_must_be_32_bytes() -> None:
    with pytest.raises(ValueError, match="32 bytes"):
        seal_object(KEK[:16], OID, VISIT, b"x")
    with pytest.raises(ValueError, match="32 bytes"):
        open_object(KEK + b"x", OID, VISIT, seal_object(KEK, OID, VISIT, b"x"))


def test_sha256_hex() -> None:
    assert sha256_hex(b"abc") == hashlib.sha256(b"abc").hexdigest()
    assert sha256_hex(b"") == "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855"
