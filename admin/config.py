"""Settings of the admin service (``TELEMED_ADMIN_*`` environment variables or ``.env``)."""

from __future__ import annotations

from datetime import timedelta
from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings
from shared.security.passwords import PasswordPolicy


class AdminSettings(ServiceSettings):
    """The admin web API's options.

    Attributes
    ----------
    tls : bool
        Serve HTTPS (default). With no ``tls_cert_file`` a local CA and server certificate are
        generated under ``<workdir>/tls``; production names the hospital's files.
    access_token_ttl_s : int
        Lifetime of an access token, seconds.
    refresh_idle_s : int
        Automatic logoff: a sign-in unused this long (seconds) ends.
    refresh_absolute_s : int
        A sign-in ends this long (seconds) after the password was given, used or not.
    break_glass_ttl_s : int
        Lifetime of an emergency access grant, seconds.
    break_glass_max_grants, break_glass_window_s : int
        A physician gets at most this many emergency grants in this many seconds (then
        429, audited as denied); each grant's audit entry counts those of the window.
    sign_in_max_failures : int
        Failed sign-ins in a row from one client address (an IPv6 /64) answered as usual;
        from this one on the address is held for ``sign_in_backoff_s``, doubling with each
        further failure up to ``sign_in_backoff_max_s``; a held address's sign-ins are
        refused (429, ``Retry-After``) without looking at the credentials. A success from
        the address clears its count. Counted in memory, per worker process.
    sign_in_backoff_s, sign_in_backoff_max_s : float
        First and longest hold of an address, seconds.
    sign_in_lock_failures, sign_in_lockout_s : int
        A sustained attack (from many addresses): after this many consecutive wrong
        passwords an account is locked for this long (seconds), with a WARNING in the log;
        an admin setting a new password unlocks it. A locked account's sign-ins fail like
        any other (same answer, same work), the right password included.
    argon2_time_cost, argon2_memory_kib, argon2_parallelism : int
        Password hashing cost.
    max_body_bytes : int
        The largest request body accepted; a larger one is answered 413 before it is read.
    body_timeout_s : float
        A request body must arrive within this many seconds (else 408, and ``admin serve``
        closes the connection).
    header_timeout_s : float
        ``admin serve``: a connection's request head must be complete within this many
        seconds of its opening (or of the previous response, plus ``keep_alive_s``).
    keep_alive_s : int
        ``admin serve``: an idle kept-alive connection is closed after this many seconds.
    max_header_bytes : int
        ``admin serve``: the largest request head (request line and headers).
    limit_concurrency : int
        ``admin serve``: connections (and tasks) one worker takes at once; beyond, 503.
    api_docs : bool
        Serve the interactive API docs at ``/docs`` (Swagger UI, its assets from this
        service, never a CDN); production may turn them off.
    hsts_max_age_s : int
        ``Strict-Transport-Security: max-age`` of HTTPS answers (0: no header).
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_ADMIN_", env_file=".env", extra="ignore", populate_by_name=True
    )

    port: int = Field(default=8443, ge=1, le=65535)
    tls: bool = True
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None
    access_token_ttl_s: int = Field(default=300, ge=10, le=3600)
    refresh_idle_s: int = Field(default=900, ge=60)
    refresh_absolute_s: int = Field(default=12 * 3600, ge=60)
    break_glass_ttl_s: int = Field(default=3600, ge=60, le=24 * 3600)
    break_glass_max_grants: int = Field(default=3, ge=1, le=100)
    break_glass_window_s: int = Field(default=3600, ge=60, le=7 * 24 * 3600)
    sign_in_max_failures: int = Field(default=5, ge=1, le=100)
    sign_in_backoff_s: float = Field(default=1.0, gt=0, le=3600)
    sign_in_backoff_max_s: float = Field(default=900, gt=0, le=24 * 3600)
    sign_in_lock_failures: int = Field(default=50, ge=1, le=100_000)
    sign_in_lockout_s: int = Field(default=900, ge=1, le=24 * 3600)
    argon2_time_cost: int = Field(default=3, ge=1)
    argon2_memory_kib: int = Field(default=64 * 1024, ge=8)
    argon2_parallelism: int = Field(default=4, ge=1)
    max_body_bytes: int = Field(default=1024 * 1024, ge=1024)
    body_timeout_s: float = Field(default=30.0, gt=0, le=3600)
    header_timeout_s: float = Field(default=10.0, gt=0, le=600)
    keep_alive_s: int = Field(default=5, ge=1, le=600)
    max_header_bytes: int = Field(default=16 * 1024, ge=1024, le=1024 * 1024)
    limit_concurrency: int = Field(default=512, ge=2)
    api_docs: bool = True
    hsts_max_age_s: int = Field(default=365 * 24 * 3600, ge=0)

    @property
    def access_token_ttl(self) -> timedelta:
        return timedelta(seconds=self.access_token_ttl_s)

    @property
    def password_policy(self) -> PasswordPolicy:
        return PasswordPolicy(
            time_cost=self.argon2_time_cost,
            memory_kib=self.argon2_memory_kib,
            parallelism=self.argon2_parallelism,
        )
