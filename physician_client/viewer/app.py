"""The viewer's local app: the page, and an API that relays the hospitals' records to it.

The page (``static/``) talks only to this app; the app talks to each hospital's admin
service and file server with the physician's saved sign-in (:class:`Hospitals`), so no
token ever reaches the browser. Everything is behind :class:`~.guard.LocalGuard`.

==========================================================  ==================================
route                                                       answer
==========================================================  ==================================
``GET /``, ``GET /static/{file}``                           the page
``GET /api/session``                                        the hospitals signed in to;
                                                            ``offline``: a download shown
``GET /api/patients``                                       every hospital's patients, each
                                                            marked; failing hospitals apart
``GET /api/patients/{id}/visits``                           the patient's visits
``GET /api/patients/{id}/areas``                            wound area per visit + healing fit
``GET /api/visits/{id}``                                    the visit JSON (file server)
``GET /api/visits/{id}/manifest``                           compact manifest (media.py)
``GET /api/visits/{id}/frames/{camera}/{k}``                decoded frame, RGB PNG
``GET /api/visits/{id}/frames/{camera}/{k}/roi.png``        its exact-ROI mask
``GET /api/visits/{id}/registered/{camera}/{k}``            the previous visit's frame warped
                                                            onto this one (registration.py)
``GET|POST /api/visits/{id}/comments``                      comments (admin service)
``POST /api/visits/{id}/requests``                          to the robot: roi, sensors, key
``POST /api/visits/{id}/duplex/offer``                      the physician's camera and
                                                            microphone to the bedside: WebRTC
                                                            offer -> answer (duplex.py)
``DELETE /api/visits/{id}/duplex``                          hang up
``POST /api/visits/{id}/live/offer``                        WebRTC offer -> answer: the four
                                                            cameras and the audio (live.py)
``POST /api/visits/{id}/live/{camera}/offer``               WebRTC offer -> answer, one camera
==========================================================  ==================================

Every route takes ``?hospital=NAME``; without it the hospital a patient or visit was listed
from, else the first signed in to. Errors are RFC 9457 problem JSON: the hospital's refusal
keeps its status (403, 404, 409, 422), an unreachable hospital is 502, a sign-in that has
ended 401 with type ``urn:telemed:problem:not-signed-in``.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from importlib import resources
from typing import Annotated, Any, Literal, Protocol

import cv2
import numpy as np
from fastapi import FastAPI, Path, Query, Request
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field

from physician_client.client import ApiError, PhysicianClient, Unreachable
from physician_client.comparison import area_history, distance_summary
from physician_client.hospitals import Hospitals, with_hospital
from physician_client.session import NotSignedIn
from physician_client.viewer import radiology, registration
from physician_client.viewer.guard import LocalGuard
from physician_client.viewer.media import CachedFrame, FrameCache, compact_manifest
from shared.api.problems import install_problem_handlers, problem_response
from shared.errors import InputError, TelemedError

log = logging.getLogger(__name__)

#: The page's files and their media types.
STATIC_FILES = {
    "index.html": "text/html; charset=utf-8",
    "viewer.js": "text/javascript; charset=utf-8",
    "viewer.css": "text/css; charset=utf-8",
    "duplex.js": "text/javascript; charset=utf-8",
}
#: How long a visit's JSON is reused for registration scales, seconds.
VISIT_TTL_S = 5.0
#: Longest wait for one hospital's patient list before it is shown as failed, seconds.
HOSPITAL_LIMIT_S = 15.0

VisitId = Annotated[uuid.UUID, Path(description="the visit (encounter) id")]
PatientId = Annotated[uuid.UUID, Path(description="the patient id")]
SopUid = Annotated[
    str, Path(max_length=64, pattern=r"^[0-9]+(\.[0-9]+)*$", description="SOPInstanceUID")
]
CameraNo = Annotated[int, Path(ge=1, le=4, description="camera 1..4")]
FrameIndex = Annotated[int, Path(ge=0, le=2**62, description="the manifest's frame index")]
HospitalQ = Annotated[str | None, Query(max_length=200, description="the sign-in's name")]


class LiveBridge(Protocol):
    """What the live view needs of :class:`physician_client.live.LiveBridge`."""

    async def answer(self, visit_id: str, camera: int, sdp: str, type: str) -> tuple[str, str]:
        """The answer (SDP, type) to the browser's offer for one camera of a live visit."""
        ...

    async def answer_visit(self, visit_id: str, sdp: str, type: str) -> LiveAnswer:
        """The answer to the browser's offer for a live visit's cameras and audio."""
        ...

    async def aclose(self) -> None:
        """Stop every peer connection."""
        ...


class LiveAnswer(Protocol):
    """What :meth:`LiveBridge.answer_visit` returns (:class:`physician_client.live.LiveAnswer`)."""

    @property
    def sdp(self) -> str: ...
    @property
    def type(self) -> str: ...
    @property
    def streams(self) -> dict[str, str]: ...


LiveFactory = Callable[[PhysicianClient], LiveBridge]


class CommentBody(BaseModel):
    """A new version of a visit's comments."""

    model_config = ConfigDict(extra="forbid")
    body: str = Field(min_length=1, max_length=20_000)


class RobotRequestBody(BaseModel):
    """What the page asks of the visit's robot (the file server checks the rest)."""

    model_config = ConfigDict(extra="forbid")
    what: Literal["roi", "sensors", "key_frame"]
    stream: Literal["camera-1", "camera-2", "camera-3", "camera-4"] | None = None
    polygon: list[tuple[float, float]] | None = Field(default=None, min_length=3, max_length=256)


class OfferBody(BaseModel):
    """The browser's WebRTC offer."""

    model_config = ConfigDict(extra="forbid")
    sdp: str = Field(min_length=1, max_length=200_000)
    type: Literal["offer"]


class LiveUnavailable(TelemedError):
    """The live view cannot be offered (no WebRTC bridge installed)."""

    status = 501
    title = "Live view not available"
    slug = "live-unavailable"


def _default_live_factory(client: PhysicianClient) -> LiveBridge:
    try:
        from physician_client.live import LiveBridge as Bridge
    except ImportError as exc:
        raise LiveUnavailable(
            "this viewer has no live bridge; stored frames are shown instead"
        ) from exc
    bridge: LiveBridge = Bridge(client)
    return bridge


class ViewerState:
    """What the app keeps while it runs (all in memory).

    Parameters
    ----------
    hospitals : Hospitals
        The physician's sign-ins.
    first_hospital : str, optional
        Shown first (``telemed physician view --hospital``).
    live_factory : callable, optional
        Makes a hospital's live bridge (default: :class:`physician_client.live.LiveBridge`,
        imported when first needed).
    cache_bytes : int, optional
        Bound of the frame cache.
    offline : dict, optional
        What the page says of a downloaded visit shown offline (``telemed physician open``;
        ``None``: online).
    """

    def __init__(
        self,
        hospitals: Hospitals,
        *,
        first_hospital: str | None = None,
        live_factory: LiveFactory | None = None,
        cache_bytes: int | None = None,
        offline: dict[str, Any] | None = None,
    ) -> None:
        self.hospitals = hospitals
        self.first_hospital = first_hospital
        self.offline = offline
        self.frames = FrameCache(cache_bytes) if cache_bytes else FrameCache()
        self.where: dict[str, str] = {}  # patient or visit id -> hospital
        self.live_factory = live_factory or _default_live_factory
        self.bridges: dict[str, LiveBridge] = {}
        self._visits: dict[tuple[str, str], tuple[float, Any]] = {}
        self._bridge_lock = asyncio.Lock()

    def hospital(self, named: str | None, *ids: object) -> str | None:
        """The hospital to ask: ``named``, else where one of ``ids`` was listed, else the
        first sign-in (``None``: let :class:`Hospitals` pick)."""
        if named:
            return named
        for one in ids:
            found = self.where.get(str(one))
            if found:
                return found
        return self.first_hospital

    async def call(
        self, hospital: str | None, action: Callable[[PhysicianClient], Awaitable[Any]]
    ) -> Any:
        """``action`` at ``hospital``."""
        return await self.hospitals.call(hospital, action)

    async def visit(self, hospital: str | None, visit_id: str, fresh: bool = True) -> Any:
        """The visit's JSON (reused for :data:`VISIT_TTL_S` unless ``fresh``)."""
        key = (hospital or "", visit_id)
        held = self._visits.get(key)
        if not fresh and held is not None and time.monotonic() - held[0] < VISIT_TTL_S:
            return held[1]
        view = await self.call(hospital, lambda c: c.visit(visit_id))
        self._visits[key] = (time.monotonic(), view)
        return view

    async def frame(
        self, hospital: str | None, visit_id: str, stream: str, index: int, kind: str
    ) -> CachedFrame:
        """A decoded frame (``kind`` ``"png"``) or its ROI mask (``"roi"``), cached."""
        name = hospital or self.hospitals.default()

        async def fetch() -> CachedFrame:
            if kind == "roi":
                data = await self.call(name, lambda c: c.roi_mask(visit_id, stream, index))
                return CachedFrame(data, True, None)
            got = await self.call(name, lambda c: c.frame(visit_id, stream, index, "png"))
            return CachedFrame(got.data, got.exact, got.captured_at)

        return await self.frames.get((name, visit_id, stream, index, kind), fetch)

    async def bridge(self, hospital: str | None) -> LiveBridge:
        """The live bridge of ``hospital``, made on first use."""
        client = await self.hospitals.client(hospital)
        name = client.session.hospital
        async with self._bridge_lock:
            found = self.bridges.get(name)
            if found is None:
                found = self.bridges[name] = self.live_factory(client)
            return found

    async def aclose(self) -> None:
        """Stop the live bridges, close the hospitals' clients, forget the frames."""
        bridges, self.bridges = list(self.bridges.values()), {}
        for bridge in bridges:
            try:
                await bridge.aclose()
            except Exception:  # noqa: BLE001 - closing goes on with the rest
                log.exception("closing a live bridge failed")
        await self.hospitals.aclose()
        self.frames.clear()
        self._visits.clear()


def _static(name: str) -> bytes:
    return (resources.files("physician_client.viewer") / "static" / name).read_bytes()


def _frame_response(frame: CachedFrame) -> Response:
    headers = {"X-Roi-Exact": "true" if frame.exact else "false", "Cache-Control": "no-store"}
    if frame.captured_at:
        headers["X-Captured-At"] = frame.captured_at
    return Response(frame.data, media_type="image/png", headers=headers)


def _decode(png: bytes, flags: int) -> np.ndarray[Any, Any]:
    image = cv2.imdecode(np.frombuffer(png, np.uint8), flags)
    if image is None:
        raise InputError("the hospital sent a frame that is not a PNG")
    return np.asarray(image)


def _scale(current: Any, previous: Any) -> float:
    """``d_previous / d_current`` from the visits' median laser distances (1 without)."""
    now = distance_summary(list((current or {}).get("distance") or []))
    before = distance_summary(list((previous or {}).get("distance") or []))
    if not now or not before or now["distance_mm"] <= 0:
        return 1.0
    ratio = float(before["distance_mm"]) / float(now["distance_mm"])
    low, high = registration.SCALE_RANGE
    return ratio if low <= ratio <= high else 1.0


def _register(cur: bytes, cur_mask: bytes, prev: bytes, prev_mask: bytes, scale: float) -> Any:
    """(PNG of the previous frame on the current one's pixels, the alignment)."""
    current = _decode(cur, cv2.IMREAD_COLOR)
    previous = _decode(prev, cv2.IMREAD_COLOR)
    cm = _decode(cur_mask, cv2.IMREAD_GRAYSCALE)
    pm = _decode(prev_mask, cv2.IMREAD_GRAYSCALE)
    if cm.shape != current.shape[:2]:
        cm = np.zeros(current.shape[:2], np.uint8)
    if pm.shape != previous.shape[:2]:
        pm = np.zeros(previous.shape[:2], np.uint8)
    alignment = registration.align(previous, pm, current, cm, scale)
    h, w = current.shape[:2]
    ok, png = cv2.imencode(".png", registration.warp(previous, alignment, (w, h)))
    if not ok:
        raise InputError("the registered frame could not be encoded")
    return png.tobytes(), alignment


def _install_errors(app: FastAPI) -> None:
    install_problem_handlers(app)

    async def api_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, ApiError)
        status = exc.http_status if 400 <= exc.http_status < 500 else 502
        if status == 401:  # the hospital refused our token: the sign-in is over
            status = 403
        route = getattr(request.scope.get("route"), "path", "?")  # the template: no ids
        log.info("hospital refused %s %s: HTTP %s", request.method, route, exc.http_status)
        return problem_response(status, "The hospital refused", exc.detail, "hospital-refused",
                                request)  # fmt: skip

    async def unreachable(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, Unreachable)
        return problem_response(502, exc.title, exc.detail, exc.slug, request)

    async def not_signed_in(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, NotSignedIn)
        return problem_response(401, exc.title, exc.detail, exc.slug, request)

    app.add_exception_handler(ApiError, api_error)
    app.add_exception_handler(Unreachable, unreachable)
    app.add_exception_handler(NotSignedIn, not_signed_in)


def create_api(state: ViewerState) -> FastAPI:
    """The viewer's FastAPI app (unguarded: :func:`create_app` puts the guard in front)."""
    calls: dict[str, Any] = {}  # hospital -> physician_client.duplex.DuplexBridge

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            yield
        finally:
            for bridge in calls.values():
                await bridge.aclose()
            await state.aclose()

    app = FastAPI(title="telemed viewer", lifespan=lifespan, docs_url=None, redoc_url=None,
                  openapi_url=None)  # fmt: skip
    app.state.viewer = state
    _install_errors(app)

    # --- the page --------------------------------------------------------------------------

    @app.get("/", include_in_schema=False)
    async def index() -> Response:
        return Response(_static("index.html"), media_type=STATIC_FILES["index.html"],
                        headers={"Cache-Control": "no-store"})  # fmt: skip

    @app.get("/static/{name}", include_in_schema=False)
    async def static(name: str) -> Response:
        if name not in STATIC_FILES or name == "index.html":
            return problem_response(404, "Not found", "no such file", "not-found")
        return Response(_static(name), media_type=STATIC_FILES[name])

    # --- hospitals and patients ------------------------------------------------------------

    @app.get("/api/session")
    async def session() -> dict[str, Any]:
        """The hospitals signed in to (no tokens), the one shown first, and ``offline``: the
        download shown (``telemed physician open``) or null."""
        names = await asyncio.to_thread(state.hospitals.names)
        first = state.first_hospital or (names[0] if names else None)
        return {"hospitals": names, "first": first, "offline": state.offline}

    @app.get("/api/patients")
    async def patients() -> dict[str, Any]:
        """Every hospital's patients, each marked with its hospital; a hospital that fails is
        listed under ``errors``."""
        got = await state.hospitals.gather(lambda c: c.patients(), limit_s=HOSPITAL_LIMIT_S)
        out: list[dict[str, Any]] = []
        for name, found in got.answers.items():
            for p in with_hospital(found, name):
                state.where[str(p.get("id"))] = name
                out.append(p)
        return {"patients": out, "errors": [f.to_json() for f in got.failures]}

    @app.get("/api/patients/{patient_id}/visits")
    async def patient_visits(patient_id: PatientId, hospital: HospitalQ = None) -> dict[str, Any]:
        """The patient's visits, newest first."""
        name = state.hospital(hospital, patient_id)
        found = await state.call(name, lambda c: c.patient_visits(str(patient_id)))
        marked = with_hospital(found, name or state.hospitals.default())
        for v in marked:
            state.where[str(v.get("id"))] = v["hospital"]
        return {"patient": str(patient_id), "visits": marked}

    @app.get("/api/patients/{patient_id}/areas")
    async def areas(patient_id: PatientId, hospital: HospitalQ = None) -> dict[str, Any]:
        """The wound area of each of the patient's visits and the healing fit."""
        name = state.hospital(hospital, patient_id)
        found = await state.call(name, lambda c: c.patient_visits(str(patient_id)))
        gate = asyncio.Semaphore(4)

        async def one(visit_id: str) -> Any:
            async with gate:
                try:
                    return await state.visit(name, visit_id)
                except (ApiError, Unreachable):
                    return None

        views = await asyncio.gather(*(one(str(v["id"])) for v in found if "id" in v))
        return {"patient": str(patient_id), **area_history([v for v in views if v])}

    @app.get("/api/patients/{patient_id}/progress")
    async def progress(patient_id: PatientId, hospital: HospitalQ = None) -> Any:
        """The file server's wound progress of the patient (from its stored records): per
        visit PAR, infected area and volume, grade, and the healing prediction as of then."""
        name = state.hospital(hospital, patient_id)
        return await state.call(name, lambda c: c.wound_progress(str(patient_id)))

    @app.get("/api/patients/{patient_id}/radiology")
    async def radiology_list(patient_id: PatientId, hospital: HospitalQ = None) -> Any:
        """The patient's radiology instances at the hospital (the file server's store)."""
        name = state.hospital(hospital, patient_id)
        return await state.call(name, lambda c: c.radiology(str(patient_id)))

    @app.get("/api/patients/{patient_id}/radiology/{sop_uid}/image.png")
    async def radiology_image(
        patient_id: PatientId, sop_uid: SopUid, hospital: HospitalQ = None,
        frame: Annotated[int, Query(ge=0, le=10_000)] = 0,
    ) -> Response:  # fmt: skip
        """One radiology instance drawn for the screen (PNG; windowed as the file says)."""
        name = state.hospital(hospital, patient_id)
        data = await state.call(name, lambda c: c.radiology_file(str(patient_id), sop_uid))
        png = await asyncio.to_thread(radiology.render_png, data, frame)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    # --- one visit ------------------------------------------------------------------------

    @app.get("/api/visits/{visit_id}")
    async def visit(visit_id: VisitId, hospital: HospitalQ = None) -> Any:
        """The visit JSON: streams, distance, wound, sensors, previous visit."""
        name = state.hospital(hospital, visit_id)
        view = await state.visit(name, str(visit_id))
        if isinstance(view, dict):
            chosen = name or state.hospitals.default()
            view = {**view, "hospital": chosen}
            if view.get("previous_visit"):
                state.where.setdefault(str(view["previous_visit"]), chosen)
        return view

    @app.get("/api/visits/{visit_id}/manifest")
    async def manifest(visit_id: VisitId, hospital: HospitalQ = None) -> dict[str, Any]:
        """Per camera stream: frame indices, seconds since the first frame, key flags."""
        name = state.hospital(hospital, visit_id)
        return compact_manifest(await state.call(name, lambda c: c.manifest(str(visit_id))))

    @app.get("/api/visits/{visit_id}/frames/{camera}/{index}")
    async def frame(
        visit_id: VisitId, camera: CameraNo, index: FrameIndex, hospital: HospitalQ = None
    ) -> Response:
        """One decoded frame (RGB PNG), ``X-Roi-Exact``, ``X-Captured-At``."""
        name = state.hospital(hospital, visit_id)
        got = await state.frame(name, str(visit_id), f"camera-{camera}", index, "png")
        return _frame_response(got)

    @app.get("/api/visits/{visit_id}/frames/{camera}/{index}/roi.png")
    async def roi(
        visit_id: VisitId, camera: CameraNo, index: FrameIndex, hospital: HospitalQ = None
    ) -> Response:
        """The frame's exact-ROI mask (255 inside)."""
        name = state.hospital(hospital, visit_id)
        got = await state.frame(name, str(visit_id), f"camera-{camera}", index, "roi")
        return _frame_response(got)

    @app.get("/api/visits/{visit_id}/registered/{camera}/{index}")
    async def registered(
        visit_id: VisitId,
        camera: CameraNo,
        index: FrameIndex,
        previous: Annotated[uuid.UUID, Query(description="the previous visit")],
        previous_index: Annotated[int, Query(ge=0, le=2**62)],
        roi_index: Annotated[int | None, Query(ge=0, le=2**62)] = None,
        previous_roi_index: Annotated[int | None, Query(ge=0, le=2**62)] = None,
        hospital: HospitalQ = None,
    ) -> Response:
        """The previous visit's frame on this frame's pixels, aligned on the ROIs (the ROI
        masks of frames ``roi_index`` / ``previous_roi_index``, default the frames
        themselves); ``X-Registration`` holds the alignment as JSON."""
        name = state.hospital(hospital, visit_id)
        stream, vid, pid = f"camera-{camera}", str(visit_id), str(previous)
        cur, cm, prev, pm, now, before = await asyncio.gather(
            state.frame(name, vid, stream, index, "png"),
            state.frame(name, vid, stream, index if roi_index is None else roi_index, "roi"),
            state.frame(name, pid, stream, previous_index, "png"),
            state.frame(name, pid, stream, previous_index if previous_roi_index is None
                        else previous_roi_index, "roi"),
            state.visit(name, vid, fresh=False),
            state.visit(name, pid, fresh=False),
        )  # fmt: skip
        png, alignment = await asyncio.to_thread(
            _register, cur.data, cm.data, prev.data, pm.data, _scale(now, before)
        )
        headers = {"X-Registration": json.dumps(alignment.to_json()), "Cache-Control": "no-store"}
        return Response(png, media_type="image/png", headers=headers)

    @app.get("/api/visits/{visit_id}/comments")
    async def comments(visit_id: VisitId, hospital: HospitalQ = None) -> dict[str, Any]:
        """Every version of the visit's comments, oldest first."""
        name = state.hospital(hospital, visit_id)
        found = await state.call(name, lambda c: c.comments(str(visit_id)))
        return {"visit": str(visit_id), "comments": found}

    @app.post("/api/visits/{visit_id}/comments", status_code=201)
    async def add_comment(visit_id: VisitId, body: CommentBody, hospital: HospitalQ = None) -> Any:
        """Write the visit's comments (a new version)."""
        name = state.hospital(hospital, visit_id)
        return await state.call(name, lambda c: c.add_comment(str(visit_id), body.body))

    @app.post("/api/visits/{visit_id}/requests", status_code=202)
    async def robot_request(
        visit_id: VisitId, body: RobotRequestBody, hospital: HospitalQ = None
    ) -> Any:
        """Ask the visit's robot for an ROI redraw (polygon in the camera's pixels), its
        sensors or a key frame (409: the robot is not connected)."""
        name = state.hospital(hospital, visit_id)
        polygon = None if body.polygon is None else [[x, y] for x, y in body.polygon]
        log.info("robot request %s for visit %s", body.what, visit_id)
        return await state.call(name, lambda c: c.robot_request(
            str(visit_id), body.what, stream=body.stream, polygon=polygon))  # fmt: skip

    @app.post("/api/visits/{visit_id}/live/offer")
    async def live_visit_offer(
        visit_id: VisitId, body: OfferBody, hospital: HospitalQ = None
    ) -> dict[str, Any]:
        """The answer to the browser's WebRTC offer for a live visit: its video sections get
        camera-1 .. camera-4 in order, its audio section the visit's sound; ``streams`` says
        which ``mid`` carries which stream."""
        name = state.hospital(hospital, visit_id)
        bridge = await state.bridge(name)
        got = await bridge.answer_visit(str(visit_id), body.sdp, body.type)
        return {"sdp": got.sdp, "type": got.type, "streams": dict(got.streams)}

    async def duplex_bridge(hospital: str | None) -> Any:
        from physician_client.duplex import DuplexBridge

        client = await state.hospitals.client(hospital)
        name = client.session.hospital
        if name not in calls:
            calls[name] = DuplexBridge(client)
        return calls[name]

    @app.post("/api/visits/{visit_id}/duplex/offer")
    async def duplex_offer(
        visit_id: VisitId, body: OfferBody, hospital: HospitalQ = None
    ) -> dict[str, str]:
        """The answer to the browser's offer of its camera and microphone, for the bedside of
        a live visit (403 / 409: the file server refused or the robot is not there)."""
        bridge = await duplex_bridge(state.hospital(hospital, visit_id))
        sdp, kind = await bridge.answer(str(visit_id), body.sdp, body.type)
        return {"sdp": sdp, "type": kind}

    @app.delete("/api/visits/{visit_id}/duplex", status_code=204)
    async def duplex_hangup(visit_id: VisitId, hospital: HospitalQ = None) -> Response:
        """Hang up the call to the visit's bedside (none open: 204 all the same)."""
        bridge = await duplex_bridge(state.hospital(hospital, visit_id))
        await bridge.hangup(str(visit_id))
        return Response(status_code=204)

    @app.post("/api/visits/{visit_id}/live/{camera}/offer")
    async def live_offer(
        visit_id: VisitId, camera: CameraNo, body: OfferBody, hospital: HospitalQ = None
    ) -> dict[str, str]:
        """The answer to the browser's WebRTC offer for one camera of a live visit."""
        name = state.hospital(hospital, visit_id)
        bridge = await state.bridge(name)
        sdp, kind = await bridge.answer(str(visit_id), camera, body.sdp, body.type)
        return {"sdp": sdp, "type": kind}

    return app


def create_app(
    hospitals: Hospitals,
    *,
    port: int,
    token: str,
    first_hospital: str | None = None,
    live_factory: LiveFactory | None = None,
    cache_bytes: int | None = None,
    offline: dict[str, Any] | None = None,
) -> LocalGuard:
    """The viewer behind its guard.

    Parameters
    ----------
    hospitals : Hospitals
        The physician's sign-ins (closed when the app stops).
    port : int
        The port it is served on at 127.0.0.1 (the only ``Host`` accepted).
    token : str
        The one-time token of the printed URL.
    first_hospital : str, optional
        The hospital asked when a request names none and none is known for its ids.
    live_factory : callable, optional
        Makes a hospital's live bridge (tests; default :class:`physician_client.live.LiveBridge`).
    cache_bytes : int, optional
        Bound of the in-memory frame cache.
    offline : dict, optional
        The download shown offline (:mod:`.offline`), told to the page.

    Returns
    -------
    LocalGuard
        The ASGI app to serve (its ``app`` is the FastAPI app).
    """
    state = ViewerState(hospitals, first_hospital=first_hospital, live_factory=live_factory,
                        cache_bytes=cache_bytes, offline=offline)  # fmt: skip
    return LocalGuard(create_api(state), port=port, token=token)
