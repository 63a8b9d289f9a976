"""The embedded data at rest: ``admin init`` and ``admin serve`` keep the workdir 0700 and the
database files (with their ``-wal`` and ``-shm``) 0600 whatever the caller's umask, and say so
loudly at start-up when a workdir or database is readable by other users (issue 13: any local
user read MRNs and names from a 0644 ``telemed.db`` in a 0755 folder)."""

from __future__ import annotations

import os
import queue
import sqlite3
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

from admin.launcher import free_port

TELEMED = [sys.executable, "-m", "shared.cli_entry"]
ENV = {
    **os.environ,
    "TELEMED_ADMIN_PASSWORD": "correct-horse-battery-staple",
    "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
    "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
    "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
}
ENV.pop("TELEMED_DATABASE_URL", None)
ENV.pop("TELEMED_WORKDIR", None)
EXPOSED = "readable by other users"


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _init(workdir: Path) -> subprocess.CompletedProcess[str]:
    """``telemed admin init`` under the usual permissive umask (022)."""
    return subprocess.run(  # noqa: S603
        [*TELEMED, "admin", "init", "--workdir", str(workdir)],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=ENV,
        umask=0o022,
    )


def test_init_makes_the_workdir_and_database_files_private(tmp_path: Path) -> None:
    workdir = tmp_path / "w"
    proc = _init(workdir)
    assert proc.returncode == 0, proc.stderr
    assert EXPOSED not in proc.stderr
    db = workdir / "telemed.db"
    assert oct(_mode(workdir)) == oct(0o700)
    assert oct(_mode(db)) == oct(0o600)
    con = sqlite3.connect(db)  # WAL (set by the service): -wal and -shm appear on a write
    try:
        con.execute("CREATE TABLE zz_probe (x)")
        con.commit()
        for suffix in ("-wal", "-shm"):
            side = workdir / f"telemed.db{suffix}"
            assert side.exists(), suffix
            assert oct(_mode(side)) == oct(0o600), suffix
    finally:
        con.close()


def test_init_warns_about_a_workdir_and_database_others_can_read(tmp_path: Path) -> None:
    workdir = tmp_path / "w"
    assert _init(workdir).returncode == 0
    workdir.chmod(0o755)
    (workdir / "telemed.db").chmod(0o644)
    proc = _init(workdir)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if EXPOSED in ln]
    assert any(str(workdir.resolve()) in ln and "0755" in ln for ln in lines), proc.stderr
    assert any("telemed.db" in ln and "0644" in ln for ln in lines), proc.stderr


def test_serve_warns_at_start_up(tmp_path: Path) -> None:
    workdir = tmp_path / "w"
    assert _init(workdir).returncode == 0
    workdir.chmod(0o750)
    (workdir / "telemed.db").chmod(0o640)
    proc = subprocess.Popen(  # noqa: S603
        [*TELEMED, "admin", "serve", "--workdir", str(workdir), "--no-tls"]
        + ["--port", str(free_port())],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        env=ENV,
        umask=0o022,
    )
    lines: queue.Queue[str] = queue.Queue()

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.put(line)

    threading.Thread(target=pump, daemon=True).start()
    seen: list[str] = []
    deadline = time.monotonic() + 120  # a readiness line ends the wait, not this
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                line = lines.get(timeout=1)
            except queue.Empty:
                continue
            seen.append(line)
            if "Application startup complete" in line or "Uvicorn running" in line:
                break
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    text = "".join(seen)
    assert any(EXPOSED in ln and "0750" in ln for ln in seen), text
    assert any(EXPOSED in ln and "telemed.db" in ln and "0640" in ln for ln in seen), text
