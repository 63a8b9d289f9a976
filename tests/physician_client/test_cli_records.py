"""``telemed physician patients | visits | compare | comment | comments | view`` through the
real command line: bad input is one line on standard error; ``view`` serves on 127.0.0.1,
prints ``viewer: URL`` and shows a hospital that does not answer as such."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from physician_client.session import Session, SessionStore
from tests.physician_client.test_cli import (
    VISIT,
    _env,
    closed_port,
    one_line_error,
    physician,
)

__all__ = ["closed_port"]  # the fixture


def _down_hospital(home: Path, port: int) -> None:
    """A saved sign-in to a hospital nobody answers for (``port`` refuses connections)."""
    store = SessionStore(home, use_keyring=False)
    store.save(Session("north", f"https://127.0.0.1:{port}", f"https://127.0.0.1:{port}", "dr",
                       None, "a", time.time() + 600, "r", time.time() + 900))  # fmt: skip


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["patients"], "not signed in"),
        (["visits"], "not signed in"),
        (["visits", "p1"], "PATIENT_ID must be a patient id"),
        (["compare", "v1"], "VISIT_ID must be a visit id"),
        (["compare", VISIT, "x"], "PREVIOUS_ID must be a visit id"),
        (["compare", VISIT, VISIT], "PREVIOUS_ID is VISIT_ID itself"),
        (["comments"], "VISIT_ID is required"),
        (["comment", VISIT], "TEXT (the comment; - reads standard input) is required"),
        (["comment", VISIT, "  "], "the comment is empty"),
        (["patients", "--all", "--hospital", "x"], "--hospital NAME or --all"),
        (["view", "--no-browser"], "not signed in"),
    ],
)
def test_bad_input(tmp_path: Path, args: list[str], message: str) -> None:
    assert message in one_line_error(physician(tmp_path, *args))


def test_a_hospital_that_does_not_answer(tmp_path: Path, closed_port: int) -> None:
    _down_hospital(tmp_path, closed_port)
    assert "cannot reach" in one_line_error(physician(tmp_path, "patients"))
    assert "no hospital answered" in one_line_error(physician(tmp_path, "patients", "--all"))
    assert "cannot reach" in one_line_error(physician(tmp_path, "comment", VISIT, "a note"))


def test_view_serves_on_loopback(tmp_path: Path, closed_port: int) -> None:
    _down_hospital(tmp_path, closed_port)
    proc = subprocess.Popen(  # noqa: S603
        [sys.executable, "-m", "physician_client", "view", "--no-browser"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
        env=_env(tmp_path), start_new_session=True,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("viewer: http://127.0.0.1:"), line
        url = line.split(" ", 1)[1].strip()
        base = url.split("/?", 1)[0]
        host = base.removeprefix("http://")
        with httpx.Client(base_url=base, follow_redirects=True) as browser:
            assert browser.get("/api/patients").status_code == 401  # no cookie yet
            r = browser.get("/", headers={"Host": f"localhost:{host.split(':')[1]}"})
            assert r.status_code == 421
            r = browser.get(url)
            assert r.status_code == 200 and 'data-testid="area-plot"' in r.text  # 303 -> /
            listed = browser.get("/api/patients").json()
            assert listed["patients"] == []
            assert [(e["hospital"], e["kind"]) for e in listed["errors"]] == [
                ("north", "unreachable")
            ]
            r = browser.post("/api/visits/" + VISIT + "/comments", json={"body": "x"},
                             headers={"Origin": base})  # fmt: skip
            assert r.status_code == 502 and r.headers["content-type"] == "application/problem+json"
        with httpx.Client() as other:  # the link is spent
            assert other.get(url).status_code == 403
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    assert "Traceback" not in err, err  # SIGTERM ends it cleanly
