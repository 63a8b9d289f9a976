"""The physician's HTTP client of the hospital: sign-in at the admin service, records at the
file server.

Sign-in: the file server names its admin service (``GET {server}/auth/config`` ->
``{"admin_url": ...}``); the password grant goes there (``POST {admin}/auth/token``, form
``grant_type=password``). The access token is presented to the file server; shortly before
it expires, or when a request comes back 401, it is renewed once through
``POST {admin}/auth/refresh`` (JSON ``{"refresh_token": ...}``; the refresh token rotates and
the new pair is handed to ``on_refresh`` to be saved). ``POST {admin}/auth/logout`` ends the
sign-in. Both services are trusted through the same CA (the hospital's, or the system's).
The records of patients, visits and comments are the admin service's (``GET /patients``,
``GET /patients/{id}/visits``, ``GET|POST /visits/{id}/comments``), with the same token.

Every failure is a :class:`~shared.errors.TelemedError` with a one-line message: the
service's problem ``detail`` (:class:`ApiError`), an unreachable service
(:class:`Unreachable`), or a sign-in that has ended
(:class:`~physician_client.session.NotSignedIn`).
"""

from __future__ import annotations

import asyncio
import ssl
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Literal
from urllib.parse import urlsplit

import httpx

from physician_client.session import DEFAULT_HOSPITAL, NotSignedIn, Session
from shared.errors import InputError, TelemedError
from shared.protocol.errors import MalformedPacket
from shared.protocol.upload import UnitReader, UploadUnit

#: Renew the access token when it has less than this many seconds left.
REFRESH_MARGIN_S = 30.0
#: The media type of a one-frame YUV4MPEG2 answer.
Y4M_MEDIA_TYPE = "video/x-yuv4mpeg"
#: Items asked for per page of an admin listing (the service's maximum).
PAGE_SIZE = 200
#: Most items read of one listing (a guard against a listing that never ends).
MAX_ITEMS = 10_000

Service = Literal["server", "admin"]


class ApiError(TelemedError):
    """A hospital service refused a request; ``http_status`` and ``problem_type`` say how."""

    def __init__(self, detail: str, http_status: int, problem_type: str | None = None) -> None:
        super().__init__(detail)
        self.http_status = http_status
        self.problem_type = problem_type


class Unreachable(TelemedError):
    """A hospital service could not be reached (network, TLS, timeout)."""

    title = "Service unreachable"
    slug = "unreachable"


@dataclass(frozen=True)
class FrameData:
    """One exported frame as the file server sent it.

    Attributes
    ----------
    data : bytes
        The PNG or one-frame y4m.
    media_type : str
        Its media type.
    exact : bool
        Whether the frame has an exactly coded ROI.
    captured_at : str or None
        Capture time (ISO-8601 UTC).
    """

    data: bytes
    media_type: str
    exact: bool
    captured_at: str | None


def check_url(url: str, what: str = "--url") -> str:
    """``url`` without a trailing slash, if it is an absolute http(s) URL.

    Raises
    ------
    InputError
        Another scheme, no host, or a query or fragment.
    """
    parts = urlsplit(url.strip())
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise InputError(f"{what} must be an https:// URL of the service, not {url!r}")
    if parts.query or parts.fragment:
        raise InputError(f"{what} must not carry a query or fragment: {url!r}")
    return url.strip().rstrip("/")


def tls_verify(ca_pem: str | None) -> ssl.SSLContext | bool:
    """What httpx verifies servers with: the hospital CA in ``ca_pem``, else the system's.

    Raises
    ------
    InputError
        ``ca_pem`` holds no usable certificate.
    """
    if ca_pem is None:
        return True
    try:
        return ssl.create_default_context(cadata=ca_pem)
    except (ssl.SSLError, ValueError) as exc:
        raise InputError(f"the CA file holds no usable PEM certificate: {exc}") from exc


def _problem(resp: httpx.Response, url: str) -> ApiError:
    """The error for a refused request: the problem's detail, in one line."""
    detail, kind = "", None
    try:
        body = resp.json()
        if isinstance(body, dict):
            detail = str(body.get("detail") or body.get("title") or "")
            kind = body.get("type")
            errors = body.get("errors") or []
            if errors:
                detail += " (" + "; ".join(
                    f"{e.get('field')}: {e.get('message')}" for e in errors if isinstance(e, dict)
                ) + ")"  # fmt: skip
    except ValueError:
        detail = resp.text[:200]
    detail = " ".join((detail or resp.reason_phrase or "error").split())
    return ApiError(f"{url}: HTTP {resp.status_code}: {detail}", resp.status_code, kind)


async def _send(http: httpx.AsyncClient, method: str, url: str, **kwargs: Any) -> httpx.Response:
    try:
        return await http.request(method, url, **kwargs)
    except httpx.TimeoutException as exc:
        raise Unreachable(f"{url}: no answer in time ({type(exc).__name__})") from exc
    except httpx.TransportError as exc:
        reason = " ".join(str(exc).split()) or type(exc).__name__
        raise Unreachable(f"cannot reach {url}: {reason}") from exc


def _tokens(body: Any, now: float) -> dict[str, Any]:
    """The token fields of a ``TokenPair`` answer, expiries as Unix seconds."""
    try:
        return {
            "access_token": str(body["access_token"]),
            "access_expires_at": now + float(body["expires_in"]),
            "refresh_token": str(body["refresh_token"]),
            "refresh_expires_at": now + float(body["refresh_expires_in"]),
        }
    except (KeyError, TypeError, ValueError) as exc:
        raise ApiError("the admin service answered the sign-in without tokens", 502) from exc


async def sign_in(
    server_url: str,
    username: str,
    password: str,
    *,
    ca_pem: str | None = None,
    hospital: str | None = None,
    timeout_s: float = 60.0,
    transport: httpx.AsyncBaseTransport | None = None,
) -> Session:
    """Sign in at the admin service the file server names.

    Parameters
    ----------
    server_url : str
        The hospital's file server.
    username, password : str
        The account (the password is sent once and never kept).
    ca_pem : str, optional
        The hospital's CA certificate(s) (PEM); default: the system's trust store.
    hospital : str, optional
        The sign-in's name; default: :data:`~physician_client.session.DEFAULT_HOSPITAL`.
    timeout_s : float, optional
        Per-request timeout.
    transport : httpx.AsyncBaseTransport, optional
        A transport to use instead of the network (tests).

    Returns
    -------
    Session
        The new sign-in (not yet saved).

    Raises
    ------
    ApiError
        Wrong username or password, a deactivated or locked account, or a service fault.
    Unreachable
        A service did not answer.
    """
    server = check_url(server_url)
    name = hospital or DEFAULT_HOSPITAL
    async with httpx.AsyncClient(
        verify=tls_verify(ca_pem), timeout=timeout_s, transport=transport
    ) as http:
        url = f"{server}/auth/config"
        resp = await _send(http, "GET", url)
        if resp.status_code != 200:
            raise _problem(resp, url)
        try:
            admin_url = check_url(str(resp.json()["admin_url"]), "the server's admin_url")
        except (KeyError, TypeError, ValueError) as exc:
            raise ApiError(f"{url} names no admin service for sign-in", 502) from exc
        url = f"{admin_url}/auth/token"
        now = time.time()
        resp = await _send(
            http,
            "POST",
            url,
            data={"grant_type": "password", "username": username, "password": password},
        )
        if resp.status_code != 200:
            raise _problem(resp, url)
        tokens = _tokens(resp.json(), now)
    return Session(
        hospital=name,
        server_url=server,
        admin_url=admin_url,
        username=username,
        ca_pem=ca_pem,
        **tokens,
    )


class PhysicianClient:
    """The signed-in client of one hospital (an async context manager).

    Parameters
    ----------
    session : Session
        The sign-in; its tokens are replaced when they are renewed.
    on_refresh : callable, optional
        Called with the session after each renewal (to save the rotated tokens).
    reload : callable, optional
        Returns the saved sign-in as it is now (or ``None``); asked before each renewal, so
        a process that runs long (the viewer) takes tokens another process (the CLI) has
        rotated meanwhile instead of presenting a spent refresh token.
    timeout_s : float, optional
        Per-request timeout.
    transport : httpx.AsyncBaseTransport, optional
        A transport to use instead of the network (tests).
    """

    def __init__(
        self,
        session: Session,
        *,
        on_refresh: Callable[[Session], object] | None = None,
        reload: Callable[[], Session | None] | None = None,
        timeout_s: float = 60.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.session = session
        self.on_refresh = on_refresh
        self.reload = reload
        self._http = httpx.AsyncClient(
            verify=tls_verify(session.ca_pem), timeout=timeout_s, transport=transport
        )
        self._lock = asyncio.Lock()

    async def __aenter__(self) -> PhysicianClient:
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Close the connections."""
        await self._http.aclose()

    # --- tokens --------------------------------------------------------------------------

    async def refresh(self) -> None:
        """Renew the access token (the refresh token rotates).

        Raises
        ------
        NotSignedIn
            The sign-in has ended (expired, idle too long, revoked, account deactivated).
        """
        s = self.session
        if self._adopt_saved():
            return
        if s.refresh_expires_at <= time.time():
            raise NotSignedIn(
                f"the sign-in to {s.hospital!r} has expired: run `telemed physician login` again"
            )
        url = f"{s.admin_url}/auth/refresh"
        now = time.time()
        resp = await _send(self._http, "POST", url, json={"refresh_token": s.refresh_token})
        if resp.status_code in (400, 401):
            reason = _problem(resp, url)
            raise NotSignedIn(
                f"the sign-in to {s.hospital!r} has ended ({reason.detail}): "
                "run `telemed physician login` again"
            )
        if resp.status_code != 200:
            raise _problem(resp, url)
        tokens = _tokens(resp.json(), now)
        s.access_token, s.access_expires_at = tokens["access_token"], tokens["access_expires_at"]
        s.refresh_token = tokens["refresh_token"]
        s.refresh_expires_at = tokens["refresh_expires_at"]
        if self.on_refresh is not None:
            self.on_refresh(s)

    def _adopt_saved(self) -> bool:
        """Take the saved sign-in's tokens if another process renewed them; whether the
        access token taken is fresh (no renewal needed)."""
        if self.reload is None:
            return False
        try:
            saved = self.reload()
        except TelemedError:
            return False
        s = self.session
        if (
            saved is None
            or saved.server_url != s.server_url
            or saved.refresh_token == s.refresh_token
            or saved.refresh_expires_at < s.refresh_expires_at
        ):
            return False
        s.access_token, s.access_expires_at = saved.access_token, saved.access_expires_at
        s.refresh_token, s.refresh_expires_at = saved.refresh_token, saved.refresh_expires_at
        return s.access_expires_at - time.time() >= REFRESH_MARGIN_S

    async def _fresh_token(self, stale: str | None = None) -> str:
        """A current access token; renewed if near expiry or equal to ``stale`` (a 401)."""
        async with self._lock:
            s = self.session
            if s.access_token == stale or s.access_expires_at - time.time() < REFRESH_MARGIN_S:
                await self.refresh()
            return self.session.access_token

    async def request(
        self,
        method: str,
        path: str,
        *,
        service: Service = "server",
        headers: dict[str, str] | None = None,
        params: dict[str, str] | None = None,
        json: Any = None,
    ) -> httpx.Response:
        """A request to the file server (``service="server"``) or the admin service
        (``"admin"``), ``path`` from its root, with a current token; a 401 is retried once
        after renewing the token.

        Raises
        ------
        ApiError
            Any answer other than 2xx.
        """
        base = self.session.admin_url if service == "admin" else self.session.server_url
        url = f"{base}{path}"
        token = await self._fresh_token()
        extra: dict[str, Any] = {} if json is None else {"json": json}
        for attempt in (1, 2):
            resp = await _send(
                self._http,
                method,
                url,
                headers={**(headers or {}), "Authorization": f"Bearer {token}"},
                params=params,
                **extra,
            )
            if resp.status_code == 401 and attempt == 1:
                token = await self._fresh_token(stale=token)
                continue
            break
        if resp.status_code >= 300:
            raise _problem(resp, url)
        return resp

    async def _pages(self, path: str, params: dict[str, str] | None = None) -> list[Any]:
        """Every item of an admin listing (``limit`` / ``offset`` pages)."""
        items: list[Any] = []
        while True:
            query = {**(params or {}), "limit": str(PAGE_SIZE), "offset": str(len(items))}
            page = (await self.request("GET", path, service="admin", params=query)).json()
            if not isinstance(page, dict) or not isinstance(page.get("items"), list):
                raise ApiError(f"{path}: the admin service answered no listing", 502)
            got = page["items"]
            items.extend(got)
            if not got or len(items) >= int(page.get("total") or 0) or len(items) >= MAX_ITEMS:
                return items

    # --- the records ---------------------------------------------------------------------

    async def visit(self, visit_id: str) -> Any:
        """``GET /visits/{id}``: the visit, its streams, measurements and previous visit."""
        return (await self.request("GET", f"/visits/{visit_id}")).json()

    async def manifest(self, visit_id: str) -> Any:
        """``GET /visits/{id}/manifest``."""
        return (await self.request("GET", f"/visits/{visit_id}/manifest")).json()

    async def wound_progress(self, patient_id: str) -> Any:
        """``GET /patients/{id}/wound-progress``: the patient's wound per visit from the
        stored records (area, infected area and volume, grade, changes, PAR) and the healing
        prediction as of each visit, ``current`` the latest."""
        return (await self.request("GET", f"/patients/{patient_id}/wound-progress")).json()

    async def radiology(self, patient_id: str) -> Any:
        """``GET /patients/{id}/radiology``: the patient's imported radiology instances
        (identifiers, modality, study date and description, size, SHA-256)."""
        return (await self.request("GET", f"/patients/{patient_id}/radiology")).json()

    async def radiology_file(self, patient_id: str, sop_uid: str) -> bytes:
        """``GET /patients/{id}/radiology/{sop_uid}``: one instance's DICOM file, as
        imported (the server checked its SHA-256)."""
        path = f"/patients/{patient_id}/radiology/{sop_uid}"
        return (await self.request("GET", path, headers={"Accept": "application/dicom"})).content

    async def stored_visits(self, after: str | None = None, wait: float = 0.0) -> Any:
        """``GET /stored-visits``: the visits stored completely after the cursor ``after``
        (store and forward), ``{"visits": [...], "cursor"}``; waits up to ``wait`` seconds
        (at most 50) for one when there is none yet."""
        params = {"wait": str(wait), **({"after": after} if after is not None else {})}
        return (await self.request("GET", "/stored-visits", params=params)).json()

    async def frame(self, visit_id: str, stream: str, index: int, fmt: str = "png") -> FrameData:
        """One decoded frame: ``fmt`` ``"png"`` (RGB) or ``"y4m"`` (the planes exactly)."""
        accept = Y4M_MEDIA_TYPE if fmt == "y4m" else "image/png"
        resp = await self.request(
            "GET",
            f"/visits/{visit_id}/streams/{stream}/frames/{index}",
            headers={"Accept": accept},
        )
        return FrameData(
            resp.content,
            resp.headers.get("content-type", accept),
            resp.headers.get("x-roi-exact", "false").lower() == "true",
            resp.headers.get("x-captured-at"),
        )

    async def roi_mask(self, visit_id: str, stream: str, index: int) -> bytes:
        """The frame's exact-ROI mask PNG (255 exact, 0 elsewhere)."""
        path = f"/visits/{visit_id}/streams/{stream}/frames/{index}/roi.png"
        return (await self.request("GET", path, headers={"Accept": "image/png"})).content

    async def unit(self, visit_id: str, stream: str, index: int) -> bytes:
        """The raw access unit, as the robot's encoder produced it."""
        path = f"/visits/{visit_id}/streams/{stream}/units/{index}"
        return (await self.request("GET", path)).content

    async def stream_units(
        self,
        visit_id: str,
        stream: str,
        *,
        first: int | None = None,
        last: int | None = None,
        download: str | None = None,
    ) -> AsyncIterator[UploadUnit]:
        """``GET /visits/{id}/streams/{stream}/units``: every stored unit of the stream
        (``first`` .. ``last``), in index order, as ``(index, unit, key, captured_at)``
        while the answer arrives (one request for the stream; ``download`` names the
        download in the server's audit entry).

        Raises
        ------
        ApiError
            A refusal, or an answer that is not the framing.
        Unreachable
            The server did not answer, or the answer broke off.
        """
        url = f"{self.session.server_url}/visits/{visit_id}/streams/{stream}/units"
        params = {k: str(v) for k, v in (("from", first), ("to", last), ("download", download))
                  if v is not None}  # fmt: skip
        resp = await self._streamed_get(url, params)
        try:
            if resp.status_code >= 300:
                await resp.aread()
                raise _problem(resp, url)
            reader = UnitReader()
            try:
                async for chunk in resp.aiter_bytes():
                    for unit in reader.feed(chunk):
                        yield unit
                reader.close()
            except MalformedPacket as exc:
                raise ApiError(f"{url}: the server's answer is not a stream of units: {exc}",
                               502) from exc  # fmt: skip
            except httpx.TransportError as exc:
                raise Unreachable(f"{url}: the answer broke off ({type(exc).__name__})") from exc
        finally:
            await resp.aclose()

    async def _streamed_get(
        self, url: str, params: dict[str, str], headers: dict[str, str] | None = None
    ) -> httpx.Response:
        """A streamed ``GET`` (the caller reads and closes it), signed in again once on a
        401 like :meth:`request`.

        Raises
        ------
        Unreachable
            No answer, or the connection failed.
        """
        token = await self._fresh_token()
        for attempt in (1, 2):
            sent = {"Authorization": f"Bearer {token}", **(headers or {})}
            request = self._http.build_request("GET", url, params=params, headers=sent)
            try:
                resp = await self._http.send(request, stream=True)
            except httpx.TimeoutException as exc:
                raise Unreachable(f"{url}: no answer in time ({type(exc).__name__})") from exc
            except httpx.TransportError as exc:
                reason = " ".join(str(exc).split()) or type(exc).__name__
                raise Unreachable(f"cannot reach {url}: {reason}") from exc
            if resp.status_code == 401 and attempt == 1:
                await resp.aclose()
                token = await self._fresh_token(stale=token)
                continue
            return resp
        raise AssertionError("unreachable")  # pragma: no cover (the loop returns)

    async def export_mp4(
        self, visit_id: str, stream: str, *, first: int | None = None, last: int | None = None
    ) -> AsyncIterator[bytes]:
        """``GET /visits/{id}/streams/{stream}/export.mp4``: the camera stream as H.264
        MP4, in chunks as the server encodes it (a plaintext export the server audits).

        Raises
        ------
        ApiError
            A refusal.
        Unreachable
            The server did not answer, or the answer broke off (the file is not whole).
        """
        url = f"{self.session.server_url}/visits/{visit_id}/streams/{stream}/export.mp4"
        params = {k: str(v) for k, v in (("from", first), ("to", last)) if v is not None}
        resp = await self._streamed_get(url, params, {"Accept": "video/mp4"})
        try:
            if resp.status_code >= 300:
                await resp.aread()
                raise _problem(resp, url)
            try:
                async for chunk in resp.aiter_bytes():
                    yield chunk
            except httpx.TransportError as exc:
                raise Unreachable(f"{url}: the answer broke off ({type(exc).__name__})") from exc
        finally:
            await resp.aclose()

    async def robot_request(
        self,
        visit_id: str,
        what: str,
        *,
        stream: str | None = None,
        polygon: list[list[float]] | None = None,
    ) -> Any:
        """``POST /visits/{id}/requests``: ask the visit's robot for a key frame, an ROI
        redraw (``polygon``: (x, y) pixels of ``stream``'s camera) or its sensors.

        Raises
        ------
        ApiError
            409 when the robot is not connected for the visit now.
        """
        body: dict[str, Any] = {"what": what}
        if stream is not None:
            body["stream"] = stream
        if polygon is not None:
            body["polygon"] = polygon
        return (await self.request("POST", f"/visits/{visit_id}/requests", json=body)).json()

    # --- the admin service's records ---------------------------------------------------------

    async def patients(self) -> list[Any]:
        """``GET /patients``: the patients this physician may see (the care team's)."""
        return await self._pages("/patients")

    async def patient_visits(self, patient_id: str) -> list[Any]:
        """``GET /patients/{id}/visits``: the patient's visits this physician may see, newest
        first."""
        return await self._pages(f"/patients/{patient_id}/visits")

    async def visits(self) -> list[Any]:
        """``GET /visits``: every visit this physician may see, newest first."""
        return await self._pages("/visits")

    async def comments(self, visit_id: str) -> list[Any]:
        """``GET /visits/{id}/comments``: every version of the visit's comments, oldest
        first."""
        return list((await self.request("GET", f"/visits/{visit_id}/comments",
                                        service="admin")).json())  # fmt: skip

    async def add_comment(self, visit_id: str, body: str) -> Any:
        """``POST /visits/{id}/comments``: the visit's comments' next version."""
        path = f"/visits/{visit_id}/comments"
        return (await self.request("POST", path, service="admin", json={"body": body})).json()

    async def logout(self) -> bool:
        """End the sign-in at the admin service; whether the service confirmed it."""
        s = self.session
        url = f"{s.admin_url}/auth/logout"
        try:
            token = await self._fresh_token()
        except NotSignedIn:
            return False  # it has ended already
        resp = await _send(
            self._http,
            "POST",
            url,
            headers={"Authorization": f"Bearer {token}"},
            json={"refresh_token": s.refresh_token},
        )
        return resp.status_code == 204
