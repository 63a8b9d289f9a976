"""The robot's side of the admin service: sign-in (client credentials), its agenda, and the
unscheduled encounters a mobile unit opens for the physician on call."""

from __future__ import annotations

import time
from datetime import UTC, datetime
from typing import Any

import httpx

from robot_client.credentials import Credentials
from shared.errors import (
    AccessDenied,
    AuthenticationError,
    ConflictError,
    RuleViolation,
    TelemedError,
)

#: The admin service's refusals of an unscheduled encounter, as this project's errors.
_REFUSALS: dict[int, type[TelemedError]] = {
    403: AccessDenied,
    409: ConflictError,
    422: RuleViolation,
}

#: Renew the access token this long before it expires (seconds).
RENEW_BEFORE_S = 60.0


class AdminLink:
    """Signs the robot in and reads its bookings.

    Parameters
    ----------
    creds : Credentials
    admin_url : str
        The admin service's base URL.
    """

    def __init__(self, creds: Credentials, admin_url: str) -> None:
        self.creds = creds
        self.client = httpx.AsyncClient(
            base_url=admin_url, verify=creds.ssl_context(), timeout=httpx.Timeout(15.0)
        )
        self._token: str | None = None
        self._expires = 0.0

    async def token(self) -> str:
        """A valid access token (signed in again shortly before the last one expires)."""
        if self._token is None or time.time() > self._expires - RENEW_BEFORE_S:
            resp = await self.client.post(
                "/auth/token",
                data={
                    "grant_type": "client_credentials",
                    "client_id": self.creds.serial_number,
                    "client_secret": self.creds.client_secret,
                },
            )
            if resp.status_code in (400, 401):
                raise AuthenticationError("the admin service refused the robot's credentials")
            resp.raise_for_status()
            body = resp.json()
            self._token = str(body["access_token"])
            self._expires = time.time() + float(body.get("expires_in", 300))
        return self._token

    async def agenda(self) -> list[dict[str, Any]]:
        """Bookings not yet over, in time order."""
        now = datetime.now(UTC).isoformat().replace("+00:00", "Z")
        headers = {"Authorization": f"Bearer {await self.token()}"}
        resp = await self.client.get(
            f"/robots/{self.creds.robot_id}/agenda",
            params={"from": now, "limit": 100},
            headers=headers,
        )
        resp.raise_for_status()
        items = resp.json()["items"]
        return [a for a in items if a["status"] in ("booked", "arrived")]

    async def open_unscheduled(
        self, patient_mrn: str | None = None, minutes: int | None = None
    ) -> dict[str, Any]:
        """Open an unscheduled encounter now (a mobile unit's patient with no booking): the
        admin service books this robot for the physician on call, the patient named by
        ``patient_mrn`` or, without it, a new record registered as unknown.

        Returns
        -------
        dict
            The booking, in the agenda's shape (``id``, ``starts_at``, ``ends_at``,
            ``patient_id`` ...), plus ``patient_identifier`` and ``patient_unknown``.

        Raises
        ------
        ConflictError
            Nobody is on call, or the robot is booked now (409).
        RuleViolation
            The MRN names no active patient (422).
        AccessDenied
            Not a robot's sign-in (403).
        """
        body: dict[str, Any] = {}
        if patient_mrn is not None:
            body["patient_identifier"] = patient_mrn
        if minutes is not None:
            body["minutes"] = minutes
        headers = {"Authorization": f"Bearer {await self.token()}"}
        resp = await self.client.post("/unscheduled-encounters", json=body, headers=headers)
        refusal = _REFUSALS.get(resp.status_code)
        if refusal is not None:
            try:
                detail = str(resp.json().get("detail") or resp.reason_phrase)
            except ValueError:
                detail = resp.reason_phrase
            raise refusal(f"the admin service refused the unscheduled encounter: {detail}")
        resp.raise_for_status()
        opened: dict[str, Any] = resp.json()
        return opened

    async def aclose(self) -> None:
        await self.client.aclose()


def parse_time(text: str) -> float:
    """RFC 3339 -> Unix seconds."""
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()
