"""Schemathesis hooks of the DICOMweb fuzzing (``tests/file_server/test_dicomweb_fuzz.py``),
loaded by ``st run`` through ``SCHEMATHESIS_HOOKS``.

- The generated bodies of the DICOM imports (``application/dicom``) and STOW-RS
  (``multipart/related``) go on the wire as the bytes generated (schemathesis has no
  serializer for them by itself).
- Half the requests whose path UIDs are all valid name the stored study, series and instance
  (:data:`STORED_UIDS_ENV`: three UIDs) instead, so that WADO-RS and QIDO-RS are fuzzed
  past their 404 (or empty) answers too; which half is fixed by the generated values.
"""

from __future__ import annotations

import os
import re
import zlib
from typing import Any

import schemathesis
from schemathesis.transport.serialization import serialize_binary

#: "STUDY SERIES INSTANCE" of a stored file.
STORED_UIDS_ENV = "TELEMED_FUZZ_STORED_UIDS"
_UID = re.compile(r"^(0|[1-9][0-9]*)(\.(0|[1-9][0-9]*))*$")
_NAMES = ("study", "series", "instance")


@schemathesis.serializer("application/dicom", "multipart/related")
def as_bytes(context: Any, value: Any) -> bytes:
    return serialize_binary(value)


@schemathesis.hook
def before_call(context: Any, case: Any, kwargs: dict[str, Any]) -> None:
    stored = os.environ.get(STORED_UIDS_ENV, "").split()
    params = case.path_parameters
    if len(stored) != 3 or not params or not any(n in params for n in _NAMES):
        return
    named = {n: params[n] for n in _NAMES if n in params}
    if not all(isinstance(v, str) and len(v) <= 64 and _UID.match(v) for v in named.values()):
        return  # an invalid UID is the case's point: sent as generated
    if zlib.crc32(repr(sorted(named.items())).encode()) % 2:
        return
    for name, uid in zip(_NAMES, stored, strict=True):
        if name in params:
            params[name] = uid
