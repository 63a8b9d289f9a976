"""The server's secret keys, generated on first start under ``<workdir>/keys``.

==================  ======================================================================
file                what it is for
==================  ======================================================================
``token-signing.pem``  Ed25519 private key signing access tokens (EdDSA JWT); services
                       that only verify tokens need its public half
``audit.key``          32-byte HMAC-SHA256 key of the audit chain
``kek.key``            32-byte AES-256-GCM key-encryption key sealing device keys at rest
==================  ======================================================================

Files are written with mode 0600 in a 0700 folder. Production mounts the hospital's
secrets there (or points ``keys_dir`` elsewhere); the repository holds none.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from shared.errors import ConfigurationError

SIGNING_KEY_FILE = "token-signing.pem"
AUDIT_KEY_FILE = "audit.key"
KEK_FILE = "kek.key"
SYMMETRIC_KEY_BYTES = 32


def _write_secret(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, data)
    finally:
        os.close(fd)


def _read_symmetric(path: Path) -> bytes:
    data = path.read_bytes()
    if len(data) != SYMMETRIC_KEY_BYTES:
        raise ConfigurationError(
            f"key file {path.name} holds {len(data)} bytes; expected {SYMMETRIC_KEY_BYTES}"
        )
    return data


@dataclass(frozen=True)
class Keyring:
    """The loaded keys."""

    signing_key: Ed25519PrivateKey
    audit_key: bytes
    kek: bytes

    @property
    def verify_key(self) -> Ed25519PublicKey:
        return self.signing_key.public_key()

    @classmethod
    def load(cls, keys_dir: Path, *, create: bool = False) -> Keyring:
        """Load the keys from ``keys_dir``; with ``create``, generate the missing ones."""
        if create:
            keys_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            cls._generate_missing(keys_dir)
        try:
            pem = (keys_dir / SIGNING_KEY_FILE).read_bytes()
            audit_key = _read_symmetric(keys_dir / AUDIT_KEY_FILE)
            kek = _read_symmetric(keys_dir / KEK_FILE)
        except FileNotFoundError as exc:
            raise ConfigurationError(
                f"key file missing: {Path(exc.filename).name} in {keys_dir} "
                "(run `telemed admin init`)"
            ) from exc
        key = serialization.load_pem_private_key(pem, password=None)
        if not isinstance(key, Ed25519PrivateKey):
            raise ConfigurationError(f"{SIGNING_KEY_FILE} is not an Ed25519 private key")
        return cls(signing_key=key, audit_key=audit_key, kek=kek)

    @staticmethod
    def _generate_missing(keys_dir: Path) -> None:
        signing = keys_dir / SIGNING_KEY_FILE
        if not signing.exists():
            pem = Ed25519PrivateKey.generate().private_bytes(
                serialization.Encoding.PEM,
                serialization.PrivateFormat.PKCS8,
                serialization.NoEncryption(),
            )
            _write_secret(signing, pem)
        for name in (AUDIT_KEY_FILE, KEK_FILE):
            path = keys_dir / name
            if not path.exists():
                _write_secret(path, secrets.token_bytes(SYMMETRIC_KEY_BYTES))
