"""The control channel between a robot and the file server, sans-IO.

Messages are JSON objects (one per WebSocket text message) with a ``type``; the table is in
``docs/control.md``. Requests carry an ``id`` that increases strictly on each connection (a
repeated or older id is a replay and is refused); replies carry ``re``, the id they answer.
This module parses and validates messages into typed objects and serialises them; the
asyncio shells (:mod:`shared.net.control`) own the sockets, the file server and the robot
daemon own what a message means.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, TypeAdapter, ValidationError, model_validator

#: Largest control message accepted, bytes (a wound report with its regions fits easily).
MAX_MESSAGE = 256 * 1024
STREAM_NAME = re.compile(r"^(camera-[1-4]|audio|sensors)$")
StreamName = Annotated[str, Field(pattern=STREAM_NAME.pattern)]
Uuid = Annotated[str, Field(pattern=r"^[0-9a-fA-F-]{32,36}$")]
Index = Annotated[int, Field(ge=0, lt=2**31)]


class ControlError(ValueError):
    """A message that cannot be accepted; ``code`` is what the error reply says."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


class _Message(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class _Request(_Message):
    id: int = Field(ge=1, lt=2**53)


# --- robot -> server ------------------------------------------------------------------------


class Bedside(_Message):
    """How the nurse confirmed the patient at the bedside (:mod:`shared.protocol.wristband`):
    ``qr`` with the wristband's ``code``, ``screen``, or ``none`` (not confirmed)."""

    method: Literal["qr", "screen", "none"]
    code: str | None = Field(default=None, min_length=1, max_length=256)
    confirmed_at: float | None = Field(default=None, ge=0, lt=2**33, description="robot clock")

    @model_validator(mode="after")
    def _consistent(self) -> Bedside:
        if (self.method == "qr") != (self.code is not None):
            raise ValueError("a code comes with method qr, and only with it")
        if (self.method == "none") != (self.confirmed_at is None):
            raise ValueError("confirmed_at comes with a confirmation, and only with one")
        return self


class OpenVisit(_Request):
    """Open (or resume) the visit of a booking the robot is booked on."""

    type: Literal["open_visit"] = "open_visit"
    appointment_id: Uuid
    started_at: float = Field(description="robot clock, Unix seconds, when capture began")
    bedside: Bedside | None = Field(
        default=None, description="the bedside confirmation (absent: a resumed capture)"
    )


class OpenStream(_Request):
    """Ask for a media session of one stream of an open visit."""

    type: Literal["open_stream"] = "open_stream"
    visit_id: Uuid
    stream: StreamName
    first_index: Index = Field(description="the index of the next unit the robot will send")
    codec: str = Field(max_length=32)
    width: int = Field(ge=0, le=8192)
    height: int = Field(ge=0, le=8192)
    fps: float = Field(gt=0, le=240)


class StreamEnd(_Request):
    """No more live units on this stream: what is buffered can be sealed now."""

    type: Literal["stream_end"] = "stream_end"
    visit_id: Uuid
    stream: StreamName
    last_index: int = Field(ge=-1, lt=2**31)


class Measurement(_Request):
    """A distance (with its interval), a wound report, sensor readings or an ROI change."""

    type: Literal["measurement"] = "measurement"
    visit_id: Uuid
    kind: Literal["distance", "wound", "sensors", "roi"]
    record_id: str = Field(min_length=1, max_length=64, description="robot's id: idempotent")
    body: dict[str, Any]


class EndVisit(_Request):
    """The capture is over (the robot still uploads what was not acknowledged)."""

    type: Literal["end_visit"] = "end_visit"
    visit_id: Uuid
    frames: dict[StreamName, Annotated[int, Field(ge=0)]]


class ClockReply(_Message):
    """Answer to :class:`ClockProbe`: the robot's receive and send times (its clock)."""

    type: Literal["clock_reply"] = "clock_reply"
    t1: float
    t2: float
    t3: float


RobotMessage = Annotated[
    OpenVisit | OpenStream | StreamEnd | Measurement | EndVisit | ClockReply,
    Field(discriminator="type"),
]


# --- server -> robot ------------------------------------------------------------------------


class Welcome(_Message):
    type: Literal["welcome"] = "welcome"
    robot_id: str
    server_time: float


class VisitOpened(_Message):
    type: Literal["visit"] = "visit"
    re: int
    visit_id: str
    patient_id: str
    resumed: bool


class StreamReady(_Message):
    """Where to send a stream: UDP ``host:port`` (RTCP on port + 1), the session salt."""

    type: Literal["stream"] = "stream"
    re: int
    visit_id: str
    stream: str
    host: str
    port: int
    salt: str = Field(description="8 bytes, hex")


class Ack(_Message):
    type: Literal["ack"] = "ack"
    re: int
    detail: dict[str, Any] | None = None


class Stored(_Message):
    """Units made durable: inclusive ``[first, last]`` index ranges of one stream."""

    type: Literal["stored"] = "stored"
    visit_id: str
    stream: str
    ranges: list[tuple[int, int]]


class ClockProbe(_Message):
    type: Literal["clock_probe"] = "clock_probe"
    t1: float


class Request(_Message):
    """The server asks the robot for something (a physician's action, or its own need).
    ``duplex``: a physician is calling; the robot opens ``/ingest/visits/{id}/duplex``
    (:mod:`shared.protocol.duplex`)."""

    type: Literal["request"] = "request"
    visit_id: str
    what: Literal["key_frame", "roi", "sensors", "end_visit", "duplex"]
    stream: str | None = None
    polygon: list[tuple[float, float]] | None = None
    by: str | None = Field(default=None, description="user id of the physician who asked")


class Error(_Message):
    type: Literal["error"] = "error"
    re: int | None = None
    code: str
    detail: str


ServerMessage = Annotated[
    Welcome | VisitOpened | StreamReady | Ack | Stored | ClockProbe | Request | Error,
    Field(discriminator="type"),
]

_ROBOT: TypeAdapter[Any] = TypeAdapter(RobotMessage)
_SERVER: TypeAdapter[Any] = TypeAdapter(ServerMessage)


def encode(message: _Message) -> str:
    """One message as JSON text."""
    return message.model_dump_json()


def _decode(adapter: TypeAdapter[Any], text: str | bytes) -> Any:
    if len(text) > MAX_MESSAGE:
        raise ControlError("too-large", f"control message of {len(text)} bytes (max {MAX_MESSAGE})")
    try:
        raw = json.loads(text)
    except (ValueError, UnicodeDecodeError):
        raise ControlError("malformed", "control message is not JSON") from None
    if not isinstance(raw, dict) or not isinstance(raw.get("type"), str):
        raise ControlError("malformed", "control message is not an object with a type")
    try:
        return adapter.validate_python(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"][1:]) or "message"
        raise ControlError("invalid", f"{raw['type']!s:.32}: {where}: {first['msg']}") from None


def parse_robot_message(text: str | bytes) -> Any:
    """A message from a robot (the server's side); raises :class:`ControlError`."""
    return _decode(_ROBOT, text)


def parse_server_message(text: str | bytes) -> Any:
    """A message from the server (the robot's side); raises :class:`ControlError`."""
    return _decode(_SERVER, text)


class RequestIds:
    """Replay guard of one connection: request ids must increase strictly."""

    def __init__(self) -> None:
        self.last = 0

    def check(self, message: Any) -> None:
        ident = getattr(message, "id", None)
        if ident is None:
            return
        if ident <= self.last:
            raise ControlError("replay", f"request id {ident} is not above {self.last}")
        self.last = ident


@dataclass(slots=True)
class ClockEstimate:
    """The robot's clock offset from NTP-style probes (RFC 5905's on-wire calculation).

    ``offset`` is robot clock minus server clock (seconds): a robot time ``t`` is server
    time ``t - offset``. The sample with the shortest round trip of the last ``keep`` wins.
    """

    keep: int = 8
    samples: list[tuple[float, float]] | None = None

    def add(self, t1: float, t2: float, t3: float, t4: float) -> None:
        """Server sent at ``t1``, robot received ``t2`` and replied ``t3``, server got ``t4``."""
        delay = (t4 - t1) - (t3 - t2)
        offset = ((t2 - t1) + (t3 - t4)) / 2.0
        if delay < 0 or delay > 30:
            return  # a reply that cannot be true
        samples = self.samples if self.samples is not None else []
        samples.append((delay, offset))
        self.samples = samples[-self.keep :]

    @property
    def offset(self) -> float:
        if not self.samples:
            return 0.0
        return min(self.samples)[1]

    @property
    def round_trip(self) -> float | None:
        return min(self.samples)[0] if self.samples else None

    def to_server(self, robot_time: float) -> float:
        return robot_time - self.offset


def ranges(indices: list[int]) -> list[tuple[int, int]]:
    """Sorted indices -> inclusive runs: [1, 2, 3, 7] -> [(1, 3), (7, 7)]."""
    out: list[tuple[int, int]] = []
    for i in sorted(set(indices)):
        if out and i == out[-1][1] + 1:
            out[-1] = (out[-1][0], i)
        else:
            out.append((i, i))
    return out


def expand(runs: list[tuple[int, int]], limit: int = 1 << 20) -> list[int]:
    """Inclusive runs -> indices (at most ``limit``: a bad message cannot explode)."""
    out: list[int] = []
    for first, last in runs:
        if last < first or len(out) + (last - first + 1) > limit:
            raise ControlError("invalid", "index ranges are reversed or too long")
        out.extend(range(first, last + 1))
    return out
