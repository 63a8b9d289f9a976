"""Envelope encryption, tokens, passwords, keys and the local CA."""

from __future__ import annotations

import base64
import os
import secrets
import ssl
import stat
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path

import jwt
import pytest
from cryptography import x509
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from shared.errors import AuthenticationError, ConfigurationError
from shared.security.envelope import SealError, seal, unseal
from shared.security.keys import AUDIT_KEY_FILE, Keyring
from shared.security.passwords import PasswordPolicy, Passwords
from shared.security.tls import ensure_local_tls
from shared.security.tokens import (
    ALGORITHM,
    AUDIENCE,
    ISSUER,
    issue_access_token,
    verify_access_token,
)


def test_envelope_round_trip_and_binding() -> None:
    kek = secrets.token_bytes(32)
    sealed = seal(kek, b"device key", b"robot:1")
    assert b"device key" not in sealed
    assert unseal(kek, sealed, b"robot:1") == b"device key"
    with pytest.raises(SealError, match="authentication"):
        unseal(kek, sealed, b"robot:2")
    with pytest.raises(SealError, match="authentication"):
        unseal(secrets.token_bytes(32), sealed, b"robot:1")
    flipped = bytearray(sealed)
    flipped[-1] ^= 1
    with pytest.raises(SealError, match="authentication"):
        unseal(kek, bytes(flipped), b"robot:1")
    with pytest.raises(SealError, match="truncated"):
        unseal(kek, sealed[:10], b"robot:1")
    with pytest.raises(SealError, match="unknown format"):
        unseal(kek, b"XXXX" + sealed[4:], b"robot:1")


def test_tokens(tmp_path: Path) -> None:
    keys = Keyring.load(tmp_path, create=True)
    sid = uuid.uuid4()
    tok = issue_access_token(
        keys.signing_key,
        subject_kind="user",
        subject_id=sid,
        role="nurse",
        ttl=timedelta(minutes=5),
    )
    claims = verify_access_token(keys.verify_key, tok)
    assert (claims.subject_kind, claims.subject_id, claims.role) == ("user", sid, "nurse")
    old = issue_access_token(
        keys.signing_key,
        subject_kind="user",
        subject_id=sid,
        role="nurse",
        ttl=timedelta(minutes=5),
        now=datetime.now(UTC) - timedelta(minutes=10),
    )
    with pytest.raises(AuthenticationError, match="expired"):
        verify_access_token(keys.verify_key, old)
    with pytest.raises(AuthenticationError, match="not valid"):
        verify_access_token(keys.verify_key, _tampered(tok))
    # any one bit of the 64-byte signature flipped, not only the last byte's
    for bit in range(0, 512, 7):
        with pytest.raises(AuthenticationError, match="not valid"):
            verify_access_token(keys.verify_key, _tampered(tok, bit))


def _tampered(token: str, bit: int = 504) -> str:
    """``token`` with bit ``bit`` of its decoded signature flipped (default: the last byte's
    lowest). Editing the base64url text may not change the signature: the last character's
    low bits carry nothing, so replacing it with ``A`` often leaves the bytes as they were."""
    header, payload, sig = token.split(".")
    raw = bytearray(base64.urlsafe_b64decode(sig + "=" * (-len(sig) % 4)))
    assert len(raw) == 64  # Ed25519
    raw[bit // 8] ^= 1 << (bit % 8)
    flipped = base64.urlsafe_b64encode(bytes(raw)).rstrip(b"=").decode()
    return f"{header}.{payload}.{flipped}"


def test_tampering_always_changes_the_signature() -> None:
    """A token whose signature's last byte is 0 (1 in 256: its base64url ends in "AA"):
    tampering must still change the signature (issue 13: the suite failed by chance)."""
    key = Ed25519PrivateKey.from_private_bytes(bytes(range(32)))  # seeded: the same token
    claims = {
        "iss": ISSUER,
        "aud": AUDIENCE,
        "sub": "user:00000000-0000-4000-8000-000000000001",
        "role": "nurse",
        "iat": 1_700_000_000,
        "exp": 4_000_000_000,
        "jti": "000000000000001e",
    }
    token = jwt.encode(claims, key, algorithm=ALGORITHM)
    assert token.endswith("AA")
    assert verify_access_token(key.public_key(), token).role == "nurse"
    with pytest.raises(AuthenticationError, match="not valid"):
        verify_access_token(key.public_key(), _tampered(token))


def test_passwords() -> None:
    pw = Passwords(PasswordPolicy(time_cost=1, memory_kib=64, parallelism=1))
    h = pw.hash("a long passphrase")
    assert h.startswith("$argon2id$")
    assert pw.verify(h, "a long passphrase")
    assert not pw.verify(h, "a long passphrasE")
    assert not pw.verify(None, "not-a-real-password")
    assert not pw.verify("garbage", "x")


def test_keys_are_private_and_stable(tmp_path: Path) -> None:
    first = Keyring.load(tmp_path / "k", create=True)
    second = Keyring.load(tmp_path / "k", create=True)
    assert first.audit_key == second.audit_key and first.kek == second.kek
    for f in (tmp_path / "k").iterdir():
        assert stat.S_IMODE(os.stat(f).st_mode) == 0o600
    (tmp_path / "k" / AUDIT_KEY_FILE).write_bytes(b"short")
    with pytest.raises(ConfigurationError, match="expected 32"):
        Keyring.load(tmp_path / "k")
    with pytest.raises(ConfigurationError, match="telemed admin init"):
        Keyring.load(tmp_path / "missing")


def test_local_ca_signs_a_server_certificate(tmp_path: Path) -> None:
    files = ensure_local_tls(tmp_path / "tls")
    cert = x509.load_pem_x509_certificate(files.cert.read_bytes())
    ca = x509.load_pem_x509_certificate(files.ca_cert.read_bytes())
    cert.verify_directly_issued_by(ca)
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in sans.get_values_for_type(x509.DNSName)
    assert stat.S_IMODE(os.stat(files.key).st_mode) == 0o600
    assert ensure_local_tls(tmp_path / "tls") == files  # idempotent

    # A real handshake (in memory), the server with its certificate as `admin serve` loads
    # it, the client trusting ca.pem as the clients do; then data both ways.
    server_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    server_ctx.minimum_version = ssl.TLSVersion.TLSv1_2
    server_ctx.load_cert_chain(files.cert, files.key)
    trusting = ssl.create_default_context(cadata=files.ca_cert.read_text())
    for host in ("localhost", "127.0.0.1"):
        client, server = _handshake(trusting, server_ctx, host)
        peer = client.tls.getpeercert()
        assert peer is not None
        assert (("commonName", "localhost"),) in peer["subject"], peer
        assert client.tls.version() in ("TLSv1.2", "TLSv1.3")
        assert client.tls.cipher() == server.tls.cipher()
        client.tls.write(b"ping")
        _pump(client, server)
        assert server.tls.read(100) == b"ping"
        server.tls.write(b"pong")
        _pump(server, client)
        assert client.tls.read(100) == b"pong"

    # refused: a client that does not trust the local CA; a name the certificate lacks
    with pytest.raises(ssl.SSLCertVerificationError, match="self.signed|unable to get local"):
        _handshake(ssl.create_default_context(cafile=None, capath=None, cadata=None), server_ctx)
    with pytest.raises(ssl.SSLCertVerificationError, match="mismatch"):
        _handshake(trusting, server_ctx, "example.org")
    # another local CA's certificate is not this one's
    other = ensure_local_tls(tmp_path / "other")
    other_ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    other_ctx.load_cert_chain(other.cert, other.key)
    with pytest.raises(ssl.SSLCertVerificationError):
        _handshake(trusting, other_ctx)


@dataclass
class _End:
    """One end of an in-memory TLS connection: its TLS object and the bytes in and out."""

    tls: ssl.SSLObject
    incoming: ssl.MemoryBIO
    outgoing: ssl.MemoryBIO


def _pump(src: _End, dst: _End) -> None:
    """Move what ``src`` has written to ``dst``'s incoming side."""
    dst.incoming.write(src.outgoing.read())


def _handshake(
    client_ctx: ssl.SSLContext, server_ctx: ssl.SSLContext, host: str = "localhost"
) -> tuple[_End, _End]:
    """A TLS handshake between two in-memory ends; the ends, handshake done."""
    c_in, c_out, s_in, s_out = (ssl.MemoryBIO() for _ in range(4))
    client = _End(client_ctx.wrap_bio(c_in, c_out, server_hostname=host), c_in, c_out)
    server = _End(server_ctx.wrap_bio(s_in, s_out, server_side=True), s_in, s_out)
    done = [False, False]
    for _ in range(10):
        for i, end in enumerate((client, server)):
            if not done[i]:
                try:
                    end.tls.do_handshake()
                    done[i] = True
                except ssl.SSLWantReadError:
                    pass
        _pump(client, server)
        _pump(server, client)
        if all(done):
            return client, server
    raise AssertionError("the handshake did not finish")
