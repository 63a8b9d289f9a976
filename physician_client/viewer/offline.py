"""The viewer on a downloaded visit, with no hospital: ``telemed physician open DIR``.

:class:`OfflineClient` answers the viewer app's calls (:mod:`.app`) from an
:class:`~physician_client.download.OpenedDownload` instead of the network: the visit JSON
(its measurements; ``previous_visit`` is ``null``, that visit is not in the download), the
manifest, frames and ROI masks decoded locally as the file server decodes them
(:mod:`shared.codec.frames`), the comments as they were at the download, the patient and the
visit listed once. Anything that would reach a hospital (a new comment, a request to the
robot, the live view, any other request) is refused with :class:`Offline`; the client's
HTTP transport refuses every request too, so nothing leaves the computer.
:class:`OfflineHospitals` stands in for the sign-ins: one "hospital", the download's.
Decoded frames stay in memory (:class:`~.media.FrameCache`), as online.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

import httpx

from physician_client.client import FrameData, PhysicianClient
from physician_client.download import OpenedDownload
from physician_client.hospitals import Gathered, HospitalFailure, Hospitals, failure_kind
from physician_client.session import NotSignedIn, Session
from shared.codec.frames import mask_png, to_png, to_y4m
from shared.errors import NotFoundError, TelemedError

T = TypeVar("T")
#: The URL an offline client names (never asked: every request is refused).
OFFLINE_URL = "http://offline.invalid"


class Offline(TelemedError):
    """The viewer shows a downloaded copy: nothing can be sent to the hospital."""

    status = 409
    title = "Offline copy"
    slug = "offline"


def _refuse(request: httpx.Request) -> httpx.Response:
    raise httpx.ConnectError("the offline viewer sends nothing to a hospital", request=request)


def _fps(frames: list[Any]) -> float:
    """A stream's frame rate from its capture times (30 when it cannot be told)."""
    from datetime import datetime

    try:
        first, last = frames[0], frames[-1]
        t0 = datetime.fromisoformat(str(first.captured_at).replace("Z", "+00:00"))
        t1 = datetime.fromisoformat(str(last.captured_at).replace("Z", "+00:00"))
        seconds = (t1 - t0).total_seconds()
        if seconds > 0 and last.index > first.index:
            return float(max(1, round((last.index - first.index) / seconds)))
    except (IndexError, ValueError):
        pass
    return 30.0


class OfflineClient(PhysicianClient):
    """A :class:`PhysicianClient` whose records are the download's.

    Parameters
    ----------
    opened : OpenedDownload
        The verified download.
    """

    def __init__(self, opened: OpenedDownload) -> None:
        far = time.time() + 10 * 365 * 86400
        session = Session(opened.hospital, OFFLINE_URL, OFFLINE_URL, "", None, "offline", far,
                          "offline", far)  # fmt: skip
        super().__init__(session, transport=httpx.MockTransport(_refuse))
        self.opened = opened
        self.record = opened.record

    # --- nothing reaches a hospital ------------------------------------------------------

    async def refresh(self) -> None:
        """Nothing to renew."""

    async def request(self, method: str, path: str, **_: Any) -> httpx.Response:
        """Refused: the viewer is offline."""
        raise Offline("this is an offline copy of the visit: nothing is sent to the hospital")

    async def robot_request(self, visit_id: str, what: str, **_: Any) -> Any:
        """Refused: there is no robot to reach offline."""
        raise Offline("this is an offline copy of the visit: the robot cannot be reached")

    async def add_comment(self, visit_id: str, body: str) -> Any:
        """Refused: comments are written at the hospital."""
        raise Offline("this is an offline copy: comments are written online (telemed "
                      "physician comment)")  # fmt: skip

    async def logout(self) -> bool:
        """Nothing to end."""
        return False

    # --- the download's records ----------------------------------------------------------

    def _visit_id(self, visit_id: str) -> str:
        if str(visit_id) != self.opened.visit_id:
            raise NotFoundError("the download holds another visit")
        return self.opened.visit_id

    def _patient_id(self) -> str:
        view = self.record.get("visit") or {}
        return str((view.get("visit") or {}).get("patient_id") or "")

    async def visit(self, visit_id: str) -> Any:
        """The visit JSON as downloaded (``previous_visit`` null: not in the download)."""
        self._visit_id(visit_id)
        view = dict(self.record.get("visit") or {})
        view["previous_visit"] = None
        return view

    async def manifest(self, visit_id: str) -> Any:
        """The server's manifest as it was at the download."""
        self._visit_id(visit_id)
        return self.opened.server_manifest

    async def frame(self, visit_id: str, stream: str, index: int, fmt: str = "png") -> FrameData:
        """One frame decoded here: RGB PNG, or (``fmt`` ``"y4m"``) the planes exactly."""
        self._visit_id(visit_id)
        planes, mask, captured = await asyncio.to_thread(self.opened.frame, stream, index)
        if fmt == "y4m":
            rate = _fps(self.opened.units.get(stream) or [])
            data = await asyncio.to_thread(to_y4m, planes, rate)
            return FrameData(data, "video/x-yuv4mpeg", bool(mask.any()), captured)
        data = await asyncio.to_thread(to_png, planes)
        return FrameData(data, "image/png", bool(mask.any()), captured)

    async def roi_mask(self, visit_id: str, stream: str, index: int) -> bytes:
        """The frame's exact-ROI mask PNG."""
        self._visit_id(visit_id)
        _, mask, _ = await asyncio.to_thread(self.opened.frame, stream, index)
        return await asyncio.to_thread(mask_png, mask)

    async def unit(self, visit_id: str, stream: str, index: int) -> bytes:
        """The raw unit, as downloaded (checked against the manifest)."""
        self._visit_id(visit_id)
        return await asyncio.to_thread(self.opened.unit, stream, index)

    async def patients(self) -> list[Any]:
        """The download's patient."""
        patient = self.record.get("patient")
        if isinstance(patient, dict):
            return [patient]
        return [{"id": self._patient_id(), "family_name": "(patient)", "given_name": "",
                 "identifier": ""}]  # fmt: skip

    async def patient_visits(self, patient_id: str) -> list[Any]:
        """The downloaded visit, when ``patient_id`` is its patient's."""
        if str(patient_id) != self._patient_id():
            raise NotFoundError("the download holds another patient's visit")
        return await self.visits()

    async def visits(self) -> list[Any]:
        """The downloaded visit (the admin service's listing entry)."""
        summary = self.record.get("admin_visit")
        if isinstance(summary, dict):
            return [summary]
        view = (self.record.get("visit") or {}).get("visit") or {}
        return [{k: view.get(k) for k in ("id", "patient_id", "status", "period_start")}]

    async def comments(self, visit_id: str) -> list[Any]:
        """The visit's comments as they were at the download."""
        self._visit_id(visit_id)
        return list(self.record.get("comments") or [])


class OfflineHospitals(Hospitals):
    """One "hospital": the download, named as the hospital it came from.

    Parameters
    ----------
    opened : OpenedDownload
        The verified download.
    """

    def __init__(self, opened: OpenedDownload) -> None:  # no sign-ins: no super().__init__
        self.name = opened.hospital
        self.offline_client = OfflineClient(opened)

    def names(self) -> list[str]:
        """The download's hospital."""
        return [self.name]

    def default(self) -> str:
        """The download's hospital."""
        return self.name

    async def client(self, hospital: str | None = None) -> PhysicianClient:
        """The offline client (another hospital's name: not signed in, offline)."""
        if hospital not in (None, self.name):
            raise NotSignedIn(f"this offline viewer shows only the download from {self.name!r}")
        return self.offline_client

    async def forget(self, hospital: str) -> None:
        """Nothing to forget."""

    async def call(
        self, hospital: str | None, action: Callable[[PhysicianClient], Awaitable[T]]
    ) -> T:
        """``action`` with the offline client."""
        return await action(await self.client(hospital))

    async def gather(
        self, action: Callable[[PhysicianClient], Awaitable[T]], *, limit_s: float | None = None
    ) -> Gathered[T]:
        """``action`` with the offline client, its failure kept apart."""
        out: Gathered[T] = Gathered()
        try:
            out.answers[self.name] = await action(self.offline_client)
        except TelemedError as exc:
            out.failures.append(HospitalFailure(self.name, str(exc), failure_kind(exc)))
        return out

    async def aclose(self) -> None:
        """Close the (unused) HTTP client."""
        await self.offline_client.aclose()
