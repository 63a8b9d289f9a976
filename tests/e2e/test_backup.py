"""A backup taken while a visit is being ingested, restored to a new installation that serves
every unit acknowledged before it (issue 20's must), on SQLite and on PostgreSQL.

Real processes throughout: the admin service, the file server and the robot run as in a
hospital; ``telemed server backup`` runs beside them mid-visit; ``telemed server restore``
writes a new workdir (and, on PostgreSQL, an empty new database); a new admin service and
file server start on it and the physician downloads the visit from them.
"""

from __future__ import annotations

import asyncio
import json
import re
import shutil
import time
import uuid
from pathlib import Path

import pytest

from tests.conftest import PG_URL, _pg_exec, _with_db
from tests.e2e.hospital import DOCTOR_PW, Hospital, frames

pytestmark = pytest.mark.slow

PASSPHRASE = "e2e backup passphrase 1"
_OPENED = re.compile(r"visit opened ([0-9a-f-]{36})")


def _physician(h: Hospital, home: Path) -> dict[str, str]:
    env = {"TELEMED_PASSWORD": DOCTOR_PW, "TELEMED_PHYSICIAN_HOME": str(home),
           "PYTHON_KEYRING_BACKEND": "keyring.backends.fail.Keyring",
           "TELEMED_DOWNLOAD_PASSPHRASE": "e2e download passphrase"}  # fmt: skip
    h.cli("physician", "login", "--url", h.server_url, "--user", "dr.e2e",
          "--ca-file", str(h.ca), env=env)  # fmt: skip
    return env


def _wait_opened(h: Hospital, limit: float = 90) -> str:
    end = time.monotonic() + limit
    while time.monotonic() < end:
        if m := _OPENED.search(h.log("robot-0")):
            return m.group(1)
        assert h.procs["robot-0"].poll() is None, h.log("robot-0")[-1500:]
        time.sleep(0.2)
    raise AssertionError(f"no visit opened: {h.log('robot-0')[-1500:]}")


def _one_line_error(r: object) -> str:
    stderr = str(getattr(r, "stderr", "")).strip()
    assert "Traceback" not in stderr and len(stderr.splitlines()) == 1, stderr
    return stderr


def test_backup_while_ingesting_restores_every_acknowledged_frame(
    tmp_path: Path, db_url: str, backend: str
) -> None:
    h = Hospital(tmp_path / "north", database_url=db_url if backend != "sqlite" else None)
    h.root.mkdir()
    target_url = None
    if backend == "postgresql":
        name = f"telemed_restore_{uuid.uuid4().hex[:10]}"
        asyncio.run(_pg_exec(f'CREATE DATABASE "{name}"'))  # empty: no schema
        target_url = _with_db(PG_URL, name)
    restored = Hospital(tmp_path / "restored", database_url=target_url)
    restored.root.mkdir()
    backup = tmp_path / "backup"
    secret = {"TELEMED_BACKUP_PASSPHRASE": PASSPHRASE}
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=30)  # the backup (two CLI runs) ends inside it, loaded or not
        visit = _wait_opened(h)
        time.sleep(4)
        # What the server holds now: at least every unit it has acknowledged.
        before = frames(h.js("server", "manifest", visit, "--workdir", str(h.workdir)))
        assert sum(len(v) for k, v in before.items() if k.startswith("camera-")) >= 40
        summary = h.js("server", "backup", str(backup), "--workdir", str(h.workdir), env=secret)
        assert h.procs["robot-0"].poll() is None, "the visit ended before the backup did"
        assert summary["objects"] > 0 and summary["missing"] == []
        assert summary["database"] == backend
        result = h.robot_result(0)
        assert result["complete"] and result["visit"] == visit
        after = frames(h.js("server", "manifest", visit, "--workdir", str(h.workdir)))
        h.stop()

        # A damaged backup or a wrong passphrase is refused before anything is written.
        wrong = restored.cli("server", "restore", str(backup), "--workdir",
                             str(restored.workdir), ok=False,
                             env={"TELEMED_BACKUP_PASSPHRASE": "not the passphrase"})  # fmt: skip
        assert wrong.returncode == 3 and "passphrase" in _one_line_error(wrong)
        damaged = tmp_path / "damaged"
        shutil.copytree(backup, damaged)
        victim = max((p for p in (damaged / "objects").rglob("*") if p.is_file()),
                     key=lambda p: p.stat().st_size)  # fmt: skip
        blob = bytearray(victim.read_bytes())
        blob[len(blob) // 2] ^= 0x01
        victim.write_bytes(bytes(blob))
        bad = restored.cli("server", "restore", str(damaged), "--workdir",
                           str(restored.workdir), ok=False, env=secret)  # fmt: skip
        assert bad.returncode == 3 and "differs from the manifest" in _one_line_error(bad)
        assert not restored.workdir.exists()

        report = restored.js("server", "restore", str(backup), "--workdir",
                             str(restored.workdir), env=secret)  # fmt: skip
        assert report["scrub"]["objects"] == summary["objects"]
        assert report["scrub"]["corrupt"] == [] and report["scrub"]["missing"] == []
        # The restored installation: its own admin service and file server, same staff.
        restored.ids = h.ids
        restored.start_admin()
        restored.start_server()
        got = frames(restored.js("server", "manifest", visit, "--workdir",
                                 str(restored.workdir)))  # fmt: skip
        for stream, units in before.items():
            have = dict(got.get(stream, []))
            assert all(have.get(i) == sha for i, sha in units), stream  # every one, same bytes
            assert set(have.items()) <= set(after[stream])  # nothing the original lacks
        env = _physician(restored, tmp_path / "doctor")
        copy = restored.js("physician", "download", visit, str(tmp_path / "copy"), env=env)
        assert copy["units"] == {s: len(u) for s, u in got.items()}  # every unit served
        for cam in range(1, 5):
            index = max(i for i, _ in before[f"camera-{cam}"])
            restored.cli("physician", "frame", visit, "--camera", str(cam), "--index",
                         str(index), str(tmp_path / f"c{cam}.png"), env=env)  # fmt: skip
            assert (tmp_path / f"c{cam}.png").stat().st_size > 1000
        audit = restored.cli("admin", "audit", "verify", "--workdir", str(restored.workdir))
        assert json.loads(audit.stdout)["ok"] is True
        # A restore never overwrites: the now non-empty workdir is refused.
        again = restored.cli("server", "restore", str(backup), "--workdir",
                             str(restored.workdir), ok=False, env=secret)  # fmt: skip
        assert again.returncode != 0 and "not empty" in _one_line_error(again)
    finally:
        h.stop()
        restored.stop()
        if target_url is not None:
            asyncio.run(_pg_exec(f'DROP DATABASE IF EXISTS "{target_url.rpartition("/")[2]}" '
                                 "WITH (FORCE)"))  # fmt: skip
