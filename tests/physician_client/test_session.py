"""The saved sign-ins: the 0600 file without a keyring, the keyring when one answers, and
never a wait on a keyring that hangs."""

from __future__ import annotations

import json
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import keyring
import pytest
from keyring.backend import KeyringBackend
from keyring.backends import fail

from physician_client.session import KEYRING_SERVICE, NotSignedIn, Session, SessionStore


class MemoryKeyring(KeyringBackend):
    """An in-memory keyring; ``delay`` makes every call hang that long."""

    priority = 1  # type: ignore[assignment]

    def __init__(self, delay: float = 0.0) -> None:
        super().__init__()
        self.items: dict[tuple[str, str], str] = {}
        self.delay = delay
        self.release = threading.Event()

    def _wait(self) -> None:
        if self.delay:
            self.release.wait(self.delay)

    def get_password(self, service: str, username: str) -> str | None:
        self._wait()
        return self.items.get((service, username))

    def set_password(self, service: str, username: str, password: str) -> None:
        self._wait()
        self.items[(service, username)] = password

    def delete_password(self, service: str, username: str) -> None:
        self._wait()
        self.items.pop((service, username), None)


UseBackend = Callable[[KeyringBackend], KeyringBackend]


@pytest.fixture
def use_backend() -> Iterator[UseBackend]:
    previous = keyring.get_keyring()

    def use(backend: KeyringBackend) -> KeyringBackend:
        keyring.set_keyring(backend)
        return backend

    yield use
    keyring.set_keyring(previous)


def session(hospital: str = "general", token: str = "access-1") -> Session:  # noqa: S107
    now = time.time()
    return Session(
        hospital=hospital,
        server_url="https://files.example:8444",
        admin_url="https://admin.example:8443",
        username="dr.check",
        ca_pem="-----BEGIN CERTIFICATE-----\nMIIB\n-----END CERTIFICATE-----\n",
        access_token=token,
        access_expires_at=now + 900,
        refresh_token="refresh-1",
        refresh_expires_at=now + 3600,
    )


def test_file_fallback_without_keyring(tmp_path: Path, use_backend: UseBackend) -> None:
    use_backend(fail.Keyring())
    home = tmp_path / "home" / "physician"
    store = SessionStore(home)
    with pytest.raises(NotSignedIn, match="not signed in"):
        store.load()
    general = session("general")
    assert store.save(general) == "file"
    assert store.save(session("north", token="access-n")) == "file"
    assert stat.S_IMODE(home.stat().st_mode) == 0o700
    assert stat.S_IMODE(store.index_path.stat().st_mode) == 0o600
    saved = json.loads(store.index_path.read_text())
    assert saved["hospitals"]["general"]["tokens"]["access_token"] == "access-1"
    assert "password" not in store.index_path.read_text()
    assert list(home.iterdir()) == [store.index_path]  # no temporaries left behind

    fresh = SessionStore(home)
    assert fresh.names() == ["general", "north"]
    assert fresh.load() == general  # without --hospital: the first
    assert fresh.load("north").access_token == "access-n"
    assert fresh.find("https://files.example:8444/") == "general"  # the first to that server
    assert fresh.find("https://elsewhere.example") is None
    with pytest.raises(NotSignedIn, match="'south'"):
        fresh.load("south")
    again = session("general", token="access-2")
    assert fresh.save(again) == "file"
    assert fresh.names() == ["general", "north"]  # keeps its place
    assert fresh.load("general").access_token == "access-2"
    assert fresh.delete("general") and not fresh.delete("general")
    assert fresh.names() == ["north"]


def test_opt_out_of_the_keyring(tmp_path: Path, use_backend: UseBackend) -> None:
    backend = use_backend(MemoryKeyring())
    assert isinstance(backend, MemoryKeyring)
    store = SessionStore(tmp_path, use_keyring=False)
    assert store.save(session()) == "file"
    assert backend.items == {}


def test_tokens_in_the_keyring(tmp_path: Path, use_backend: UseBackend) -> None:
    backend = use_backend(MemoryKeyring())
    assert isinstance(backend, MemoryKeyring)
    store = SessionStore(tmp_path)
    assert store.save(session()) == "keyring"
    text = store.index_path.read_text()
    assert "access-1" not in text and "refresh-1" not in text
    assert json.loads(text)["hospitals"]["general"]["secrets"] == "keyring"
    tokens = json.loads(backend.items[(KEYRING_SERVICE, "general")])
    assert tokens["refresh_token"] == "refresh-1"
    loaded = SessionStore(tmp_path).load()
    assert loaded.access_token == "access-1" and loaded.username == "dr.check"
    assert SessionStore(tmp_path).delete("general")
    assert backend.items == {}


def test_a_hanging_keyring_never_blocks(tmp_path: Path, use_backend: UseBackend) -> None:
    backend = use_backend(MemoryKeyring(delay=30))
    assert isinstance(backend, MemoryKeyring)
    store = SessionStore(tmp_path, keyring_timeout_s=0.2)
    started = time.monotonic()
    try:
        assert store.save(session()) == "file"
        assert store.load().access_token == "access-1"
        assert store.save(session(token="access-2")) == "file"  # not asked again
    finally:
        backend.release.set()
    assert time.monotonic() - started < 2
