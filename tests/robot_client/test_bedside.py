"""The bedside confirmation: QR codes decoded from camera pictures (the simulator's wristband,
a file's first frame), the verdicts, the screen, the settings that require it."""

from __future__ import annotations

import io
import json
import time
import uuid
from pathlib import Path
from typing import Any, TextIO, cast

import numpy as np
import pytest

from robot_client.agenda import AdminLink
from robot_client.bedside import (
    Confirmation,
    NotConfirmed,
    VerdictUnavailable,
    WrongPatient,
    ask_screen,
    confirm,
    decode_codes,
    read_codes,
)
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.daemon import BEDSIDE, VisitRun
from robot_client.pipeline import EncodedUnit
from robot_client.sources import FolderSource, Picture, SimSource, sim_rig
from robot_client.spool import Spool
from shared.protocol.wristband import token_for
from shared.security.tls import ensure_local_tls
from shared.sim.wristband import render_code, show_on_planes
from shared.vision import y4m

PATIENT = str(uuid.uuid4())
BOOKING = {"id": str(uuid.uuid4()), "patient_id": PATIENT, "starts_at": "2027-03-01T09:00:00Z"}


def _settings(**kw: Any) -> RobotSettings:
    return RobotSettings(bedside_scan_s=0.0, **kw)


class _Shown:
    """A source showing fixed pictures at the bedside."""

    def __init__(self, pictures: list[Picture] | None) -> None:
        self.pictures = pictures
        self.views = 0

    def bedside_view(self) -> list[Picture] | None:
        self.views += 1
        return self.pictures


def _pictures(sim: SimSource, *texts: str) -> list[Picture]:
    pictures = sim.bedside_view()
    for cam, text in enumerate(texts):
        planes = show_on_planes(pictures[cam].planes, text, 3, (40, 30))
        pictures[cam] = Picture(planes, 0.0, cam + 1, -1, False)
    return pictures


def test_render_and_decode_on_flat_and_noisy_pictures() -> None:
    rng = np.random.default_rng(1)
    for text in ("MRN-1001", token_for(PATIENT)):
        for module in (2, 3, 4, 6):
            y = np.clip(rng.normal(150, 8, (240, 320)), 0, 255).astype(np.uint8)
            uv = np.full((120, 160), 128, np.uint8)
            planes = show_on_planes((y, uv, uv), text, module, (10, 20))
            assert decode_codes([Picture(planes, 0.0, 1, 0, False)]) == [text], (text, module)
    code = render_code("MRN-1001", 2)
    assert code.shape[0] == code.shape[1] and set(np.unique(code)) == {0, 255}
    with pytest.raises(ValueError):
        render_code("", 2)


def test_sim_shows_the_wristband_outside_the_visit_frames(sim: SimSource) -> None:
    assert decode_codes(sim.bedside_view()) == []  # nobody holds a code up
    sim.wristband = "MRN-1001"
    try:
        view = sim.bedside_view()
        assert [p.index for p in view] == [-1] * 4 and not any(p.laser_on for p in view)
        assert decode_codes(view) == ["MRN-1001"]  # camera 1 sees it
        assert decode_codes(sim.frame(0)) == []  # the visit's frames never show it
    finally:
        sim.wristband = None


def test_read_codes_drops_garbage_and_duplicates() -> None:
    texts = ["MRN-1", "MRN-1", "\x01bad", token_for(PATIENT)]
    assert [t for t, _ in read_codes(texts)] == ["MRN-1", token_for(PATIENT)]


async def test_confirm_verdicts(sim: SimSource) -> None:
    cases = [
        (token_for(PATIENT), "match"),
        (token_for(uuid.uuid4()), "mismatch"),
        ("MRN-1001", "server"),
    ]
    for text, verdict in cases:
        got = await confirm(_Shown(_pictures(sim, text)), BOOKING, _settings())
        assert (got.method, got.verdict, got.code) == ("qr", verdict, text)
        assert got.confirmed_at is not None
        assert got.wire() == {"method": "qr", "code": text, "confirmed_at": got.confirmed_at}
        assert Confirmation.from_body(json.loads(json.dumps(got.body()))) == got
    with pytest.raises(WrongPatient, match="2 different wristband codes"):
        await confirm(_Shown(_pictures(sim, "MRN-1001", "MRN-1002")), BOOKING, _settings())


async def test_unattended_and_required(sim: SimSource) -> None:
    nothing = _Shown(sim.bedside_view())
    got = await confirm(nothing, BOOKING, _settings())
    assert got == Confirmation("none") and got.wire()["method"] == "none"
    assert await confirm(object(), BOOKING, _settings()) == Confirmation("none")  # no view
    with pytest.raises(NotConfirmed, match="REQUIRE_BEDSIDE"):
        await confirm(nothing, BOOKING, _settings(require_bedside=True))
    off = _Shown(_pictures(sim, token_for(PATIENT)))
    assert (await confirm(off, BOOKING, _settings(bedside="off"))).method == "none"
    assert off.views == 0
    shown = _Shown(_pictures(sim, token_for(PATIENT)))
    got = await confirm(shown, BOOKING, _settings(require_bedside=True))
    assert got.verdict == "match"


async def test_scan_keeps_looking_until_its_time_is_up() -> None:
    shown = _Shown(None)
    got = await confirm(shown, BOOKING, RobotSettings(bedside_scan_s=0.35))
    assert got.method == "none" and 3 <= shown.views <= 5  # every 0.1 s, at least once


async def test_screen() -> None:
    out = io.StringIO()
    assert await ask_screen(BOOKING, 5, io.StringIO("yes\n"), out) is True
    assert BOOKING["id"][:8] in out.getvalue() and "09:00 UTC" in out.getvalue()
    assert PATIENT not in out.getvalue()
    assert await ask_screen(BOOKING, 5, io.StringIO("No\n"), io.StringIO()) is False
    assert await ask_screen(BOOKING, 5, io.StringIO(""), io.StringIO()) is None  # end of input
    assert await ask_screen(BOOKING, 5, io.StringIO("maybe\n"), io.StringIO()) is None

    class Silent:
        def readline(self) -> str:
            time.sleep(1.0)
            return ""

    silent = cast(TextIO, Silent())
    assert await ask_screen(BOOKING, 0.1, silent, io.StringIO()) is None  # no answer in time
    s = _settings(bedside="screen")
    got = await confirm(object(), BOOKING, s, stdin=io.StringIO("y\n"))
    assert (got.method, got.verdict, got.code) == ("screen", "match", None)
    with pytest.raises(WrongPatient, match="answered no"):
        await confirm(object(), BOOKING, s, stdin=io.StringIO("n\n"))
    both = _settings(bedside="qr+screen")
    assert (await confirm(_Shown(None), BOOKING, both, stdin=io.StringIO("y\n"))).method == "screen"


def _folder(path: Path, text: str) -> list[np.ndarray]:
    w, h = 320, 240
    (path / "RIG.json").write_text(json.dumps(sim_rig(w, h)))
    header = y4m.parse_header(f"YUV4MPEG2 W{w} H{h} F10:1 Ip A1:1 C420jpeg".encode())
    first: list[np.ndarray] = []
    for n in range(1, 5):
        frames = []
        for k in range(3):
            y = np.full((h, w), 120 + k, np.uint8)
            uv = np.full((h // 2, w // 2), 128, np.uint8)
            planes = (y, uv, uv)
            if n == 2 and k == 0:  # the recording's first frame shows the wristband
                planes = show_on_planes(planes, text, 3, (50, 40))
            frames.append(planes)
        if n == 2:
            first = list(frames[0])
        with (path / f"camera-{n}.y4m").open("wb") as f:
            y4m.write_header(f, header)
            for planes in frames:
                y4m.write_frame(f, header, list(planes))
    return first


async def test_file_source_first_frame_shown_and_kept(tmp_path: Path) -> None:
    first = _folder(tmp_path, "MRN-1001")
    source = FolderSource(tmp_path, realtime=False)
    try:
        got = await confirm(source, BOOKING, _settings())
        assert (got.method, got.verdict) == ("qr", "server")
        shown = source.bedside_view()
        assert shown is not None and [p.index for p in shown] == [0] * 4
        frames = []
        while (pictures := await source.read()) is not None:
            frames.append(pictures)
        assert [s[0].index for s in frames] == [0, 1, 2]  # frame 0 shown and still captured
        for got_plane, want in zip(frames[0][1].planes, first, strict=True):
            np.testing.assert_array_equal(got_plane, want)
        assert source.bedside_view() is None
    finally:
        await source.aclose()


# ------------------------------------------------------------------ the daemon's side


def _creds(tmp_path: Path) -> Credentials:
    ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
    url = "https://127.0.0.1:9"  # nobody: the server is never reached here
    return Credentials(uuid.uuid4(), "R-1", "s", bytes(32), ca, url, url)


async def _confirmed(run: Any) -> bool:
    try:
        return bool(await run._confirm_bedside())
    finally:
        await run.http.aclose()
        await run.admin.aclose()
        for pool in (run.pool, run.analysis, run.spool_writer):
            pool.shutdown(wait=False)


async def test_daemon_spools_the_confirmation_and_reuses_it(tmp_path: Path, sim: SimSource) -> None:
    creds = _creds(tmp_path)
    spool = Spool(tmp_path / "spool", bytes(32), 1 << 24)
    settings = _settings(bedside_verdict_s=0.3)

    def run(source: Any, booking: dict[str, Any] = BOOKING) -> Any:
        return VisitRun(settings, creds, AdminLink(creds, creds.admin_url), spool, source,
                        booking, creds.server_url)  # fmt: skip

    try:
        first = run(_Shown(_pictures(sim, token_for(PATIENT))))
        assert await _confirmed(first) and first.bedside.verdict == "match"
        assert first.state == "positioning" and first._bedside_ready.is_set()
        kept = [(k, b) for _, k, b in spool.pending_records(BOOKING["id"])]
        assert kept == [(BEDSIDE, first.bedside.body())]  # sealed in the spool

        again = run(_Shown(None))  # a restart before the server had it: no second look
        assert await _confirmed(again) and again.bedside == first.bedside
        assert again._bedside_record == first._bedside_record

        spool.acknowledge_record(first._bedside_record)  # the server holds it, frames exist
        spool.put_units(BOOKING["id"], [EncodedUnit("camera-1", 0, b"u", True, 1.0)])
        resumed = run(_Shown(_pictures(sim, token_for(uuid.uuid4()))))
        assert await _confirmed(resumed) and resumed.bedside is None  # not looked at again

        other = {**BOOKING, "id": str(uuid.uuid4())}  # another patient's band, no server
        wrong = run(_Shown(_pictures(sim, token_for(uuid.uuid4()))), other)
        with pytest.raises(WrongPatient, match="another patient"):
            await _confirmed(wrong)
        assert wrong.last_error is not None and wrong.last_error[0] == "wrong-patient"

        mrn = {**BOOKING, "id": str(uuid.uuid4())}  # an MRN only the server can check
        unchecked = run(_Shown(_pictures(sim, "MRN-1001")), mrn)
        with pytest.raises(VerdictUnavailable, match="not reached"):
            await _confirmed(unchecked)
        assert unchecked.frames_captured == 0
    finally:
        spool.close()
