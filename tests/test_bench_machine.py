"""Every benchmark results file records the machine it ran on (``benchmarks/machine.py``)."""

from __future__ import annotations

import inspect
import json
import os
import re
from datetime import datetime
from pathlib import Path
from typing import Annotated

import typer
from typer.testing import CliRunner

from benchmarks import cli
from benchmarks.machine import VECTOR_FLAGS, describe, machine, stamp


def test_the_record_has_its_fields() -> None:
    m = machine()
    assert datetime.fromisoformat(m["date"]).tzinfo is not None
    assert isinstance(m["cpu_model"], str) and m["cpu_model"]
    assert set(m["cpu_flags"]) == set(VECTOR_FLAGS)
    assert all(isinstance(v, bool) for v in m["cpu_flags"].values())
    assert m["avx2"] is m["cpu_flags"]["avx2"] and m["avx512"] is m["cpu_flags"]["avx512f"]
    assert isinstance(m["cores"], int) and 1 <= m["cores"] <= m["cores_total"]
    assert re.fullmatch(r"3\.\d+\.\d+", m["python"])
    v = m["versions"]
    for name in ("numpy", "numba", "llvmlite", "opencv", "pyav"):
        assert re.match(r"\d+\.\d+", v[name]), (name, v[name])
    assert re.fullmatch(r"\d+\.\d+\.\d+", v["ffmpeg"]["libavcodec"])
    assert m["llvm_cpu"]  # the target numba's kernels are compiled for
    json.dumps(m)  # it goes into a JSON file as it is
    line = describe(m)
    assert m["cpu_model"] in line and f"numba {v['numba']}" in line
    assert describe(None).startswith("machine not recorded")


def test_stamp_puts_the_block_first_and_keeps_the_file(tmp_path: Path) -> None:
    path = tmp_path / "r.json"
    path.write_text(json.dumps({"benchmark": "x", "machine": "old", "rows": [1, 2]}, indent=1))
    block = machine()
    stamp(path, block)
    data = json.loads(path.read_text())
    assert list(data) == ["machine", "benchmark", "rows"]
    assert data["machine"] == block and data["rows"] == [1, 2]
    assert path.read_text().splitlines()[1].startswith(' "machine"')  # indent 1 kept


def test_every_bench_command_writes_the_machine(tmp_path: Path) -> None:
    # each command of `telemed bench` takes `out`, the file the machine goes into
    for command in cli.app.registered_commands:
        assert command.callback is not None
        assert "out" in inspect.signature(command.callback).parameters, command.name

    # a command registered the way the benchmarks are: its file gains the block
    app = cli._BenchTyper()

    @app.command("fake")
    def fake(
        fail: Annotated[bool, typer.Option()] = False,
        skip: Annotated[bool, typer.Option()] = False,
        out: Annotated[Path, typer.Option()] = tmp_path / "fake.json",
    ) -> None:
        if fail:
            raise RuntimeError("the benchmark failed")
        if skip:
            return
        out.write_text(json.dumps({"benchmark": "fake", "figure": 1.5}, indent=2) + "\n")

    @app.command("other")
    def other() -> None:  # a second command, so typer keeps the names
        pass

    runner = CliRunner()
    out = tmp_path / "fake.json"
    assert runner.invoke(app, ["fake", "--out", str(out)]).exit_code == 0
    data = json.loads(out.read_text())
    assert data["benchmark"] == "fake" and data["figure"] == 1.5
    assert set(data["machine"]) == set(machine())
    assert data["machine"]["cpu_model"] == machine()["cpu_model"]

    # a failed run, or one that writes nothing, leaves an earlier file as it was
    old = tmp_path / "old.json"
    old.write_text('{"benchmark": "fake"}\n')
    os.utime(old, (old.stat().st_atime - 100, old.stat().st_mtime - 100))
    assert runner.invoke(app, ["fake", "--fail", "--out", str(old)]).exit_code != 0
    assert runner.invoke(app, ["fake", "--skip", "--out", str(old)]).exit_code == 0
    assert old.read_text() == '{"benchmark": "fake"}\n'
