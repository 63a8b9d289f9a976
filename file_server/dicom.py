"""DICOM on the file server: checking an imported Part-10 file, writing a visit's stills.

Import (:func:`parse_instance`)
    A patient's radiology file is taken only if it is a whole, readable DICOM Part-10 file:
    the 128-byte preamble and ``DICM``, a File Meta group with its transfer syntax and the
    SOP class and instance it stores (the same instance as the data set's), every element
    read back to its declared length (pydicom reads a truncated file silently, so the lengths
    are checked here), every value decoded, the study, series and SOP instance UIDs valid,
    a ``PatientID``, and native pixel data as long as its rows, columns, samples, bits and
    frames say. Anything else is refused (:class:`NotDicom`, :class:`DicomInvalid`) with a
    detail that names the rule, never a value from the file (it may be PHI). The caller
    compares the ``PatientID`` with the patient's MRN (:class:`WrongPatient`).

Export (:func:`vl_photographic`)
    One decoded frame of a visit's camera as a VL Photographic Image object (SOP class
    1.2.840.10008.5.1.4.1.1.77.1.4), explicit VR little endian, RGB 8-bit: the patient
    (name, MRN, birth date, sex) from the records, the study from the visit (its UIDs derived
    from the visit's id, so exporting again gives the same ones), a series per camera,
    acquisition and content times from the frame's capture time. The frame is the composite
    decoder's picture (lossless inside the exact ROI, lossy elsewhere): marked lossy
    (``LossyImageCompression`` ``01``) unless the whole picture is exact.

Video (:func:`video_header`, :func:`video_fragment`, :data:`VIDEO_TRAILER`)
    A camera stream as a Video Photographic Image (1.2.840.10008.5.1.4.1.1.77.1.4.1) in the
    MPEG-4 AVC/H.264 High Profile / Level 4.1 transfer syntax: the same records, an Annex B
    stream in encapsulated pixel data of undefined length, written front to back.
"""

from __future__ import annotations

import io
import uuid
import warnings
from dataclasses import dataclass
from datetime import UTC, date, datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydicom import dcmread
from pydicom.dataelem import DataElement, RawDataElement
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.errors import InvalidDicomError
from pydicom.sequence import Sequence
from pydicom.uid import UID, ExplicitVRLittleEndian

from shared.errors import RecordError

__all__ = [
    "DICOM_MEDIA_TYPE",
    "VL_PHOTOGRAPHIC",
    "DicomInvalid",
    "NotDicom",
    "ParsedInstance",
    "StillSource",
    "WrongPatient",
    "dicom_json",
    "native_frames",
    "parse_instance",
    "uid_from",
    "vl_photographic",
]

#: The media type of a DICOM Part-10 file (RFC 3240; DICOMweb's ``application/dicom``).
DICOM_MEDIA_TYPE = "application/dicom"
#: VL Photographic Image Storage.
VL_PHOTOGRAPHIC = "1.2.840.10008.5.1.4.1.1.77.1.4"
#: The implementation class UID written into exported files' meta (a 2.25 UUID UID).
IMPLEMENTATION_UID = "2.25.196837261707409566380364632395624301513"
IMPLEMENTATION_VERSION = "TELEMED_FS_1"
#: Transfer syntaxes whose pixel data are native (not encapsulated): length is checkable.
_NATIVE = frozenset(
    {"1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.2", "1.2.840.10008.1.2.1.99"}
)
_UNDEFINED = 0xFFFFFFFF


class NotDicom(RecordError):
    """The body is not a DICOM Part-10 file (no preamble and ``DICM`` prefix)."""

    status = 415
    title = "Not a DICOM file"
    slug = "not-dicom"


class DicomInvalid(RecordError):
    """A DICOM file that is truncated, malformed or lacks what storing it needs."""

    status = 422
    title = "Invalid DICOM file"
    slug = "dicom-invalid"


class WrongPatient(RecordError):
    """The file's ``PatientID`` is not this patient's MRN."""

    status = 422
    title = "DICOM file of another patient"
    slug = "wrong-patient"


@dataclass(frozen=True)
class ParsedInstance:
    """What the index keeps of an imported file (every UID checked valid).

    Attributes
    ----------
    patient_id : str
        ``PatientID`` (0010,0020), the MRN it was issued under.
    study_uid, series_uid, sop_uid, sop_class_uid, transfer_syntax_uid : str
        The instance's identifiers.
    modality, study_date, study_description : str or None
        For listings (``StudyDate`` as ``YYYYMMDD``).
    series_number, instance_number : int or None
        For ordering.
    """

    patient_id: str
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


def _check_lengths(ds: Dataset, where: str) -> None:
    """Refuse an element read short of its declared length (a truncated file)."""
    for tag in list(ds.keys()):
        raw = ds.get_item(tag)
        if isinstance(raw, RawDataElement):
            length, value = raw.length, raw.value
            if length != _UNDEFINED and value is not None and len(value) != length:
                raise DicomInvalid(f"the file is truncated: an element of the {where} ends "
                                   f"{length - len(value)} bytes short")  # fmt: skip


def _walk(ds: Dataset, depth: int = 0) -> None:
    """Decode every value (pydicom converts lazily), items of sequences included."""
    if depth > 32:
        raise DicomInvalid("sequences nested deeper than 32 levels")
    for elem in ds:
        value = elem.value
        if isinstance(value, Sequence):
            for item in value:
                _walk(item, depth + 1)


def _text(ds: Dataset, keyword: str, most: int) -> str | None:
    value = ds.get(keyword)
    if value is None or value == "":
        return None
    text = str(value).strip()
    if not text:
        return None
    if len(text) > most:
        raise DicomInvalid(f"{keyword} is longer than {most} characters")
    return text


def _int(ds: Dataset, keyword: str) -> int | None:
    value = ds.get(keyword)
    if value is None or value == "":
        return None
    try:
        number = int(value)
    except (TypeError, ValueError):
        raise DicomInvalid(f"{keyword} is not an integer") from None
    if not -(2**31) <= number < 2**31:
        raise DicomInvalid(f"{keyword} is out of range")
    return number


def _uid(ds: Dataset, keyword: str) -> str:
    value = ds.get(keyword)
    if value is None or value == "":
        raise DicomInvalid(f"the file has no {keyword}")
    uid = UID(str(value))
    if not uid.is_valid:
        raise DicomInvalid(f"{keyword} is not a valid UID")
    return str(uid)


def _check_pixels(ds: Dataset, syntax: str) -> None:
    """Native pixel data must hold every frame its attributes describe."""
    if "PixelData" not in ds or syntax not in _NATIVE:
        return
    rows, cols = _int(ds, "Rows"), _int(ds, "Columns")
    bits, samples = _int(ds, "BitsAllocated"), _int(ds, "SamplesPerPixel")
    if rows is None or cols is None or bits is None or samples is None:
        raise DicomInvalid("pixel data without Rows, Columns, BitsAllocated or SamplesPerPixel")
    frames = _int(ds, "NumberOfFrames") or 1
    if min(rows, cols, bits, samples, frames) < 1 or bits > 64:
        raise DicomInvalid("the image's size attributes are out of range")
    need = (rows * cols * samples * frames * bits + 7) // 8
    have = len(ds.PixelData)
    if have < need:
        raise DicomInvalid(f"the pixel data hold {have} bytes where the image needs {need}")


def _parse(data: bytes) -> ParsedInstance:
    if len(data) < 132 or data[128:132] != b"DICM":
        raise NotDicom("not a DICOM Part-10 file: no 128-byte preamble and 'DICM' prefix")
    try:
        ds = dcmread(io.BytesIO(data))
    except InvalidDicomError as exc:
        raise NotDicom(f"not a DICOM Part-10 file: {exc}") from None
    meta = ds.file_meta
    _check_lengths(meta, "file meta information")
    _check_lengths(ds, "data set")
    _walk(meta)
    _walk(ds)
    syntax = _uid(meta, "TransferSyntaxUID")
    stored_class = _uid(meta, "MediaStorageSOPClassUID")
    stored_instance = _uid(meta, "MediaStorageSOPInstanceUID")
    sop_class, sop = _uid(ds, "SOPClassUID"), _uid(ds, "SOPInstanceUID")
    if (stored_class, stored_instance) != (sop_class, sop):
        raise DicomInvalid("the file meta names another SOP class or instance than the data set")
    patient = _text(ds, "PatientID", 64)
    if patient is None:
        raise DicomInvalid("the file has no PatientID")
    _check_pixels(ds, syntax)
    study_date = _text(ds, "StudyDate", 8)
    if study_date is not None and not (len(study_date) == 8 and study_date.isdigit()):
        raise DicomInvalid("StudyDate is not YYYYMMDD")
    return ParsedInstance(
        patient_id=patient,
        study_uid=_uid(ds, "StudyInstanceUID"),
        series_uid=_uid(ds, "SeriesInstanceUID"),
        sop_uid=sop,
        sop_class_uid=sop_class,
        transfer_syntax_uid=syntax,
        modality=_text(ds, "Modality", 16),
        study_date=study_date,
        study_description=_text(ds, "StudyDescription", 64),
        series_number=_int(ds, "SeriesNumber"),
        instance_number=_int(ds, "InstanceNumber"),
    )


def parse_instance(data: bytes) -> ParsedInstance:
    """Check an uploaded DICOM Part-10 file and read its identifiers.

    Parameters
    ----------
    data : bytes
        The whole file as uploaded.

    Returns
    -------
    ParsedInstance
        The identifiers the index keeps.

    Raises
    ------
    NotDicom
        No preamble and ``DICM`` prefix, or pydicom does not take it for DICOM.
    DicomInvalid
        Truncated, malformed, or missing what storing it needs (see the module docstring).
    """
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return _parse(data)
    except (NotDicom, DicomInvalid):
        raise
    except RecursionError:
        raise DicomInvalid("the file's structure nests too deeply") from None
    except Exception as exc:  # pydicom's errors on malformed input are of many kinds
        raise DicomInvalid(f"the file is not readable DICOM ({type(exc).__name__})") from None


#: Binary values longer than this (bytes, base64) are bulk data: left out of metadata.
BULK_THRESHOLD = 1024
_BULK = "urn:telemed:bulk-data-left-out"
#: (Float, Double Float) Pixel Data.
_PIXEL_TAGS = ("7FE00008", "7FE00009", "7FE00010")


def _drop_bulk(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _drop_bulk(v) for k, v in value.items()
                if not (isinstance(v, dict) and v.get("BulkDataURI") == _BULK)}  # fmt: skip
    if isinstance(value, list):
        return [_drop_bulk(v) for v in value]
    return value


def dicom_json(data: bytes) -> dict[str, Any]:
    """A stored file's data set in the DICOM JSON model (PS3.18 F.2), for WADO-RS metadata.

    The file meta group is not part of it (as PS3.18 has it); binary values longer than
    :data:`BULK_THRESHOLD` once base64-coded and the pixel data are bulk data, left out
    (no bulk data is served); shorter ones are ``InlineBinary``. An element pydicom cannot
    convert is left out.

    Parameters
    ----------
    data : bytes
        A Part-10 file that :func:`parse_instance` accepted.

    Returns
    -------
    dict
        Tags as 8 upper-case hex digits, each ``{"vr": ..., "Value": [...]}``.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = dcmread(io.BytesIO(data))
        out = ds.to_json_dict(bulk_data_threshold=BULK_THRESHOLD,
                              bulk_data_element_handler=lambda _elem: _BULK,
                              suppress_invalid_tags=True)  # fmt: skip
    kept: dict[str, Any] = _drop_bulk(out)
    for tag in _PIXEL_TAGS:  # pixel data are bulk data whatever their length
        kept.pop(tag, None)
    return kept


#: Native little-endian transfer syntaxes: their pixel data are the frames' bytes as
#: ``application/octet-stream`` in Explicit VR Little Endian (WADO-RS frames, PS3.18 8.7.3.3).
FRAME_SYNTAXES = frozenset({"1.2.840.10008.1.2", "1.2.840.10008.1.2.1", "1.2.840.10008.1.2.1.99"})


class NoSuchFrame(RecordError):
    """A frame number beyond the instance's frames."""

    status = 404
    title = "No such frame"
    slug = "not-found"


def native_frames(data: bytes, numbers: list[int]) -> list[bytes]:
    """Frames of a stored file's native pixel data, for WADO-RS ``frames/{numbers}``.

    Parameters
    ----------
    data : bytes
        A Part-10 file that :func:`parse_instance` accepted, of a syntax in
        :data:`FRAME_SYNTAXES`.
    numbers : list of int
        1-based frame numbers, in the order asked.

    Returns
    -------
    list of bytes
        Each frame's bytes (rows x columns x samples x bits allocated, rounded up to a byte).

    Raises
    ------
    NoSuchFrame
        The file has no pixel data, or a number is past its last frame.
    """
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds = dcmread(io.BytesIO(data))
        if "PixelData" not in ds:
            raise NoSuchFrame("the instance has no pixel data")
        rows, cols = int(ds.Rows), int(ds.Columns)
        samples, bits = int(ds.SamplesPerPixel), int(ds.BitsAllocated)
        count = int(ds.get("NumberOfFrames") or 1)
        pixels = bytes(ds.PixelData)
    size = rows * cols * samples * bits
    frames = []
    for n in numbers:
        if not 1 <= n <= count:
            raise NoSuchFrame(f"frame {n} is past the instance's {count} frames")
        if size % 8 == 0:
            frames.append(pixels[(n - 1) * size // 8 : n * size // 8])
        else:  # 1-bit frames need not start on a byte
            bits_of = np.unpackbits(np.frombuffer(pixels, np.uint8), bitorder="little")
            part = bits_of[(n - 1) * size : n * size]
            frames.append(np.packbits(part, bitorder="little").tobytes())
    return frames


# --- export ------------------------------------------------------------------------------


def uid_from(*parts: object) -> str:
    """A UID of the 2.25 arc from a name-based UUID of ``parts`` (stable across exports)."""
    name = "/".join(str(p) for p in parts)
    return f"2.25.{uuid.uuid5(uuid.NAMESPACE_URL, 'urn:telemed:dicom:' + name).int}"


@dataclass(frozen=True)
class StillSource:
    """Everything a VL Photographic object of one frame carries.

    Attributes
    ----------
    rgb : ndarray
        ``(rows, cols, 3)`` uint8, the decoded picture in RGB.
    exact_everywhere : bool
        Whether every sample was coded exactly (else the object is marked lossy).
    compression_ratio : float
        Raw picture bytes over the access unit's bytes (for the lossy marking).
    patient_name : str
        ``Family^Given``.
    mrn : str
        The patient's MRN (``PatientID``).
    birth_date : date or None
        The patient's birth date.
    sex : str
        ``M``, ``F``, ``O`` or ``""`` (unknown).
    visit_id : uuid.UUID
        The visit (the study; its UIDs derive from it).
    visit_start : datetime
        The visit's start (study date and time), UTC.
    practitioner : str
        The visit's physician (``ReferringPhysicianName``, ``Family^Given`` or ``""``).
    stream : str
        ``camera-N`` (the series).
    index : int
        The frame's manifest index (the instance).
    captured_at : datetime
        When the frame was captured (acquisition and content time), UTC.
    """

    rgb: NDArray[np.uint8]
    exact_everywhere: bool
    compression_ratio: float
    patient_name: str
    mrn: str
    birth_date: date | None
    sex: str
    visit_id: uuid.UUID
    visit_start: datetime
    practitioner: str
    stream: str
    index: int
    captured_at: datetime


def _da(moment: datetime | date) -> str:
    return moment.strftime("%Y%m%d")


def _tm(moment: datetime) -> str:
    return moment.strftime("%H%M%S.%f")


def _utc(moment: datetime) -> datetime:
    return (moment if moment.tzinfo else moment.replace(tzinfo=UTC)).astimezone(UTC)


def vl_photographic(src: StillSource) -> bytes:
    """One frame as a VL Photographic Image DICOM Part-10 file.

    Parameters
    ----------
    src : StillSource
        The picture and the records it is filed under.

    Returns
    -------
    bytes
        The file (explicit VR little endian, RGB, 8 bits, planar configuration 0).
    """
    rows, cols = src.rgb.shape[:2]
    study_uid = uid_from("study", src.visit_id)
    series_uid = uid_from("series", src.visit_id, src.stream)
    sop_uid = uid_from("instance", src.visit_id, src.stream, src.index)
    start, captured = _utc(src.visit_start), _utc(src.captured_at)
    camera = int(src.stream.rsplit("-", 1)[1])

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(VL_PHOTOGRAPHIC)
    meta.MediaStorageSOPInstanceUID = UID(sop_uid)
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    meta.ImplementationClassUID = UID(IMPLEMENTATION_UID)
    meta.ImplementationVersionName = IMPLEMENTATION_VERSION

    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 192"
    ds.ImageType = ["DERIVED", "PRIMARY"]
    ds.SOPClassUID = VL_PHOTOGRAPHIC
    ds.SOPInstanceUID = sop_uid
    ds.InstanceCreationDate = _da(datetime.now(UTC))
    ds.InstanceCreationTime = _tm(datetime.now(UTC))
    ds.TimezoneOffsetFromUTC = "+0000"
    ds.StudyDate = _da(start)
    ds.StudyTime = _tm(start)
    ds.SeriesDate = _da(start)
    ds.SeriesTime = _tm(start)
    ds.ContentDate = _da(captured)
    ds.ContentTime = _tm(captured)
    ds.AcquisitionDateTime = captured.strftime("%Y%m%d%H%M%S.%f") + "+0000"
    ds.AccessionNumber = ""
    ds.Modality = "XC"
    ds.Manufacturer = "telemed"
    ds.ReferringPhysicianName = src.practitioner
    ds.StudyDescription = "Telemedicine visit"
    ds.SeriesDescription = f"Camera {camera} still"
    ds.ManufacturerModelName = "telemed robot"
    ds.PatientName = src.patient_name
    ds.PatientID = src.mrn
    ds.PatientBirthDate = _da(src.birth_date) if src.birth_date else ""
    ds.PatientSex = src.sex
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.StudyID = str(src.visit_id.int % 10**16)
    ds.SeriesNumber = camera
    ds.Laterality = ""  # type 2C: the wound's side is not recorded
    ds.InstanceNumber = src.index + 1
    ds.PatientOrientation = ""
    ds.AcquisitionContextSequence = Sequence([])
    ds.SamplesPerPixel = 3
    ds.PhotometricInterpretation = "RGB"
    ds.PlanarConfiguration = 0
    ds.Rows = rows
    ds.Columns = cols
    ds.BitsAllocated = 8
    ds.BitsStored = 8
    ds.HighBit = 7
    ds.PixelRepresentation = 0
    if src.exact_everywhere:
        ds.LossyImageCompression = "00"
    else:
        ds.LossyImageCompression = "01"
        ds.LossyImageCompressionRatio = f"{min(src.compression_ratio, 9.9e9):.4g}"
        ds.LossyImageCompressionMethod = "ISO_14496_10"
    pixels = np.ascontiguousarray(src.rgb, dtype=np.uint8).tobytes()
    ds.add(DataElement(0x7FE00010, "OB", pixels + (b"\0" if len(pixels) % 2 else b"")))
    out = io.BytesIO()
    ds.save_as(out, enforce_file_format=True)
    return out.getvalue()


# --- video -------------------------------------------------------------------------------

#: Video Photographic Image Storage.
VIDEO_PHOTOGRAPHIC = "1.2.840.10008.5.1.4.1.1.77.1.4.1"
#: MPEG-4 AVC/H.264 High Profile / Level 4.1.
MPEG4_HP41 = "1.2.840.10008.1.2.4.102"
_ITEM = b"\xfe\xff\x00\xe0"
_SEQUENCE_END = b"\xfe\xff\xdd\xe0\x00\x00\x00\x00"
#: ``(7FE0,0010) OB`` of undefined length, then an empty Basic Offset Table item.
_PIXEL_HEAD = b"\xe0\x7f\x10\x00OB\x00\x00\xff\xff\xff\xff" + _ITEM + b"\x00\x00\x00\x00"


@dataclass(frozen=True)
class VideoSource:
    """What a Video Photographic object of a camera stream carries beside its H.264.

    Attributes
    ----------
    still : StillSource
        The patient, visit and stream (its ``rgb`` only gives the size; ``index`` is the
        first frame's; ``captured_at`` its capture time).
    frames : int
        How many frames the H.264 stream holds.
    frame_time_ms : float
        Milliseconds between frames.
    """

    still: StillSource
    frames: int
    frame_time_ms: float


def video_header(src: VideoSource) -> bytes:
    """The start of a Video Photographic Image file, up to its first pixel data fragment.

    The H.264 Annex B stream follows as fragments (:func:`video_fragment`) and the file ends
    with :data:`VIDEO_TRAILER`, so the file is written front to back (encapsulated pixel
    data of undefined length, PS3.5 A.4).

    Parameters
    ----------
    src : VideoSource
        The records and the stream's shape.

    Returns
    -------
    bytes
        The preamble, file meta, data set and the pixel data's opening.
    """
    still = src.still
    data = vl_photographic(StillSource(
        rgb=np.zeros((1, 1, 3), np.uint8), exact_everywhere=False, compression_ratio=1.0,
        patient_name=still.patient_name, mrn=still.mrn, birth_date=still.birth_date,
        sex=still.sex, visit_id=still.visit_id, visit_start=still.visit_start,
        practitioner=still.practitioner, stream=still.stream, index=still.index,
        captured_at=still.captured_at,
    ))  # fmt: skip
    ds = dcmread(io.BytesIO(data))
    del ds.PixelData
    rows, cols = still.rgb.shape[:2]
    sop_uid = uid_from("video", still.visit_id, still.stream, still.index, src.frames)
    ds.SOPClassUID = VIDEO_PHOTOGRAPHIC
    ds.SOPInstanceUID = sop_uid
    ds.file_meta.MediaStorageSOPClassUID = UID(VIDEO_PHOTOGRAPHIC)
    ds.file_meta.MediaStorageSOPInstanceUID = UID(sop_uid)
    ds.file_meta.TransferSyntaxUID = UID(MPEG4_HP41)
    ds.ImageType = ["DERIVED", "PRIMARY"]
    ds.SeriesDescription = f"{ds.SeriesDescription.removesuffix(' still')} video"
    ds.InstanceNumber = 1
    ds.Rows, ds.Columns = rows, cols
    ds.PhotometricInterpretation = "YBR_PARTIAL_420"
    ds.NumberOfFrames = src.frames
    ds.FrameIncrementPointer = 0x00181063
    ds.FrameTime = f"{src.frame_time_ms:.6g}"
    ds.CineRate = max(1, round(1000 / src.frame_time_ms))
    ds.RecommendedDisplayFrameRate = ds.CineRate
    ds.StartTrim = 1
    ds.StopTrim = src.frames
    ds.LossyImageCompression = "01"
    ds.LossyImageCompressionRatio = f"{min(still.compression_ratio, 9.9e9):.4g}"
    ds.LossyImageCompressionMethod = "ISO_14496_10"
    region = Dataset()  # type 1C for video; the wound's site is not recorded: the skin
    region.CodeValue, region.CodingSchemeDesignator = "39937001", "SCT"
    region.CodeMeaning = "Skin structure"
    ds.AnatomicRegionSequence = Sequence([region])
    out = io.BytesIO()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ds.save_as(out, enforce_file_format=True)
    return out.getvalue() + _PIXEL_HEAD


def video_fragment(chunk: bytes) -> bytes:
    """One pixel data fragment holding ``chunk`` of the H.264 stream (padded to even
    length with a zero byte, which Annex B allows after a NAL unit)."""
    if len(chunk) % 2:
        chunk += b"\0"
    return _ITEM + len(chunk).to_bytes(4, "little") + chunk


#: The end of a Video Photographic file (the pixel data's sequence delimiter).
VIDEO_TRAILER = _SEQUENCE_END
