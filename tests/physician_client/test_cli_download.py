"""``telemed physician download | open`` through the real command line: bad input, a folder
that holds no download, a missing or wrong passphrase, a key not in this keyring: one line
on standard error and a non-zero exit status, never a traceback."""

from __future__ import annotations

import base64
import json
import os
import uuid
from pathlib import Path

import pytest

from tests.physician_client.test_cli import VISIT, one_line_error, physician


def _header(root: Path, key: dict[str, object]) -> Path:
    """A folder holding only a download header (enough to be asked for its key)."""
    root.mkdir()
    header = {"format": "telemed-download", "version": 1, "download_id": str(uuid.uuid4()),
              "visit": VISIT, "hospital": "north", "created_at": "2027-03-01T09:00:00Z",
              "key": key, "key_check": base64.b64encode(os.urandom(28)).decode()}  # fmt: skip
    (root / "download.json").write_text(json.dumps(header))
    return root


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["download"], "VISIT_ID is required"),
        (["download", VISIT], "DIR (a new or empty folder) is required"),
        (["download", "v1", "d"], "VISIT_ID must be a visit id"),
        (["download", VISIT, "d"], "not signed in"),
        (["open"], "DIR (a download's folder) is required"),
        (["open", "nowhere"], "is not a folder"),
        (["open", ".", "--port", "70000"], "--port must be 0..65535"),
    ],
)
def test_bad_input(tmp_path: Path, args: list[str], message: str) -> None:
    assert message in one_line_error(physician(tmp_path, *args))


def test_open_refusals(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "holds no telemed download" in one_line_error(physician(tmp_path, "open", str(empty)))

    salt = base64.b64encode(os.urandom(16)).decode()
    scrypt = {"source": "passphrase", "kdf": "scrypt", "n": 2**14, "r": 8, "p": 1, "salt": salt}
    folder = _header(tmp_path / "copy", scrypt)
    r = physician(tmp_path, "open", str(folder))  # no passphrase, no terminal
    assert "set TELEMED_DOWNLOAD_PASSPHRASE" in one_line_error(r) and r.returncode == 2
    r = physician(tmp_path, "open", str(folder), TELEMED_DOWNLOAD_PASSPHRASE="a wrong one")
    assert "wrong passphrase" in one_line_error(r) and r.returncode == 1

    keyring = _header(tmp_path / "kept", {"source": "keyring", "service": "telemed-download"})
    r = physician(tmp_path, "open", str(keyring))
    assert "not in this computer's keyring" in one_line_error(r) and r.returncode == 1

    bad = _header(tmp_path / "bad", {**scrypt, "n": 2**30})
    r = physician(tmp_path, "open", str(bad), TELEMED_DOWNLOAD_PASSPHRASE="whatever it is")
    assert "scrypt parameters out of range" in one_line_error(r) and r.returncode == 3
