"""schemathesis against the file server's radiology and DICOMweb routes (the patient routes,
STOW-RS, QIDO-RS, WADO-RS), served by uvicorn on loopback, signed in as the patient's
physician with files stored (half the valid path UIDs replaced by a stored file's,
:mod:`tests.file_server.dicomweb_fuzz_hooks`): no 5xx, and only what each route's schema
says, to generated and malformed requests alike. (The e2e fuzzing of the visit routes needs
a whole hospital; this one needs the file server alone.)"""

from __future__ import annotations

import asyncio
import io
import os
import re
import shutil
import sys
from pathlib import Path

import pytest
import uvicorn
from pydicom import dcmread
from pydicom.uid import generate_uid

from tests.file_server.dicomweb_fuzz_hooks import STORED_UIDS_ENV
from tests.file_server.live_server import listening_socket
from tests.file_server.test_dicomweb import Web, _stow, web
from tests.file_server.test_radiology_api import make_dicom

__all__ = ["web"]

FUZZ_EXAMPLES = int(os.environ.get("TELEMED_FUZZ_EXAMPLES", "12"))
FUZZ_HOOKS = Path(__file__).with_name("dicomweb_fuzz_hooks.py")
ROUTES = r"^/(studies.*|patients/\{patient_id\}/radiology.*)$"
#: The operations ROUTES selects: 3 patient routes, STOW-RS, 4 QIDO-RS, 7 WADO-RS.
OPERATIONS = 15


@pytest.mark.parametrize("backend", ["sqlite"])
async def test_schema_fuzzing_of_the_dicomweb_routes(web: Web, tmp_path: Path) -> None:
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    assert st, "schemathesis (the [dev] extra) is required"
    w = web
    study = generate_uid()
    first = make_dicom(study=study)
    await _stow(w, "doc1", first, make_dicom(study=study, InstanceNumber=2))
    ds = dcmread(io.BytesIO(first))
    stored = f"{ds.StudyInstanceUID} {ds.SeriesInstanceUID} {ds.SOPInstanceUID}"
    sock = listening_socket()
    port = int(sock.getsockname()[1])
    server = uvicorn.Server(uvicorn.Config(w.app, host="127.0.0.1", port=port,
                                           lifespan="off", log_level="warning"))  # fmt: skip
    task = asyncio.create_task(server.serve(sockets=[sock]))
    for _ in range(500):
        if server.started or task.done():
            break
        await asyncio.sleep(0.01)
    assert server.started, "uvicorn did not start"
    try:
        proc = await asyncio.create_subprocess_exec(
            st, "run", f"http://127.0.0.1:{port}/openapi.json",
            "-H", f"Authorization: {w.h('doc1')['Authorization']}",
            "--include-path-regex", ROUTES,
            "--checks", "all", "--exclude-checks", "positive_data_acceptance",
            "--max-examples", str(FUZZ_EXAMPLES), "--workers", "1", "--seed", "20261224",
            "--no-color", "--generation-database", "none",
            stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT, cwd=tmp_path,
            env={**os.environ, "SCHEMATHESIS_HOOKS": str(FUZZ_HOOKS), STORED_UIDS_ENV: stored},
        )  # fmt: skip
        out, _ = await asyncio.wait_for(proc.communicate(), 600)
    finally:
        server.should_exit = True
        await asyncio.wait_for(task, 20)
        sock.close()
    (tmp_path / "st.log").write_bytes(out)
    summary = out.decode(errors="replace")[-4000:]
    print(f"schemathesis (radiology and DICOMweb): {summary}")  # shown with pytest -s
    assert proc.returncode == 0, summary
    assert " passed" in summary and "failures" not in summary.split("Test cases:")[-1]
    selected = re.search(r"Selected: (\d+)/", summary)
    assert selected is not None and int(selected.group(1)) == OPERATIONS, summary
