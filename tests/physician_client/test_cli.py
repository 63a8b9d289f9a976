"""``telemed physician``'s errors, through the real command line in a child process: one
line on standard error, a non-zero exit status, never a traceback."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.conftest import run_telemed

VISIT = "1d0b1b8e-5a43-4c1e-9a53-1f7f3c1f0d2e"


def _env(home: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "TELEMED_PASSWORD"}
    env.update(
        TELEMED_PHYSICIAN_HOME=str(home),
        PYTHON_KEYRING_BACKEND="keyring.backends.fail.Keyring",
        **extra,
    )
    return env


def physician(home: Path, *args: str, **extra: str) -> subprocess.CompletedProcess[str]:
    """``python -m physician_client ARGS`` (the command group alone), stdin closed."""
    return subprocess.run(
        [sys.executable, "-m", "physician_client", *args],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
        env=_env(home, **extra),
        stdin=subprocess.DEVNULL,
    )


def one_line_error(r: subprocess.CompletedProcess[str]) -> str:
    assert r.returncode != 0, r.stdout
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


@pytest.fixture
def closed_port() -> Iterator[int]:
    """A TCP port on 127.0.0.1 that refuses connections for the whole test: bound by a
    socket that never listens (so no other process can start listening there meanwhile)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield int(s.getsockname()[1])


def test_not_signed_in(tmp_path: Path) -> None:
    line = one_line_error(physician(tmp_path, "show", VISIT))
    assert "not signed in" in line and "telemed physician login" in line
    line = one_line_error(physician(tmp_path, "show", VISIT, "--hospital", "north"))
    assert "'north'" in line
    out = tmp_path / "f.y4m"
    line = one_line_error(
        physician(tmp_path, "frame", VISIT, "--camera", "1", "--index", "0", str(out))
    )
    assert "not signed in" in line and not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--camera", "7", "--index", "0", "out.y4m"], "--camera must be 1, 2, 3 or 4"),
        (["--camera", "x", "--index", "0", "out.y4m"], "--camera must be 1, 2, 3 or 4"),
        (["--index", "0", "out.y4m"], "--camera N (1..4) is required"),
        (["--camera", "2", "--index", "-1", "out.y4m"], "--index must be"),
        (["--camera", "2", "--index", "0", "out.jpg"], "OUT must end in .y4m or .png"),
        (["--camera", "2", "--index", "0", "o.png", "--mask-out", "m.bmp"], "--mask-out"),
    ],
)
def test_bad_frame_arguments(tmp_path: Path, args: list[str], message: str) -> None:
    line = one_line_error(physician(tmp_path, "frame", VISIT, *args))
    assert message in line


def test_bad_visit_id(tmp_path: Path) -> None:
    assert "VISIT_ID must be a visit id" in one_line_error(physician(tmp_path, "show", "v1"))


def test_login_errors(tmp_path: Path, closed_port: int) -> None:
    url = f"https://127.0.0.1:{closed_port}"
    line = one_line_error(physician(tmp_path, "login", "--url", url, "--user", "dr"))
    assert "TELEMED_PASSWORD" in line  # no password and no terminal to ask on
    pw = {"TELEMED_PASSWORD": "not-on-the-command-line"}
    line = one_line_error(physician(tmp_path, "login", "--url", "ftp://x", "--user", "dr", **pw))
    assert "--url must be an https:// URL" in line
    line = one_line_error(physician(tmp_path, "login", "--url", url, "--user", "dr", **pw))
    assert "cannot reach" in line and url in line
    bad_ca = tmp_path / "ca.pem"
    bad_ca.write_text("not a certificate")
    line = one_line_error(
        physician(tmp_path, "login", "--url", url, "--user", "dr", "--ca-file", str(bad_ca), **pw)
    )
    assert "holds no PEM certificate" in line
    assert not (tmp_path / "sessions.json").exists()


def test_the_telemed_command_has_the_group(tmp_path: Path) -> None:
    r = run_telemed("physician", "frame", VISIT, "--camera", "5", "--index", "0", "o.y4m",
                    env=_env(tmp_path))  # fmt: skip
    assert "--camera must be 1, 2, 3 or 4" in one_line_error(r)
    r = run_telemed("physician", "logout", env=_env(tmp_path))
    assert "not signed in" in one_line_error(r)
