"""The hospitals a physician is signed in to, as clients: one per saved sign-in.

A physician visits patients of several hospitals; each has its own sign-in
(:mod:`physician_client.session`) and its own services. :class:`Hospitals` opens one
:class:`~physician_client.client.PhysicianClient` per hospital on first use and keeps it (its
connections and renewed tokens) until :meth:`Hospitals.aclose`. :meth:`Hospitals.gather`
asks every hospital at once and keeps the answers apart from the failures, so one hospital
being down (unreachable, its sign-in ended) is reported beside the others' answers instead
of failing them.
"""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any, Generic, TypeVar

import httpx

from physician_client.client import PhysicianClient, Unreachable
from physician_client.session import NotSignedIn, Session, SessionStore
from shared.errors import TelemedError

T = TypeVar("T")


@dataclass(frozen=True)
class HospitalFailure:
    """One hospital that did not answer (or refused), with the one-line reason.

    Attributes
    ----------
    hospital : str
        The sign-in's name.
    error : str
        What went wrong (no tokens or patient data in it).
    kind : str
        ``"not-signed-in"``, ``"unreachable"`` or ``"refused"``.
    """

    hospital: str
    error: str
    kind: str

    def to_json(self) -> dict[str, str]:
        """The failure as JSON."""
        return {"hospital": self.hospital, "error": self.error, "kind": self.kind}


@dataclass
class Gathered(Generic[T]):
    """What :meth:`Hospitals.gather` got: answers by hospital, in sign-in order, and the
    hospitals that failed."""

    answers: dict[str, T] = field(default_factory=dict)
    failures: list[HospitalFailure] = field(default_factory=list)


def failure_kind(exc: BaseException) -> str:
    """The kind of a hospital's failure (see :class:`HospitalFailure`)."""
    if isinstance(exc, NotSignedIn):
        return "not-signed-in"
    if isinstance(exc, Unreachable):
        return "unreachable"
    return "refused"


class Hospitals:
    """The saved sign-ins of ``store`` as clients (an async context manager).

    Parameters
    ----------
    store : SessionStore
        The saved sign-ins; renewed tokens are saved back, and tokens another process
        renewed are taken from it before renewing.
    timeout_s : float, optional
        Per-request timeout of each client.
    transport : httpx.AsyncBaseTransport, optional
        A transport for every client instead of the network (tests).
    """

    def __init__(
        self,
        store: SessionStore,
        *,
        timeout_s: float = 60.0,
        transport: httpx.AsyncBaseTransport | None = None,
    ) -> None:
        self.store = store
        self.timeout_s = timeout_s
        self.transport = transport
        self._clients: dict[str, PhysicianClient] = {}
        self._lock = asyncio.Lock()

    async def __aenter__(self) -> Hospitals:
        return self

    async def __aexit__(self, *_: object) -> None:
        await self.aclose()

    def names(self) -> list[str]:
        """The hospitals signed in to, first signed in first (read afresh each time)."""
        return self.store.names()

    def default(self) -> str:
        """The hospital used when none is named (the only or the first one).

        Raises
        ------
        NotSignedIn
            No sign-in at all.
        """
        return self.store.pick(None)

    def _reload(self, name: str) -> Callable[[], Session | None]:
        def reload() -> Session | None:
            try:
                return self.store.load(name)
            except TelemedError:
                return None

        return reload

    async def client(self, hospital: str | None = None) -> PhysicianClient:
        """The client of ``hospital`` (default: :meth:`default`), opened on first use.

        Raises
        ------
        NotSignedIn
            No such sign-in, or its tokens cannot be read.
        """
        async with self._lock:
            name = await asyncio.to_thread(self.store.pick, hospital)
            found = self._clients.get(name)
            if found is not None:
                return found
            session = await asyncio.to_thread(self.store.load, name)
            client = PhysicianClient(
                session,
                on_refresh=self.store.save,
                reload=self._reload(name),
                timeout_s=self.timeout_s,
                transport=self.transport,
            )
            self._clients[name] = client
            return client

    async def forget(self, hospital: str) -> None:
        """Close and drop the client of ``hospital`` (its sign-in ended: the next use reads
        the saved sign-in again, e.g. after ``telemed physician login``)."""
        async with self._lock:
            client = self._clients.pop(hospital, None)
        if client is not None:
            await client.aclose()

    async def call(
        self, hospital: str | None, action: Callable[[PhysicianClient], Awaitable[T]]
    ) -> T:
        """``action`` with the client of ``hospital``; a sign-in found ended is forgotten
        (and the error raised) so that a new sign-in is picked up next time."""
        client = await self.client(hospital)
        try:
            return await action(client)
        except NotSignedIn:
            await self.forget(client.session.hospital)
            raise

    async def gather(
        self, action: Callable[[PhysicianClient], Awaitable[T]], *, limit_s: float | None = None
    ) -> Gathered[T]:
        """``action`` at every hospital at once.

        Parameters
        ----------
        action : callable
            Called with each hospital's client.
        limit_s : float, optional
            Give up on a hospital after this long (reported as unreachable).

        Returns
        -------
        Gathered
            The answers of those that answered, and one failure per hospital that did not.
        """
        names = await asyncio.to_thread(self.names)

        async def one(name: str) -> T:
            job = self.call(name, action)
            return await (asyncio.wait_for(job, limit_s) if limit_s else job)

        results = await asyncio.gather(*(one(n) for n in names), return_exceptions=True)
        out: Gathered[T] = Gathered()
        for name, result in zip(names, results, strict=True):
            if isinstance(result, TimeoutError):
                out.failures.append(HospitalFailure(name, "no answer in time", "unreachable"))
            elif isinstance(result, TelemedError):
                out.failures.append(HospitalFailure(name, str(result), failure_kind(result)))
            elif isinstance(result, BaseException):
                raise result
            else:
                out.answers[name] = result
        return out

    async def aclose(self) -> None:
        """Close every client."""
        async with self._lock:
            clients, self._clients = list(self._clients.values()), {}
        await asyncio.gather(*(c.aclose() for c in clients), return_exceptions=True)


def with_hospital(items: list[Any], hospital: str) -> list[dict[str, Any]]:
    """``items`` (JSON objects) each marked with the hospital they came from."""
    return [{**item, "hospital": hospital} for item in items if isinstance(item, dict)]
