"""The machine a benchmark ran on, recorded in every ``results/*.json`` (key ``machine``).

Absolute speeds depend on the CPU (our numba kernels are compiled for the host's vector
units, FFmpeg picks its assembly at run time), so each results file says where it was
measured: CPU model and vector extensions, cores, the load when the run began, and the
versions of Python, numpy, numba (and its LLVM target), OpenCV, PyAV and FFmpeg's libraries.
"""

from __future__ import annotations

import json
import os
import platform
import sys
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from typing import Any

#: Vector extensions worth naming (the ``flags`` line of ``/proc/cpuinfo``).
VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "avx512_vnni")


def _cpuinfo() -> dict[str, str]:
    """The first processor's ``key: value`` lines of ``/proc/cpuinfo`` (empty elsewhere)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return {}
    info: dict[str, str] = {}
    for line in text.split("\n\n")[0].splitlines():
        key, sep, value = line.partition(":")
        if sep:
            info[key.strip()] = value.strip()
    return info


def _version(dist: str) -> str | None:
    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


def _ffmpeg() -> dict[str, str]:
    """FFmpeg's library versions as PyAV loaded them (``libavcodec: 61.3.100``, ...)."""
    try:
        import av
    except ImportError:
        return {}
    return {name: ".".join(map(str, v)) for name, v in sorted(av.library_versions.items())}


def _llvm_target() -> str | None:
    """The CPU name numba's LLVM compiles for (``znver3``, ``sapphirerapids``, ...)."""
    try:
        import llvmlite.binding as llvm  # type: ignore[import-untyped]

        return str(llvm.get_host_cpu_name())
    except (ImportError, RuntimeError):
        return None


def machine() -> dict[str, Any]:
    """The ``machine`` block of a results file.

    Returns
    -------
    dict
        ``date`` (UTC, ISO 8601, when this was called), ``cpu_model``, ``cpu_id`` (vendor,
        family, model, stepping), ``cpu_flags`` (each of
        :data:`VECTOR_FLAGS`: present or not), ``avx2`` and ``avx512`` (bools), ``cores``
        (logical CPUs this process may use) and ``cores_total``, ``loadavg_1m`` (runnable
        processes, at the call), ``memory_gib``, ``os``, ``python``, and ``versions`` of
        numpy, numba, llvmlite, OpenCV, PyAV and FFmpeg's libraries; ``llvm_cpu`` is the
        target numba compiles for.
    """
    info = _cpuinfo()
    flags = set(info.get("flags", "").split())
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 0
    try:
        load: float | None = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        memory: float | None = round(pages / 2**30, 1)
    except (ValueError, OSError, AttributeError):
        memory = None
    try:
        import cv2

        opencv: str | None = str(cv2.__version__)
    except ImportError:
        opencv = None
    return {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "cpu_model": info.get("model name") or platform.processor() or platform.machine(),
        "cpu_id": " ".join(
            f"{k} {info[k]}" for k in ("vendor_id", "cpu family", "model", "stepping") if k in info
        ),
        "cpu_flags": {f: f in flags for f in VECTOR_FLAGS},
        "avx2": "avx2" in flags,
        "avx512": "avx512f" in flags,
        "cores": cores,
        "cores_total": os.cpu_count(),
        "loadavg_1m": load,
        "memory_gib": memory,
        "os": platform.platform(),
        "python": sys.version.split()[0],
        "llvm_cpu": _llvm_target(),
        "versions": {
            "numpy": _version("numpy"),
            "numba": _version("numba"),
            "llvmlite": _version("llvmlite"),
            "opencv": opencv,
            "pyav": _version("av"),
            "ffmpeg": _ffmpeg(),
        },
    }


def stamp(path: Path, block: dict[str, Any]) -> None:
    """Put ``block`` under ``machine`` in the results file at ``path``, in place.

    The key goes first (the file's other keys keep their order) and the file keeps its
    indentation; a file whose top level is not an object is left alone.

    Parameters
    ----------
    path : Path
        A results file a benchmark has just written.
    block : dict
        :func:`machine`, taken when the run began.
    """
    text = path.read_text()
    data = json.loads(text)
    if not isinstance(data, dict):
        return
    second = text.split("\n", 2)[1] if text.count("\n") > 1 else ""
    indent = (len(second) - len(second.lstrip(" "))) or None
    data.pop("machine", None)
    path.write_text(json.dumps({"machine": block, **data}, indent=indent) + "\n")


def describe(block: dict[str, Any] | None) -> str:
    """One line for a README: ``Intel Xeon ... (AVX2, AVX-512), 2 cores, Python 3.11.7, ...``.

    Parameters
    ----------
    block : dict or None
        A results file's ``machine`` block; None for a file written before it existed.
    """
    if not block:
        return "machine not recorded (run before results files carried it)"
    ext = ", ".join(n for n, on in (("AVX2", block["avx2"]), ("AVX-512", block["avx512"])) if on)
    v = block["versions"]
    codec = v.get("ffmpeg", {}).get("libavcodec")
    parts = [
        f"{block['cpu_model']} ({ext or 'no AVX2'})",
        f"{block['cores']} cores",
        f"load {block['loadavg_1m']}" if block.get("loadavg_1m") is not None else None,
        f"Python {block['python']}",
        f"numpy {v['numpy']}",
        f"numba {v['numba']}" + (f" ({block['llvm_cpu']})" if block.get("llvm_cpu") else ""),
        f"OpenCV {v['opencv']}" if v.get("opencv") else None,
        f"PyAV {v['pyav']} / libavcodec {codec}" if v.get("pyav") else None,
        f"run {block['date']}",
    ]
    return ", ".join(p for p in parts if p)


if __name__ == "__main__":
    print(json.dumps(machine(), indent=2))
