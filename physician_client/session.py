"""The physician's saved sign-ins, one per hospital.

A sign-in holds the hospital's file-server URL, the admin service it names for sign-in, the
CA certificate trusted for both (PEM), the username and the tokens; never a password. The
index ``sessions.json`` (mode 0600, in a 0700 folder: ``$TELEMED_PHYSICIAN_HOME`` or
``~/.config/telemed/physician``) lists the hospitals in the order they were first signed in
to, with everything but the tokens. The tokens go to the OS keyring (service
:data:`KEYRING_SERVICE`, the hospital's name as the user) when a usable backend exists, else
into the index itself.

The keyring never blocks a command: the backend is probed once (``keyring.get_keyring()``
must not be the ``fail`` or ``null`` backend) and every call runs in a daemon thread that is
abandoned after a short timeout; a keyring that is absent, locked or slow is skipped and the
file is used instead.
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal, TypeVar

from shared.errors import ConfigurationError, TelemedError

#: The keyring service name of the tokens.
KEYRING_SERVICE = "telemed-physician"
#: The name of a sign-in made without ``--hospital`` (to a server not signed in to yet).
DEFAULT_HOSPITAL = "default"
#: The index file in the sign-in folder.
INDEX_FILE = "sessions.json"
INDEX_VERSION = 1

Where = Literal["keyring", "file"]
T = TypeVar("T")


class NotSignedIn(TelemedError):
    """No saved sign-in fits (none at all, not this hospital, or its tokens are gone)."""

    title = "Not signed in"
    slug = "not-signed-in"


class KeyringUnavailable(Exception):
    """The keyring failed, refused or did not answer in time."""


class KeyringTimeout(KeyringUnavailable):
    """The keyring did not answer in time (it is not asked again by this store)."""


@dataclass
class Session:
    """One hospital's sign-in.

    Attributes
    ----------
    hospital : str
        The name the physician gave it (``--hospital``), else :data:`DEFAULT_HOSPITAL`.
    server_url : str
        The hospital's file server.
    admin_url : str
        The admin service the file server named for sign-in.
    username : str
        The physician's (or nurse's) account.
    ca_pem : str or None
        CA certificate(s) trusted for both services; ``None``: the system's.
    access_token, refresh_token : str
        The current tokens.
    access_expires_at, refresh_expires_at : float
        When they expire (Unix seconds).
    """

    hospital: str
    server_url: str
    admin_url: str
    username: str
    ca_pem: str | None
    access_token: str
    access_expires_at: float
    refresh_token: str
    refresh_expires_at: float

    def public(self) -> dict[str, Any]:
        """Everything but the tokens (what the index holds for a keyring sign-in)."""
        return {
            "server_url": self.server_url,
            "admin_url": self.admin_url,
            "username": self.username,
            "ca_pem": self.ca_pem,
        }

    def tokens(self) -> dict[str, Any]:
        """The tokens and their expiry times."""
        return {
            "access_token": self.access_token,
            "access_expires_at": self.access_expires_at,
            "refresh_token": self.refresh_token,
            "refresh_expires_at": self.refresh_expires_at,
        }

    @classmethod
    def from_parts(cls, hospital: str, public: dict[str, Any], tokens: dict[str, Any]) -> Session:
        """Rebuild a sign-in from :meth:`public` and :meth:`tokens`.

        Raises
        ------
        NotSignedIn
            A part is missing or of the wrong type (a damaged or foreign record).
        """
        try:
            session = cls(
                hospital=hospital,
                server_url=str(public["server_url"]),
                admin_url=str(public["admin_url"]),
                username=str(public["username"]),
                ca_pem=None if public.get("ca_pem") is None else str(public["ca_pem"]),
                access_token=str(tokens["access_token"]),
                access_expires_at=float(tokens["access_expires_at"]),
                refresh_token=str(tokens["refresh_token"]),
                refresh_expires_at=float(tokens["refresh_expires_at"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise NotSignedIn(
                f"the saved sign-in for {hospital!r} is damaged: run `telemed physician login`"
            ) from exc
        return session

    def as_dict(self) -> dict[str, Any]:
        """All fields (tests and debugging; holds the tokens)."""
        return asdict(self)


def call_with_timeout(fn: Callable[[], T], timeout_s: float) -> T:
    """Run ``fn`` in a daemon thread; its result, or :class:`KeyringUnavailable`.

    A call still running after ``timeout_s`` is abandoned (the daemon thread cannot keep
    the process alive) with :class:`KeyringTimeout`; any exception ``fn`` raises becomes
    :class:`KeyringUnavailable`.
    """
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            box["value"] = fn()
        except BaseException as exc:  # noqa: BLE001 - reported to the caller below
            box["error"] = exc

    thread = threading.Thread(target=run, name="telemed-keyring", daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        raise KeyringTimeout(f"the keyring did not answer within {timeout_s:g} s")
    if "error" in box:
        raise KeyringUnavailable(f"the keyring failed: {box['error']!r}") from box["error"]
    value: T = box["value"]
    return value


def _probe_keyring() -> Any:
    """The default keyring backend, or ``None`` when it is the fail or null backend."""
    import keyring
    from keyring.backends import chainer, fail, null

    backend = keyring.get_keyring()
    if isinstance(backend, fail.Keyring | null.Keyring):
        return None
    if isinstance(backend, chainer.ChainerBackend) and not backend.backends:
        return None
    return backend


class SessionStore:
    """The saved sign-ins under ``home``.

    Parameters
    ----------
    home : Path
        The folder (created with mode 0700).
    use_keyring : bool, optional
        Try the OS keyring for the tokens (default); ``False`` keeps them in the file.
    keyring_timeout_s : float, optional
        Longest wait for any keyring call.
    """

    def __init__(
        self, home: Path, *, use_keyring: bool = True, keyring_timeout_s: float = 3.0
    ) -> None:
        self.home = Path(home)
        self.use_keyring = use_keyring
        self.keyring_timeout_s = keyring_timeout_s
        self._backend: Any = None
        self._probed = False

    @property
    def index_path(self) -> Path:
        """The index file."""
        return self.home / INDEX_FILE

    # --- the keyring ---------------------------------------------------------------------

    def keyring_backend(self) -> Any:
        """The usable keyring backend, or ``None`` (probed once, never blocking)."""
        if not self.use_keyring:
            return None
        if not self._probed:
            self._probed = True
            try:
                self._backend = call_with_timeout(_probe_keyring, self.keyring_timeout_s)
            except KeyringUnavailable:
                self._backend = None
        return self._backend

    def _keyring(self, action: Callable[[Any], T]) -> T:
        backend = self.keyring_backend()
        if backend is None:
            raise KeyringUnavailable("no usable keyring")
        try:
            return call_with_timeout(lambda: action(backend), self.keyring_timeout_s)
        except KeyringTimeout:
            self._backend = None  # do not wait for it again in this process
            raise

    # --- the index -----------------------------------------------------------------------

    def _read(self) -> dict[str, dict[str, Any]]:
        path = self.index_path
        try:
            if path.stat().st_mode & 0o077:
                os.chmod(path, 0o600)
            raw = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            raise ConfigurationError(f"cannot read the saved sign-ins in {path}: {exc}") from exc
        hospitals = raw.get("hospitals") if isinstance(raw, dict) else None
        if not isinstance(hospitals, dict):
            raise ConfigurationError(f"{path} is not a telemed sign-in file")
        return {str(k): v for k, v in hospitals.items() if isinstance(v, dict)}

    def _write(self, hospitals: dict[str, dict[str, Any]]) -> None:
        self.home.mkdir(parents=True, exist_ok=True, mode=0o700)
        os.chmod(self.home, 0o700)
        data = json.dumps({"version": INDEX_VERSION, "hospitals": hospitals}, indent=2).encode()
        tmp = self.home / f".{INDEX_FILE}.{os.getpid()}.{time.monotonic_ns()}.tmp"
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        finally:
            os.close(fd)
        try:
            os.replace(tmp, self.index_path)
        except OSError:
            tmp.unlink(missing_ok=True)
            raise

    # --- sign-ins ------------------------------------------------------------------------

    def names(self) -> list[str]:
        """The hospitals signed in to, first signed in first."""
        return list(self._read())

    def find(self, server_url: str) -> str | None:
        """The first sign-in to the file server at ``server_url``, if any."""
        url = server_url.rstrip("/")
        for name, entry in self._read().items():
            if str(entry.get("server_url", "")).rstrip("/") == url:
                return name
        return None

    def pick(self, hospital: str | None = None) -> str:
        """``hospital`` if signed in to, else (``None``) the only or the first one.

        Raises
        ------
        NotSignedIn
            No sign-in at all, or none for ``hospital``.
        """
        names = self.names()
        if hospital is None:
            if not names:
                raise NotSignedIn(
                    "not signed in: run `telemed physician login --url URL --user NAME`"
                )
            return names[0]
        if hospital not in names:
            known = ", ".join(names) or "none"
            raise NotSignedIn(
                f"not signed in to hospital {hospital!r} (signed in to: {known}): "
                "run `telemed physician login`"
            )
        return hospital

    def load(self, hospital: str | None = None) -> Session:
        """The saved sign-in of ``hospital`` (see :meth:`pick`).

        Raises
        ------
        NotSignedIn
            No such sign-in, or its tokens are in a keyring that does not answer now.
        """
        name = self.pick(hospital)
        entry = self._read()[name]
        if entry.get("secrets") == "keyring":
            try:
                text = self._keyring(lambda kr: kr.get_password(KEYRING_SERVICE, name))
            except KeyringUnavailable as exc:
                raise NotSignedIn(
                    f"the tokens for {name!r} are in the OS keyring, which is locked or not "
                    "available now: run `telemed physician login` again"
                ) from exc
            if not text:
                raise NotSignedIn(
                    f"the sign-in for {name!r} has ended: run `telemed physician login`"
                )
            try:
                tokens = json.loads(text)
            except ValueError as exc:
                raise NotSignedIn(f"the keyring entry for {name!r} is damaged") from exc
        else:
            tokens = entry.get("tokens") or {}
        return Session.from_parts(name, entry, tokens if isinstance(tokens, dict) else {})

    def save(self, session: Session) -> Where:
        """Save (or update) a sign-in; where its tokens went.

        The tokens go to the keyring when one answers, else into the 0600 index file.
        """
        hospitals = self._read()
        entry = session.public()
        where: Where = "file"
        if self.keyring_backend() is not None:
            text = json.dumps(session.tokens())
            try:
                self._keyring(lambda kr: kr.set_password(KEYRING_SERVICE, session.hospital, text))
                where = "keyring"
            except KeyringUnavailable:
                where = "file"
        if where == "file":
            entry["tokens"] = session.tokens()
            if hospitals.get(session.hospital, {}).get("secrets") == "keyring":
                self._forget_keyring(session.hospital)
        entry["secrets"] = where
        hospitals[session.hospital] = entry  # an existing name keeps its place
        self._write(hospitals)
        return where

    def delete(self, hospital: str) -> bool:
        """Forget a sign-in (index entry and keyring entry); whether there was one."""
        hospitals = self._read()
        entry = hospitals.pop(hospital, None)
        if entry is None:
            return False
        if entry.get("secrets") == "keyring":
            self._forget_keyring(hospital)
        self._write(hospitals)
        return True

    def _forget_keyring(self, hospital: str) -> None:
        try:
            self._keyring(lambda kr: kr.delete_password(KEYRING_SERVICE, hospital))
        except KeyringUnavailable:
            pass  # gone already, or unreachable: nothing more can be done here
