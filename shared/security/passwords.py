"""Password hashing with argon2id (argon2-cffi)."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass

from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError

#: Passwords shorter than this are refused when set.
MIN_PASSWORD_LENGTH = 12


@dataclass(frozen=True)
class PasswordPolicy:
    """Argon2id cost parameters (RFC 9106's second recommended option by default).

    Attributes
    ----------
    time_cost : int
        Iterations.
    memory_kib : int
        Memory per hash, KiB.
    parallelism : int
        Lanes.
    """

    time_cost: int = 3
    memory_kib: int = 64 * 1024
    parallelism: int = 4

    def hasher(self) -> PasswordHasher:
        return PasswordHasher(
            time_cost=self.time_cost, memory_cost=self.memory_kib, parallelism=self.parallelism
        )


class Passwords:
    """Hash and verify secrets (staff passwords, robot secrets)."""

    def __init__(self, policy: PasswordPolicy | None = None) -> None:
        self._hasher = (policy or PasswordPolicy()).hasher()
        # A hash to verify against when the account does not exist, so that a missing
        # account and a wrong password take the same time.
        self._dummy = self._hasher.hash("not-a-real-password")

    def hash(self, secret: str) -> str:
        return self._hasher.hash(secret)

    async def hash_async(self, secret: str) -> str:
        """:meth:`hash` in a worker thread: argon2 takes tens of ms and must not stall the
        event loop (the C code releases the GIL, so hashes also run in parallel)."""
        return await asyncio.to_thread(self.hash, secret)

    async def verify_async(self, stored_hash: str | None, secret: str) -> bool:
        """:meth:`verify` in a worker thread."""
        return await asyncio.to_thread(self.verify, stored_hash, secret)

    def verify(self, stored_hash: str | None, secret: str) -> bool:
        """True when ``secret`` matches; constant work whether or not the account exists."""
        try:
            return self._hasher.verify(stored_hash or self._dummy, secret) and bool(stored_hash)
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return False
