"""DICOMweb (PS3.18) for hospital PACS tools and viewers: STOW-RS, QIDO-RS, WADO-RS.

=====================================================  =====================================
route                                                  answer
=====================================================  =====================================
``POST /studies``                                      STOW-RS (10.5): store the files of a
                                                       ``multipart/related`` body
``GET /studies``, ``/studies/{study}/series``,         QIDO-RS (10.6): the matching studies,
``/studies/{study}/instances``,                        series, instances (DICOM JSON)
``/studies/{study}/series/{series}/instances``
``GET /studies/{study}[/series/{series}                WADO-RS (10.4): the stored files,
[/instances/{instance}]]``                             ``multipart/related``, byte for byte
``GET ...[/instances/{instance}]/metadata``            WADO-RS metadata (DICOM JSON)
``GET .../instances/{instance}/frames/{frames}``       WADO-RS frames (native pixel data)
=====================================================  =====================================

**STOW-RS.** The body is ``multipart/related; type="application/dicom"``, one DICOM Part-10
file per part. Each part is checked as ``POST /patients/{id}/radiology`` checks a file
(:func:`file_server.dicom.parse_instance`) and filed under the patient whose MRN is its
``PatientID``, if the caller is on that patient's care team
(:func:`shared.api.access.check_patient`; a refusal is audited as denied under the
patient). The answer is the DICOM JSON of PS3.18 10.5.3: ``RetrieveURL`` and
``ReferencedSOPSequence`` of the stored instances (each with its ``RetrieveURL``, the
patient route), ``FailedSOPSequence`` of the refused ones with a ``FailureReason``
(``0xC000`` cannot understand: not DICOM, invalid, no such patient or not the caller's;
``0x0111`` a SOP instance stored already with other content); 200 when every part was
stored, 202 when some were, 409 when none was. A body that is not ``multipart/related`` is
415; one over the import's size limit 413. Parts are stored one at a time, each committed
with its audit entry, so a refused part never undoes another.

**QIDO-RS** searches the instances of the caller's patients only: those
:func:`~shared.api.access.check_patient` lets the caller reach (the care team, a live
break-glass grant, the escorting nurse), as a query (:func:`_visible`); another's patient's
studies are never matched, by any key, and the path's study or series UID narrows the
search as the key would. Matching keys (a keyword or its 8-hex tag): ``PatientID`` and
``StudyDescription`` (``*`` and ``?`` wildcards), ``StudyInstanceUID``,
``SeriesInstanceUID``, ``SOPInstanceUID``, ``SOPClassUID`` (UID lists), ``Modality``
(series and instances), ``ModalitiesInStudy`` (studies), ``StudyDate`` (a date or a range,
either end open); ``limit`` (at most :data:`MAX_RESULTS`), ``offset``; ``includefield`` is
checked but every attribute the index holds is returned anyway (study: the patient's name,
MRN, birth date and sex from the records, date, description, modalities, counts; series:
modality, number, count; instance: class, number, transfer syntax; each with its
``RetrieveURL``). A DICOM attribute that is not a key of the level, and ``fuzzymatching=true``,
are ignored with a ``Warning: 299`` header; a key that names no attribute, or a malformed
value, is 400 problem JSON; a malformed UID in the path 422; an ``Accept`` without
``application/dicom+json`` (or ``application/json``) 406. No match is **204** with an
empty body, as PS3.18 8.3.4.4.1 says (CP-2473 would make it 200 with ``[]``; clients such as
``dicomweb-client`` take either). Each answer is audited, one entry per patient shown
(break-glass flagged), or one with no patient when nothing matched.

**WADO-RS** names its instances by UID: none stored is 404; an instance of a patient the
caller may not reach is 403, audited as denied under the patient, exactly as the patient
routes answer. The files are served as stored, never transcoded: an ``Accept`` of
``multipart/related; type="application/dicom"`` with no ``transfer-syntax``, ``*``, or the
stored one (or ``*/*``, or none); anything else is 406 problem JSON. Each part is
``application/dicom; transfer-syntax=...``, the file's plaintext SHA-256 checked; a damaged
first file is a 500 problem (audited), a later one of a series or study ends the body
without its closing delimiter (the status is sent by then). Metadata is the PS3.18 F.2 JSON
of each data set as pydicom reads it (:func:`file_server.dicom.dicom_json`), bulk data
(pixel data, binary values over 1 KiB) left out; ``application/dicom+json`` only. Frames
(1-based, comma-separated) of an instance of native little-endian pixel data are parts of
``multipart/related; type="application/octet-stream"`` (Explicit VR Little Endian, as
OHIF's WADO-RS image loader asks); compressed pixel data are 406 (never transcoded), a
frame past the last 404. Every retrieve is audited under the patient with the instances'
ids.
"""

from __future__ import annotations

import asyncio
import enum
import hashlib
import re
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from datetime import date, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from fastapi.responses import JSONResponse, StreamingResponse
from pydicom.datadict import keyword_for_tag, tag_for_keyword
from sqlalchemy import ColumnElement, exists, false, or_, select

from file_server.api import radiology
from file_server.api.records import MediaIntegrityError, _ctx
from file_server.context import ServerContext
from file_server.dicom import (
    DICOM_MEDIA_TYPE,
    FRAME_SYNTAXES,
    ParsedInstance,
    dicom_json,
    native_frames,
    parse_instance,
)
from file_server.storage.base import BlobMissing, IntegrityError
from file_server.storage.sealing import open_object
from shared.api.access import PatientGrant, check_patient, escorted_by, in_care_team
from shared.api.deps import AuditDep, AuditRecorder, ClinicianDep, DbDep, Principal
from shared.api.problems import problem_responses
from shared.db import BreakGlassGrant, Patient, RadiologyInstance, Role, utcnow
from shared.db.audit import AuditAction, AuditOutcome
from shared.errors import AccessDenied, ConflictError, NotFoundError, RecordError

router = APIRouter(tags=["radiology"], responses=problem_responses(401, 403, 413, 415))

#: The DICOM JSON media type of the answer.
DICOM_JSON = "application/dicom+json"
#: PS3.18 failure reasons.
CANNOT_UNDERSTAND = 0xC000
DUPLICATE_SOP = 0x0111

_BOUNDARY = re.compile(r'boundary=(?:"([^"]{1,70})"|([^\s;]{1,70}))', re.IGNORECASE)


class UnsupportedMediaType(RecordError):
    """The store request's body is not ``multipart/related`` DICOM."""

    status = 415
    title = "Unsupported media type"
    slug = "unsupported-media-type"


def split_related(body: bytes, content_type: str) -> list[tuple[str, bytes]]:
    """The parts of a ``multipart/related`` body: (content type, bytes) each.

    Parameters
    ----------
    body : bytes
        The request body.
    content_type : str
        Its ``Content-Type`` header (the boundary is read from it).

    Returns
    -------
    list of (str, bytes)
        Each part's lower-cased media type (``""`` if it has none) and content.

    Raises
    ------
    UnsupportedMediaType
        Not ``multipart/related``, no boundary, or no closing delimiter.
    """
    if not content_type.lower().startswith("multipart/related"):
        raise UnsupportedMediaType('a STOW-RS body is multipart/related; type="application/dicom"')
    found = _BOUNDARY.search(content_type)
    if found is None:
        raise UnsupportedMediaType("the multipart/related body has no boundary")
    delimiter = b"\r\n--" + (found.group(1) or found.group(2)).encode("latin-1")
    pieces = (b"\r\n" + body).split(delimiter)
    parts: list[tuple[str, bytes]] = []
    for piece in pieces[1:]:
        if piece.startswith(b"--"):
            return parts
        line_end = piece.find(b"\r\n")
        head_end = piece.find(b"\r\n\r\n", line_end)
        if line_end < 0 or head_end < 0:
            raise UnsupportedMediaType("a part of the multipart/related body has no header end")
        media = ""
        for line in piece[line_end + 2 : head_end].split(b"\r\n"):
            name, _, value = line.decode("latin-1").partition(":")
            if name.strip().lower() == "content-type":
                media = value.split(";")[0].strip().lower()
        parts.append((media, piece[head_end + 4 :]))
    raise UnsupportedMediaType("the multipart/related body has no closing delimiter")


def _failed(reason: int, parsed: ParsedInstance | None) -> dict[str, Any]:
    item: dict[str, Any] = {"00081197": {"vr": "US", "Value": [reason]}}
    if parsed is not None:
        item["00081150"] = {"vr": "UI", "Value": [parsed.sop_class_uid]}
        item["00081155"] = {"vr": "UI", "Value": [parsed.sop_uid]}
    return item


@router.post(
    "/studies",
    responses={
        200: {"content": {DICOM_JSON: {}}, "description": "every instance stored"},
        202: {"content": {DICOM_JSON: {}}, "description": "some instances stored"},
        409: {"content": {DICOM_JSON: {}}, "description": "no instance stored"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"multipart/related": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def store_studies(
    request: Request, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> JSONResponse:
    """STOW-RS: store the DICOM files of a ``multipart/related`` body, each under the
    patient its ``PatientID`` names (the caller's patients only); PS3.18 DICOM JSON."""
    parts = split_related(await radiology._body(request), request.headers.get("content-type", ""))
    ctx = _ctx(request)
    stored: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    for media, data in parts:
        parsed: ParsedInstance | None = None
        try:
            if media not in ("", DICOM_MEDIA_TYPE):
                raise UnsupportedMediaType("a part is not application/dicom")
            parsed = await asyncio.to_thread(parse_instance, data)
            patient = await db.scalar(
                select(Patient).where(Patient.identifier == parsed.patient_id)
            )
            if patient is None:
                raise AccessDenied("no patient of yours has this MRN")
            grant = await check_patient(db, audit, principal, patient.id, AuditAction.create,
                                        radiology.ENTITY)  # fmt: skip
            view, _ = await radiology.store_instance(ctx, audit, principal, patient, grant,
                                                     parsed, data)  # fmt: skip
        except ConflictError:
            await db.rollback()
            failed.append(_failed(DUPLICATE_SOP, parsed))
            continue
        except (RecordError, AccessDenied):
            await db.rollback()
            failed.append(_failed(CANNOT_UNDERSTAND, parsed))
            continue
        stored.append({
            "00081150": {"vr": "UI", "Value": [view.sop_class_uid]},
            "00081155": {"vr": "UI", "Value": [view.sop_uid]},
            "00081190": {"vr": "UR", "Value": [view.url]},
        })  # fmt: skip
    answer: dict[str, Any] = {}
    if stored:
        answer["00081199"] = {"vr": "SQ", "Value": stored}
    if failed:
        answer["00081198"] = {"vr": "SQ", "Value": failed}
    status = 200 if stored and not failed else 202 if stored else 409
    return JSONResponse(answer, status_code=status, media_type=DICOM_JSON)


# --- QIDO-RS and WADO-RS -----------------------------------------------------------------

#: The multipart media type of a WADO-RS retrieve of DICOM instances.
DICOM_MULTIPART = f'multipart/related; type="{DICOM_MEDIA_TYPE}"'
#: Most matches one QIDO-RS answer holds (more: a ``Warning`` header; page with ``offset``).
MAX_RESULTS = 1000
#: Longest value of a matching key: a list of UIDs, any other.
MAX_UIDS, MAX_TEXT = 4096, 256
#: A UID (PS3.5 9.1): dot-separated numbers without leading zeros, 64 characters at most.
UID_PATTERN = r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$"
_UID_RE = re.compile(UID_PATTERN)
_DATE_RANGE = re.compile(r"^(\d{8})?(-)?(\d{8})?$")
_TAG = re.compile(r"^[0-9A-Fa-f]{8}$")

StudyUid = Annotated[str, Path(pattern=UID_PATTERN, max_length=64,
                               description="StudyInstanceUID (0020,000D)")]  # fmt: skip
SeriesUid = Annotated[str, Path(pattern=UID_PATTERN, max_length=64,
                                description="SeriesInstanceUID (0020,000E)")]  # fmt: skip
InstanceUid = Annotated[str, Path(pattern=UID_PATTERN, max_length=64,
                                  description="SOPInstanceUID (0008,0018)")]  # fmt: skip


class InvalidQuery(RecordError):
    """A QIDO-RS query key or value that is not valid (PS3.18 8.3.4: 400)."""

    status = 400
    title = "Invalid query"
    slug = "invalid-query"


class NotAcceptable(RecordError):
    """No media type of the request's ``Accept`` can be served."""

    status = 406
    title = "Not acceptable"
    slug = "not-acceptable"


class Level(enum.Enum):
    """The QIDO-RS query levels."""

    study = "study"
    series = "series"
    instance = "instance"


#: The matching keys each level supports (a key of the level's or a higher one).
_KEYS = {
    Level.study: {"PatientID", "StudyInstanceUID", "StudyDate", "StudyDescription",
                  "ModalitiesInStudy"},
    Level.series: {"PatientID", "StudyInstanceUID", "StudyDate", "StudyDescription",
                   "SeriesInstanceUID", "Modality"},
    Level.instance: {"PatientID", "StudyInstanceUID", "StudyDate", "StudyDescription",
                     "SeriesInstanceUID", "Modality", "SOPInstanceUID", "SOPClassUID"},
}  # fmt: skip
_UID_KEYS = {"StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID", "SOPClassUID"}
_LIST_KEYS = _UID_KEYS | {"Modality", "ModalitiesInStudy"}
_CONTROL = {"limit", "offset", "includefield", "fuzzymatching"}


def _qido_parameters(level: Level) -> list[dict[str, Any]]:
    """The OpenAPI description of a level's query parameters (checked by :func:`_query`)."""
    text = {"type": "string", "maxLength": MAX_TEXT}
    uids = {"type": "string", "maxLength": MAX_UIDS, "description": "UIDs, comma-separated"}
    schemas: dict[str, dict[str, Any]] = {
        "PatientID": {**text, "description": "the MRN; * and ? are wildcards"},
        "StudyInstanceUID": uids,
        "StudyDate": {"type": "string", "pattern": r"^(\d{8})?-?(\d{8})?$",
                      "description": "YYYYMMDD, or a range YYYYMMDD-YYYYMMDD (either end open)"},
        "StudyDescription": {**text, "description": "* and ? are wildcards"},
        "ModalitiesInStudy": {**text, "description": "modalities, comma-separated"},
        "SeriesInstanceUID": uids,
        "Modality": {**text, "description": "modalities, comma-separated"},
        "SOPInstanceUID": uids,
        "SOPClassUID": uids,
    }  # fmt: skip
    params = [{"name": k, "in": "query", "required": False, "schema": schemas[k]}
              for k in sorted(_KEYS[level])]  # fmt: skip
    params += [
        {"name": "limit", "in": "query", "required": False,
         "schema": {"type": "integer", "minimum": 1, "maximum": MAX_RESULTS}},
        {"name": "offset", "in": "query", "required": False,
         "schema": {"type": "integer", "minimum": 0, "maximum": 2**31 - 1}},
        {"name": "includefield", "in": "query", "required": False,
         "schema": {"type": "string", "maxLength": 1024,
                    "description": "'all', or keywords or tags (every attribute the index "
                                   "holds is returned whatever it names)"}},
        {"name": "fuzzymatching", "in": "query", "required": False,
         "schema": {"type": "string", "enum": ["true", "false"]}},
    ]  # fmt: skip
    return params


@dataclass
class Query:
    """A parsed QIDO-RS query: matching values by keyword, paging, what was ignored."""

    match: dict[str, list[str]] = field(default_factory=dict)
    limit: int | None = None
    offset: int = 0
    ignored: list[str] = field(default_factory=list)
    fuzzy: bool = False


def _keyword(key: str) -> str | None:
    """The DICOM keyword a query key names (a keyword or an 8-hex tag), or None."""
    if _TAG.match(key):
        return keyword_for_tag(int(key, 16)) or key.upper()
    if tag_for_keyword(key) is not None:
        return key
    return None


def _int_param(value: str, name: str, low: int, high: int) -> int:
    if not value.isascii() or not value.isdigit() or len(value) > 10:
        raise InvalidQuery(f"{name} is not a whole number")
    number = int(value)
    if not low <= number <= high:
        raise InvalidQuery(f"{name} is out of range ({low} to {high})")
    return number


def _date(value: str) -> str:
    try:
        datetime.strptime(value, "%Y%m%d")
    except ValueError:
        raise InvalidQuery("StudyDate is not a date (YYYYMMDD)") from None
    return value


def _query(request: Request, level: Level) -> Query:
    """Read a QIDO-RS query string (PS3.18 8.3.4) for ``level``.

    Raises
    ------
    InvalidQuery
        A key that is no DICOM attribute nor a query parameter, a malformed value.
    """
    q = Query()
    for key, value in request.query_params.multi_items():
        if key == "limit":
            q.limit = _int_param(value, "limit", 1, MAX_RESULTS)
        elif key == "offset":
            q.offset = _int_param(value, "offset", 0, 2**31 - 1)
        elif key == "includefield":
            for name in filter(None, (v.strip() for v in value.split(","))):
                if name != "all" and _keyword(name.split(".")[0]) is None:
                    raise InvalidQuery("includefield names no DICOM attribute")
        elif key == "fuzzymatching":
            if value not in ("true", "false"):
                raise InvalidQuery("fuzzymatching is true or false")
            q.fuzzy = value == "true"
        else:
            keyword = _keyword(key)
            if keyword is None:
                raise InvalidQuery("a query key names no DICOM attribute (keyword or tag)")
            if value in ("", "*"):  # universal matching
                continue
            if keyword not in _KEYS[level]:
                q.ignored.append(keyword)
                continue
            if keyword in q.match and keyword not in _LIST_KEYS:
                raise InvalidQuery(f"{keyword} is given twice")
            if len(value) > (MAX_UIDS if keyword in _UID_KEYS else MAX_TEXT):
                raise InvalidQuery(f"{keyword} is too long")
            values = [v.strip() for v in re.split(r"[,\\]", value)] if keyword in _LIST_KEYS \
                else [value]  # fmt: skip
            if keyword in _UID_KEYS and not all(len(v) <= 64 and _UID_RE.match(v) for v in values):
                raise InvalidQuery(f"{keyword} is not a list of UIDs")
            if keyword == "StudyDate":
                found = _DATE_RANGE.match(value)
                if (
                    found is None
                    or not (found.group(1) or found.group(3))
                    or (found.group(2) is None and found.group(3) is not None)
                ):
                    raise InvalidQuery("StudyDate is YYYYMMDD or a range YYYYMMDD-YYYYMMDD")
                low = _date(found.group(1)) if found.group(1) else ""
                high = _date(found.group(3)) if found.group(3) else ""
                values = [low, high if found.group(2) else low]
            q.match.setdefault(keyword, []).extend(values)
    return q


def _wildcard(pattern: str) -> re.Pattern[str]:
    """A DICOM wildcard match (``*`` any run, ``?`` one character; PS3.4 C.2.2.2.4)."""
    return re.compile("".join(".*" if c == "*" else "." if c == "?" else re.escape(c)
                              for c in pattern) + r"\Z", re.DOTALL)  # fmt: skip


@dataclass(frozen=True)
class _Row:
    id: uuid.UUID
    patient_id: uuid.UUID
    study_uid: str
    series_uid: str
    sop_uid: str
    sop_class_uid: str
    transfer_syntax_uid: str
    modality: str | None
    study_date: str | None
    study_description: str | None
    series_number: int | None
    instance_number: int | None
    mrn: str
    family_name: str
    given_name: str
    birth_date: date | None
    gender: str


_COLUMNS = (
    RadiologyInstance.id, RadiologyInstance.patient_id, RadiologyInstance.study_uid,
    RadiologyInstance.series_uid, RadiologyInstance.sop_uid, RadiologyInstance.sop_class_uid,
    RadiologyInstance.transfer_syntax_uid, RadiologyInstance.modality,
    RadiologyInstance.study_date, RadiologyInstance.study_description,
    RadiologyInstance.series_number, RadiologyInstance.instance_number,
    Patient.identifier.label("mrn"), Patient.family_name, Patient.given_name,
    Patient.birth_date, Patient.gender,
)  # fmt: skip


def _visible(p: Principal) -> ColumnElement[bool]:
    """The instances whose patient ``p`` may reach: what :func:`check_patient` allows (the
    care team, a live break-glass grant, the escorting nurse), as a query."""
    patient = RadiologyInstance.patient_id
    if p.role == Role.physician:
        return or_(
            in_care_team(p.id, patient),
            exists().where(BreakGlassGrant.user_id == p.id, BreakGlassGrant.patient_id == patient,
                           BreakGlassGrant.expires_at > utcnow()),
        )  # fmt: skip
    if p.role == Role.nurse:
        return escorted_by(p.id, patient)
    return false()


def _matches(row: _Row, q: Query, level: Level) -> bool:
    m = q.match
    for keyword, attr in (("StudyInstanceUID", row.study_uid),
                          ("SeriesInstanceUID", row.series_uid),
                          ("SOPInstanceUID", row.sop_uid), ("SOPClassUID", row.sop_class_uid),
                          ("Modality", row.modality)):  # fmt: skip
        if keyword in m and attr not in m[keyword]:
            return False
    if "PatientID" in m and not _wildcard(m["PatientID"][0]).match(row.mrn):
        return False
    if "StudyDescription" in m and not _wildcard(m["StudyDescription"][0]).match(
        row.study_description or ""
    ):
        return False
    if "StudyDate" in m:
        low, high = m["StudyDate"][-2:]
        if row.study_date is None or row.study_date < low or (high and row.study_date > high):
            return False
    return True


def _element(vr: str, *values: Any) -> dict[str, Any]:
    kept = [v for v in values if v is not None and v != ""]
    return {"vr": vr, "Value": kept} if kept else {"vr": vr}


_SEX = {"male": "M", "female": "F", "other": "O"}


def _study_attrs(row: _Row) -> dict[str, Any]:
    name = "^".join(n for n in (row.family_name, row.given_name) if n)
    return {
        "00080005": _element("CS", "ISO_IR 192"),
        "00080020": _element("DA", row.study_date),
        "00081030": _element("LO", row.study_description),
        "00100010": _element("PN", {"Alphabetic": name} if name else None),
        "00100020": _element("LO", row.mrn),
        "00100030": _element(
            "DA", row.birth_date.strftime("%Y%m%d") if row.birth_date else None
        ),  # fmt: skip
        "00100040": _element("CS", _SEX.get(str(row.gender))),
        "0020000D": _element("UI", row.study_uid),
    }


def _series_attrs(row: _Row) -> dict[str, Any]:
    return {
        "00080060": _element("CS", row.modality),
        "0020000E": _element("UI", row.series_uid),
        "00200011": _element("IS", row.series_number),
    }


def _url(base: str, *uids: str) -> str:
    parts = ("studies", "series", "instances")
    return base + "".join(f"/{kind}/{uid}" for kind, uid in zip(parts, uids, strict=False))


def _answer(
    level: Level, rows: list[_Row], q: Query, base: str
) -> tuple[list[dict[str, Any]], list[tuple[uuid.UUID, str]], bool]:
    """The matches of ``level`` in PS3.18 F.2 JSON, study order, one page; the (patient,
    record) pairs shown (for the audit); whether matches were left off past the page."""
    groups: dict[str, list[_Row]] = {}
    if level is Level.study:
        for row in rows:
            groups.setdefault(row.study_uid, []).append(row)
        modalities = q.match.get("ModalitiesInStudy")
        keys = [k for k, g in groups.items() if modalities is None or any(
            r.modality in modalities for r in g)]  # fmt: skip
        keys.sort(key=lambda k: (groups[k][0].study_date or "", k))
    elif level is Level.series:
        for row in rows:
            groups.setdefault(row.series_uid, []).append(row)
        keys = sorted(groups, key=lambda k: (groups[k][0].study_date or "",
                                             groups[k][0].study_uid,
                                             groups[k][0].series_number or 0, k))  # fmt: skip
    else:
        groups = {row.sop_uid: [row] for row in rows}
        keys = sorted(groups, key=lambda k: (groups[k][0].study_date or "",
                                             groups[k][0].study_uid,
                                             groups[k][0].series_number or 0,
                                             groups[k][0].series_uid,
                                             groups[k][0].instance_number or 0, k))  # fmt: skip
    limit = q.limit or MAX_RESULTS
    page = keys[q.offset : q.offset + limit]
    more = q.limit is None and len(keys) > q.offset + limit
    out: list[dict[str, Any]] = []
    shown: list[tuple[uuid.UUID, str]] = []
    for key in page:
        group = groups[key]
        first = group[0]
        item = _study_attrs(first)
        if level is Level.study:
            item["00080061"] = _element("CS", *sorted({r.modality for r in group if r.modality}))
            item["00201206"] = _element("IS", len({r.series_uid for r in group}))
            item["00201208"] = _element("IS", len(group))
            item["00081190"] = _element("UR", _url(base, first.study_uid))
        elif level is Level.series:
            item.update(_series_attrs(first))
            item["00201209"] = _element("IS", len(group))
            item["00081190"] = _element("UR", _url(base, first.study_uid, first.series_uid))
        else:
            item.update(_series_attrs(first))
            item["00080016"] = _element("UI", first.sop_class_uid)
            item["00080018"] = _element("UI", first.sop_uid)
            item["00083002"] = _element("UI", first.transfer_syntax_uid)
            item["00200013"] = _element("IS", first.instance_number)
            item["00081190"] = _element("UR", _url(base, first.study_uid, first.series_uid,
                                                   first.sop_uid))  # fmt: skip
        out.append(dict(sorted(item.items())))
        shown.append((first.patient_id, key))
    return out, shown, more


def _base(request: Request) -> str:
    return str(request.base_url).rstrip("/")


async def _search(
    request: Request, db: DbDep, principal: Principal, audit: AuditRecorder, level: Level,
    study: str | None = None, series: str | None = None,
) -> Response:  # fmt: skip
    q = _query(request, level)
    if not _accepts_json(request):
        raise NotAcceptable("search results are served as application/dicom+json only")
    for keyword, uid in (("StudyInstanceUID", study), ("SeriesInstanceUID", series)):
        if uid is not None:  # the path's UID narrows the search as the key would
            wanted = q.match.get(keyword)
            q.match[keyword] = [uid] if wanted is None or uid in wanted else []
    query = select(*_COLUMNS).join(Patient, Patient.id == RadiologyInstance.patient_id)
    query = query.where(_visible(principal))
    for keyword, column in (("StudyInstanceUID", RadiologyInstance.study_uid),
                            ("SeriesInstanceUID", RadiologyInstance.series_uid),
                            ("SOPInstanceUID", RadiologyInstance.sop_uid)):  # fmt: skip
        if keyword in q.match:
            query = query.where(column.in_(q.match[keyword]))
    rows = [_Row(**r._asdict()) for r in (await db.execute(query)).all()]
    rows = [r for r in rows if _matches(r, q, level)]
    items, shown, more = _answer(level, rows, q, _base(request))
    by_patient: dict[uuid.UUID, list[tuple[uuid.UUID, str]]] = {}
    for patient, key in shown:
        by_patient.setdefault(patient, []).append((patient, key))
    detail = {"view": f"qido-{level.value}", "study": study, "series": series}
    if not by_patient:
        await audit.record_listing(radiology.ENTITY, [], detail=detail)
    for patient, records in by_patient.items():
        grant = await check_patient(db, audit, principal, patient, AuditAction.read,
                                    radiology.ENTITY)  # fmt: skip
        await audit.record_listing(radiology.ENTITY, records, break_glass=grant.break_glass,
                                   reason=grant.reason, detail=detail)  # fmt: skip
    await audit.commit()
    warnings = []
    if q.ignored:
        names = ", ".join(sorted(set(q.ignored)))[:200]
        warnings.append(f'299 telemed "matching keys not supported at this level, ignored: '
                        f'{names}"')  # fmt: skip
    if q.fuzzy:
        warnings.append('299 telemed "fuzzy matching is not supported"')
    if more:
        warnings.append('299 telemed "the number of results exceeded the maximum supported '
                        'by the server; additional results can be requested (offset)"')  # fmt: skip
    headers = {"Cache-Control": "no-store"}
    if warnings:
        headers["Warning"] = ", ".join(warnings)
    if not items:  # PS3.18 8.3.4.4.1: no match is 204 with an empty payload
        return Response(status_code=204, headers=headers)
    return JSONResponse(items, media_type=DICOM_JSON, headers=headers)


_SEARCH: dict[int | str, dict[str, Any]] = {
    200: {"content": {DICOM_JSON: {"schema": {"type": "array", "items": {"type": "object"}}}},
          "description": "the matches (PS3.18 F.2 DICOM JSON)"},
    204: {"description": "no match"},
    **problem_responses(400, 406, 422),
}  # fmt: skip


@router.get("/studies", responses=_SEARCH,
            openapi_extra={"parameters": _qido_parameters(Level.study)})  # fmt: skip
async def search_studies(
    request: Request, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """QIDO-RS: the studies of the caller's patients matching the query (PS3.18 10.6)."""
    return await _search(request, db, principal, audit, Level.study)


@router.get("/studies/{study}/series", responses=_SEARCH,
            openapi_extra={"parameters": _qido_parameters(Level.series)})  # fmt: skip
async def search_series(
    request: Request, study: StudyUid, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """QIDO-RS: the study's series matching the query."""
    return await _search(request, db, principal, audit, Level.series, study)


@router.get("/studies/{study}/instances", responses=_SEARCH,
            openapi_extra={"parameters": _qido_parameters(Level.instance)})  # fmt: skip
async def search_study_instances(
    request: Request, study: StudyUid, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """QIDO-RS: the study's instances matching the query."""
    return await _search(request, db, principal, audit, Level.instance, study)


@router.get("/studies/{study}/series/{series}/instances", responses=_SEARCH,
            openapi_extra={"parameters": _qido_parameters(Level.instance)})  # fmt: skip
async def search_instances(
    request: Request, study: StudyUid, series: SeriesUid, db: DbDep, principal: ClinicianDep,
    audit: AuditDep,
) -> Response:  # fmt: skip
    """QIDO-RS: the series' instances matching the query."""
    return await _search(request, db, principal, audit, Level.instance, study, series)


# --- WADO-RS -----------------------------------------------------------------------------


def _media_ranges(accept: str) -> list[tuple[str, dict[str, str]]]:
    """The media ranges of an ``Accept`` header (quote-aware), q=0 dropped."""
    ranges: list[tuple[str, dict[str, str]]] = []
    for item in re.findall(r'(?:[^,"]|"[^"]*")+', accept):
        pieces = re.findall(r'(?:[^;"]|"[^"]*")+', item)
        if not pieces:
            continue
        media = pieces[0].strip().lower()
        params: dict[str, str] = {}
        for piece in pieces[1:]:
            name, _, value = piece.partition("=")
            params[name.strip().lower()] = value.strip().strip('"')
        if params.get("q", "1").strip() in ("0", "0.", "0.0", "0.00", "0.000"):
            continue
        if media:
            ranges.append((media, params))
    return ranges


def _accepts_dicom(request: Request, syntaxes: set[str]) -> bool:
    """Whether the ``Accept`` takes ``multipart/related; type="application/dicom"`` of the
    stored transfer syntaxes (the files are served as stored, never transcoded: no
    ``transfer-syntax`` parameter, ``*``, or the stored one)."""
    accept = request.headers.get("accept", "").strip()
    if not accept:
        return True
    for media, params in _media_ranges(accept):
        if media in ("*/*", "multipart/*"):
            return True
        if media != "multipart/related":
            continue
        kind = params.get("type", DICOM_MEDIA_TYPE).lower()
        if kind not in (DICOM_MEDIA_TYPE, "application/*", "*/*"):
            continue
        syntax = params.get("transfer-syntax", "*")
        if syntax == "*" or {syntax} == syntaxes:
            return True
    return False


def _accepts_json(request: Request) -> bool:
    accept = request.headers.get("accept", "").strip()
    if not accept:
        return True
    return any(media in (DICOM_JSON, "application/json", "application/*", "*/*")
               for media, _ in _media_ranges(accept))  # fmt: skip


async def _resolve(
    db: DbDep, audit: AuditRecorder, principal: Principal, study: str, series: str | None,
    instance: str | None,
) -> tuple[list[RadiologyInstance], dict[uuid.UUID, PatientGrant]]:  # fmt: skip
    """The stored instances the path names, each patient's access checked (403 audited as
    denied, as the patient routes answer); none is 404."""
    query = select(RadiologyInstance).where(RadiologyInstance.study_uid == study)
    if series is not None:
        query = query.where(RadiologyInstance.series_uid == series)
    if instance is not None:
        query = query.where(RadiologyInstance.sop_uid == instance)
    rows = list((await db.scalars(query.order_by(
        RadiologyInstance.series_number, RadiologyInstance.series_uid,
        RadiologyInstance.instance_number, RadiologyInstance.sop_uid))).all())  # fmt: skip
    if not rows:
        raise NotFoundError("no stored instance has these UIDs")
    grants: dict[uuid.UUID, PatientGrant] = {}
    for row in rows:
        if row.patient_id not in grants:
            grants[row.patient_id] = await check_patient(
                db, audit, principal, row.patient_id, AuditAction.read, radiology.ENTITY
            )
    return rows, grants


async def _audit_reads(
    audit: AuditRecorder, rows: list[RadiologyInstance], grants: dict[uuid.UUID, PatientGrant],
    view: str,
) -> None:  # fmt: skip
    for patient, grant in grants.items():
        records = [(r.patient_id, r.id) for r in rows if r.patient_id == patient]
        await audit.record_listing(radiology.ENTITY, records, break_glass=grant.break_glass,
                                   reason=grant.reason, detail={"view": view})  # fmt: skip
    await audit.commit()


@dataclass(frozen=True)
class _Stored:
    id: uuid.UUID
    patient_id: uuid.UUID
    key: str
    size: int
    sha256: str
    syntax: str


async def _read(ctx: ServerContext, item: _Stored) -> bytes:
    """One stored file, its size and SHA-256 checked (:class:`IntegrityError` if not)."""
    try:
        sealed = await ctx.store.get(item.key)
    except BlobMissing as exc:
        raise IntegrityError("the instance's object is missing from storage") from exc
    data = await asyncio.to_thread(open_object, ctx.keys.kek, str(item.id),
                                   str(item.patient_id), sealed)  # fmt: skip
    if len(data) != item.size or hashlib.sha256(data).hexdigest() != item.sha256:
        raise IntegrityError("the instance does not match its recorded size and SHA-256")
    return data


async def _first_read(ctx: ServerContext, audit: AuditRecorder, item: _Stored) -> bytes:
    """:func:`_read`, a failure audited and answered as the patient route answers it."""
    try:
        return await _read(ctx, item)
    except IntegrityError as exc:
        failure = {"view": "wado-retrieve", "integrity": str(exc)[:200]}
        await audit.record(AuditAction.read, radiology.ENTITY, item.id,
                           patient_id=item.patient_id, outcome=AuditOutcome.failure,
                           detail=failure)  # fmt: skip
        await audit.commit()
        raise MediaIntegrityError(
            f"stored media failed its integrity check and was not served: {exc}"
        ) from exc


def _stored(rows: list[RadiologyInstance]) -> list[_Stored]:
    return [_Stored(r.id, r.patient_id, r.storage_key, r.size_bytes, r.sha256,
                    r.transfer_syntax_uid) for r in rows]  # fmt: skip


async def _retrieve(
    request: Request, db: DbDep, principal: Principal, audit: AuditRecorder, study: str,
    series: str | None = None, instance: str | None = None,
) -> Response:  # fmt: skip
    rows, grants = await _resolve(db, audit, principal, study, series, instance)
    items = _stored(rows)
    if not _accepts_dicom(request, {i.syntax for i in items}):
        raise NotAcceptable('served only as multipart/related; type="application/dicom" in '
                            'the transfer syntax stored (no transcoding)')  # fmt: skip
    ctx = _ctx(request)
    first = await _first_read(ctx, audit, items[0])  # a damaged single instance: a 500
    await _audit_reads(audit, rows, grants, "wado-retrieve")
    boundary = uuid.uuid4().hex

    def part(item: _Stored, data: bytes) -> bytes:
        head = (f"--{boundary}\r\nContent-Type: {DICOM_MEDIA_TYPE}; transfer-syntax="
                f"{item.syntax}\r\nContent-Length: {len(data)}\r\n\r\n")  # fmt: skip
        return head.encode("ascii") + data + b"\r\n"

    async def body() -> AsyncIterator[bytes]:
        yield part(items[0], first)
        for item in items[1:]:  # a later damaged one ends the body unclosed (no 500 then)
            yield part(item, await _read(ctx, item))
        yield f"--{boundary}--\r\n".encode("ascii")

    media = f'{DICOM_MULTIPART}; boundary="{boundary}"'
    return StreamingResponse(body(), media_type=media, headers={"Cache-Control": "no-store"})


async def _metadata(
    request: Request, db: DbDep, principal: Principal, audit: AuditRecorder, study: str,
    series: str | None = None, instance: str | None = None,
) -> Response:  # fmt: skip
    rows, grants = await _resolve(db, audit, principal, study, series, instance)
    if not _accepts_json(request):
        raise NotAcceptable("metadata is served as application/dicom+json only")
    ctx = _ctx(request)
    items = _stored(rows)
    out = []
    for item in items:
        data = await _first_read(ctx, audit, item)
        out.append(await asyncio.to_thread(dicom_json, data))
    await _audit_reads(audit, rows, grants, "wado-metadata")
    return JSONResponse(out, media_type=DICOM_JSON, headers={"Cache-Control": "no-store"})


_RETRIEVE: dict[int | str, dict[str, Any]] = {
    200: {"content": {"multipart/related": {"schema": {"type": "string", "format": "binary"}}},
          "description": 'multipart/related; type="application/dicom": the files as stored'},
    **problem_responses(404, 406, 422, 500),
}  # fmt: skip
_METADATA: dict[int | str, dict[str, Any]] = {
    200: {"content": {DICOM_JSON: {"schema": {"type": "array", "items": {"type": "object"}}}},
          "description": "each instance's data set (PS3.18 F.2), bulk data left out"},
    **problem_responses(404, 406, 422, 500),
}  # fmt: skip


@router.get("/studies/{study}", response_class=Response, responses=_RETRIEVE)
async def retrieve_study(
    request: Request, study: StudyUid, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """WADO-RS: the study's stored files (``multipart/related``), byte for byte."""
    return await _retrieve(request, db, principal, audit, study)


@router.get("/studies/{study}/series/{series}", response_class=Response, responses=_RETRIEVE)
async def retrieve_series(
    request: Request, study: StudyUid, series: SeriesUid, db: DbDep, principal: ClinicianDep,
    audit: AuditDep,
) -> Response:  # fmt: skip
    """WADO-RS: the series' stored files (``multipart/related``), byte for byte."""
    return await _retrieve(request, db, principal, audit, study, series)


@router.get("/studies/{study}/series/{series}/instances/{instance}", response_class=Response,
            responses=_RETRIEVE)  # fmt: skip
async def retrieve_instance(
    request: Request, study: StudyUid, series: SeriesUid, instance: InstanceUid, db: DbDep,
    principal: ClinicianDep, audit: AuditDep,
) -> Response:  # fmt: skip
    """WADO-RS: the stored file (``multipart/related``, one part), byte for byte."""
    return await _retrieve(request, db, principal, audit, study, series, instance)


@router.get("/studies/{study}/metadata", response_class=Response, responses=_METADATA)
async def study_metadata(
    request: Request, study: StudyUid, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """WADO-RS: the study's instances' metadata (DICOM JSON)."""
    return await _metadata(request, db, principal, audit, study)


@router.get("/studies/{study}/series/{series}/metadata", response_class=Response,
            responses=_METADATA)  # fmt: skip
async def series_metadata(
    request: Request, study: StudyUid, series: SeriesUid, db: DbDep, principal: ClinicianDep,
    audit: AuditDep,
) -> Response:  # fmt: skip
    """WADO-RS: the series' instances' metadata (DICOM JSON)."""
    return await _metadata(request, db, principal, audit, study, series)


@router.get("/studies/{study}/series/{series}/instances/{instance}/metadata",
            response_class=Response, responses=_METADATA)  # fmt: skip
async def instance_metadata(
    request: Request, study: StudyUid, series: SeriesUid, instance: InstanceUid, db: DbDep,
    principal: ClinicianDep, audit: AuditDep,
) -> Response:  # fmt: skip
    """WADO-RS: the instance's metadata (DICOM JSON, a one-item array)."""
    return await _metadata(request, db, principal, audit, study, series, instance)


#: Frame numbers of ``frames/{frames}``: 1-based, comma-separated, at most 256.
FRAMES_PATTERN = r"^[1-9][0-9]{0,8}(,[1-9][0-9]{0,8}){0,255}$"
Frames = Annotated[str, Path(pattern=FRAMES_PATTERN, max_length=2600,
                             description="1-based frame numbers, comma-separated")]  # fmt: skip
OCTET_STREAM = "application/octet-stream"


def _accepts_frames(request: Request) -> bool:
    """Whether the ``Accept`` takes ``multipart/related; type="application/octet-stream"``
    (uncompressed, Explicit VR Little Endian: no ``transfer-syntax``, ``*`` or that one)."""
    accept = request.headers.get("accept", "").strip()
    if not accept:
        return True
    for media, params in _media_ranges(accept):
        if media in ("*/*", "multipart/*"):
            return True
        if media != "multipart/related":
            continue
        kind = params.get("type", OCTET_STREAM).lower()
        if kind not in (OCTET_STREAM, "application/*", "*/*"):
            continue
        if params.get("transfer-syntax", "*") in ("*", "1.2.840.10008.1.2.1"):
            return True
    return False


@router.get("/studies/{study}/series/{series}/instances/{instance}/frames/{frames}",
            response_class=Response, responses={
                200: {"content": {"multipart/related": {"schema": {"type": "string",
                                                                   "format": "binary"}}},
                      "description": 'multipart/related; type="application/octet-stream": '
                                     "each frame's pixel data, uncompressed"},
                **problem_responses(404, 406, 422, 500)})  # fmt: skip
async def retrieve_frames(
    request: Request, study: StudyUid, series: SeriesUid, instance: InstanceUid,
    frames: Frames, db: DbDep, principal: ClinicianDep, audit: AuditDep,
) -> Response:  # fmt: skip
    """WADO-RS: frames of an instance of native (uncompressed) pixel data, each a part of
    ``multipart/related; type="application/octet-stream"`` in the order asked; an instance
    of compressed pixel data is 406 (the server never transcodes)."""
    rows, grants = await _resolve(db, audit, principal, study, series, instance)
    (item,) = _stored(rows)
    if item.syntax not in FRAME_SYNTAXES or not _accepts_frames(request):
        raise NotAcceptable(f'frames are served as multipart/related; type="{OCTET_STREAM}" '
                            "of native pixel data only")  # fmt: skip
    data = await _first_read(_ctx(request), audit, item)
    numbers = [int(n) for n in frames.split(",")]
    pieces = await asyncio.to_thread(native_frames, data, numbers)
    await _audit_reads(audit, rows, grants, "wado-frames")
    boundary = uuid.uuid4().hex
    body = b"".join(
        f"--{boundary}\r\nContent-Type: {OCTET_STREAM}; transfer-syntax=1.2.840.10008.1.2.1"
        f"\r\nContent-Length: {len(piece)}\r\n\r\n".encode("ascii")
        + piece
        + b"\r\n"
        for piece in pieces
    ) + f"--{boundary}--\r\n".encode("ascii")
    media = f'multipart/related; type="{OCTET_STREAM}"; boundary="{boundary}"'
    return Response(body, media_type=media, headers={"Cache-Control": "no-store"})
