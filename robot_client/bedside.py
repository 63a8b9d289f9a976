"""The bedside confirmation of the right patient, before capture.

The nurse escorting the booking shows the patient's wristband to a camera: the robot reads
its QR code (OpenCV's QR detectors on the luma of every camera's picture) and
checks that it names the booking's patient (:mod:`shared.protocol.wristband`: a
``urn:uuid:`` patient token the robot checks itself, or the hospital's MRN, which the file
server checks when the visit opens). Or she confirms on the robot's screen (modelled by a
prompt on the terminal: ``yes`` confirms, ``no`` stops the visit).

What is recorded with the visit (the server stores it on the encounter): how (``qr``,
``screen`` or ``none``), when, and who: the booking's nurse. A code naming another patient
stops the visit before anything is captured; the server, when the robot reaches it, refuses
the visit and audits the refusal. Settings (:class:`robot_client.config.RobotSettings`):
``bedside`` (``qr``, ``screen``, ``qr+screen``, ``off``), ``require_bedside`` (production:
no confirmation, no visit), ``bedside_scan_s``, ``bedside_screen_s``,
``bedside_verdict_s``; the simulator shows ``sim_wristband`` to camera 1.

Codes are PHI: logs say which kind of code was read and the verdict, never the code.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import sys
import threading
import time
from concurrent.futures import Executor
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any, Literal, TextIO

import cv2
import numpy as np

from robot_client.config import RobotSettings
from robot_client.sources import Picture
from shared.errors import TelemedError
from shared.protocol.wristband import (
    Verdict,
    WristbandCode,
    WristbandError,
    local_verdict,
    parse_code,
)

log = logging.getLogger(__name__)
#: The spool record kind that keeps a visit's confirmation until the server holds it.
RECORD_KIND = "bedside"
Method = Literal["qr", "screen", "none"]


class BedsideError(TelemedError):
    """The visit does not start: the bedside confirmation failed."""

    exit_code = 5
    status = 409
    title = "Bedside confirmation failed"
    slug = "bedside"


class WrongPatient(BedsideError):
    """The wristband (or the nurse) says this is not the booking's patient."""

    title = "Wrong patient"
    slug = "wrong-patient"


class NotConfirmed(BedsideError):
    """No confirmation, and the settings require one (``TELEMED_ROBOT_REQUIRE_BEDSIDE``)."""

    exit_code = 6
    title = "Patient not confirmed at the bedside"
    slug = "bedside-required"


class VerdictUnavailable(BedsideError):
    """A code only the server can check was read, and the server was not reached."""

    exit_code = 6
    title = "Wristband not checked"
    slug = "bedside-unchecked"


@dataclass(frozen=True, slots=True)
class Confirmation:
    """How the patient was confirmed at the bedside.

    Attributes
    ----------
    method : {"qr", "screen", "none"}
    verdict : {"match", "mismatch", "server"} or None
        What the robot could tell (``server``: an MRN, checked when the visit opens);
        None for ``none``.
    code : str or None
        The wristband's text (``qr``; PHI: spooled sealed, never logged).
    confirmed_at : float or None
        Robot clock, Unix seconds.
    """

    method: Method
    verdict: Verdict | None = None
    code: str | None = None
    confirmed_at: float | None = None

    def wire(self) -> dict[str, Any]:
        """The ``bedside`` field of ``open_visit``."""
        return {"method": self.method, "code": self.code, "confirmed_at": self.confirmed_at}

    def body(self) -> dict[str, Any]:
        """The spool record (sealed there)."""
        return {**self.wire(), "verdict": self.verdict}

    @classmethod
    def from_body(cls, body: dict[str, Any]) -> Confirmation:
        return cls(body["method"], body.get("verdict"), body.get("code"), body.get("confirmed_at"))


# ------------------------------------------------------------------------------- decoding


def decode_codes(pictures: list[Picture]) -> list[str]:
    """Every QR code's text in the pictures' luma (cameras in order, duplicates kept;
    codes that do not decode are skipped).

    OpenCV's ArUco-based QR detector (``cv2.QRCodeDetectorAruco``) first: it finds codes
    at module sizes and positions where the classic ``cv2.QRCodeDetector`` misses about
    a third (measured on rendered codes of 2-7 px per module); the classic one where it
    finds none.
    """
    detectors = (cv2.QRCodeDetectorAruco(), cv2.QRCodeDetector())
    found: list[str] = []
    for picture in pictures:
        luma = np.ascontiguousarray(picture.planes[0])
        for detector in detectors:
            try:
                ok, texts, _points, _ = detector.detectAndDecodeMulti(luma)
            except cv2.error:
                continue
            texts = [t for t in texts if t] if ok else []
            if texts:
                found.extend(texts)
                break
    return found


def read_codes(texts: list[str]) -> list[tuple[str, WristbandCode]]:
    """The distinct patient codes among decoded texts, as ``(text, code)`` (texts that
    are no patient code are dropped, and logged without their content)."""
    seen: dict[WristbandCode, str] = {}
    for text in texts:
        try:
            code = parse_code(text)
        except WristbandError as exc:
            log.info("bedside: a code in view is no patient code (%s)", exc)
            continue
        seen.setdefault(code, text)
    return [(text, code) for code, text in seen.items()]


async def scan(source: Any, seconds: float, executor: Executor | None = None) -> list[str]:
    """Look at the cameras for up to ``seconds`` (at least once): the codes of the first
    view that shows any (empty: none, or the source cannot show a view outside the
    visit's frames)."""
    view = getattr(source, "bedside_view", None)
    if not callable(view):
        return []
    loop = asyncio.get_running_loop()
    deadline = time.monotonic() + seconds
    while True:
        pictures = await loop.run_in_executor(executor, view)
        if pictures:
            texts = await loop.run_in_executor(executor, decode_codes, pictures)
            if texts:
                return texts
        if time.monotonic() >= deadline:
            return []
        await asyncio.sleep(0.1)


# ------------------------------------------------------------------------------- the screen


def _prompt_text(booking: dict[str, Any]) -> str:
    start = str(booking.get("starts_at", ""))
    try:
        when = datetime.fromisoformat(start.replace("Z", "+00:00")).astimezone(UTC)
        start = when.strftime("%H:%M UTC")
    except ValueError:
        pass
    return (
        f"bedside: is this the patient of booking {str(booking.get('id', ''))[:8]} "
        f"at {start}? [yes/no] "
    )


async def ask_screen(
    booking: dict[str, Any],
    wait_s: float,
    stdin: TextIO | None = None,
    out: TextIO | None = None,
) -> bool | None:
    """The nurse's answer on the robot's screen (the terminal): True for ``yes``, False for
    ``no``, None without an answer within ``wait_s`` seconds (or at end of input)."""
    stdin = stdin or sys.stdin
    out = out or sys.stderr
    loop = asyncio.get_running_loop()
    answer: asyncio.Future[str] = loop.create_future()

    def settle(line: str) -> None:
        if not answer.done():
            answer.set_result(line)

    def read() -> None:  # a daemon thread: a line never typed must not hold the exit
        try:
            line = stdin.readline()
        except (OSError, ValueError):
            line = ""
        with contextlib.suppress(RuntimeError):  # the loop is gone: nobody waits
            loop.call_soon_threadsafe(settle, line)

    out.write(_prompt_text(booking))
    out.flush()
    threading.Thread(target=read, name="bedside-screen", daemon=True).start()
    try:
        line = await asyncio.wait_for(answer, wait_s)
    except TimeoutError:
        return None
    word = line.strip().lower()
    if word in ("y", "yes"):
        return True
    if word in ("n", "no"):
        return False
    return None


# ------------------------------------------------------------------------------- confirming


async def confirm(
    source: Any,
    booking: dict[str, Any],
    settings: RobotSettings,
    executor: Executor | None = None,
    *,
    stdin: TextIO | None = None,
) -> Confirmation:
    """Confirm the booking's patient at the bedside.

    Parameters
    ----------
    source : FrameSource
        The cameras (a source with ``bedside_view()`` can show one; others cannot).
    booking : dict
        The booking (its ``patient_id``, ``id``, ``starts_at``).
    settings : RobotSettings
    executor : Executor, optional
        Where the decoding runs.
    stdin : TextIO, optional
        The screen's input (default: standard input).

    Returns
    -------
    Confirmation
        ``qr`` with the robot's verdict (a ``mismatch`` is for the caller to report to
        the server and stop), ``screen``, or ``none``.

    Raises
    ------
    WrongPatient
        Several different codes in view, or the nurse answered ``no``.
    NotConfirmed
        Nothing confirmed and ``require_bedside`` is set.
    """
    mode = settings.bedside
    if "qr" in mode:
        codes = read_codes(await scan(source, settings.bedside_scan_s, executor))
        if len(codes) > 1:
            raise WrongPatient(
                f"{len(codes)} different wristband codes in view: show the cameras one "
                "wristband; the visit is stopped, nothing was captured"
            )
        if codes:
            text, code = codes[0]
            verdict = local_verdict(code, str(booking["patient_id"]))
            log.info("bedside: wristband read (%s code): %s", code.kind, verdict)
            return Confirmation("qr", verdict, text, time.time())
        log.info("bedside: no wristband code in view")
    if "screen" in mode:
        answer = await ask_screen(booking, settings.bedside_screen_s, stdin)
        if answer is False:
            log.warning("bedside: the nurse did not confirm the patient on the screen")
            raise WrongPatient(
                "the nurse answered no on the robot's screen: the visit is stopped, "
                "nothing was captured"
            )
        if answer:
            log.info("bedside: confirmed on the screen")
            return Confirmation("screen", "match", None, time.time())
        log.info("bedside: no answer on the screen")
    if settings.require_bedside:
        raise NotConfirmed(
            "the patient was not confirmed at the bedside (no wristband code in view, no "
            "confirmation on the screen) and the settings require it "
            "(TELEMED_ROBOT_REQUIRE_BEDSIDE): the visit does not start"
        )
    log.info("bedside: visit not confirmed at the bedside")
    return Confirmation("none")
