"""Schemathesis hooks of the DICOMweb fuzzing (``tests/file_server/test_dicomweb_fuzz.py``),
loaded by ``st run`` through ``SCHEMATHESIS_HOOKS``: the generated bodies of the DICOM
imports (``application/dicom``) and STOW-RS (``multipart/related``) go on the wire as the
bytes generated, which schemathesis has no serializer for by itself."""

from __future__ import annotations

from typing import Any

import schemathesis
from schemathesis.transport.serialization import serialize_binary


@schemathesis.serializer("application/dicom", "multipart/related")
def as_bytes(context: Any, value: Any) -> bytes:
    return serialize_binary(value)
