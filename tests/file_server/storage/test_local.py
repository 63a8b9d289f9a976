"""What only the local volume does: ENOSPC, the reserve floor, sweeping, modes, layout."""

from __future__ import annotations

import errno
import os
import stat
import time
from pathlib import Path

import pytest

from file_server.storage import local
from file_server.storage.base import StorageError, StorageFull
from file_server.storage.local import SWEEP_AGE_S, LocalVolume


def _files(root: Path) -> set[str]:
    return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}


@pytest.fixture
async def volume(tmp_path: Path) -> LocalVolume:
    return LocalVolume(tmp_path / "vol")


async def test_layout_and_modes(volume: LocalVolume) -> None:
    await volume.put("v1/cam-0/seg", b"data")
    path = volume.root / "objects" / "v1" / "cam-0" / "seg"
    assert path.read_bytes() == b"data"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    for directory in (volume.root, volume.objects, path.parent, path.parent.parent):
        assert stat.S_IMODE(directory.stat().st_mode) == 0o700


async def test_enospc_is_storage_full_and_damages_nothing(
    volume: LocalVolume, monkeypatch: pytest.MonkeyPatch
) -> None:
    await volume.put("v1/a", b"stored before")
    before = _files(volume.root)

    def write_until_full(fd: int, data: bytes) -> None:
        os.write(fd, data[:100])
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(local, "_write_all", write_until_full)
    with pytest.raises(StorageFull, match="full"):
        await volume.put("v1/b", os.urandom(10_000))
    with pytest.raises(StorageFull):
        await volume.put("v1/a", os.urandom(10_000))  # overwrite attempt
    monkeypatch.undo()
    assert _files(volume.root) == before  # no temporaries, no partial object
    assert await volume.get("v1/a") == b"stored before"
    assert not await volume.exists("v1/b")


async def test_reserve_floor_refuses_a_put(tmp_path: Path) -> None:
    probe = LocalVolume(tmp_path / "vol")
    free = await probe.free_bytes()
    assert free is not None
    tight = LocalVolume(tmp_path / "vol", reserve_bytes=free)  # any put dips below
    with pytest.raises(StorageFull, match="reserve"):
        await tight.put("x", b"0123456789")
    assert not await tight.exists("x")
    assert _files(tight.root) == set()
    roomy = LocalVolume(tmp_path / "vol", reserve_bytes=1024)
    await roomy.put("x", b"0123456789")
    assert await roomy.get("x") == b"0123456789"
    with pytest.raises(ValueError):
        LocalVolume(tmp_path / "vol", reserve_bytes=-1)


async def test_open_sweeps_crash_temporaries(tmp_path: Path) -> None:
    vol = LocalVolume(tmp_path / "vol")
    await vol.put("v/seg", b"whole")
    leftover = vol.objects / "v" / "seg2~0123456789abcdef.tmp"
    leftover.write_bytes(b"half")
    top = vol.objects / "seg~00.tmp"
    top.write_bytes(b"")
    in_flight = vol.objects / "v" / "seg3~fedcba9876543210.tmp"  # another process's put
    in_flight.write_bytes(b"being written")
    old = time.time() - SWEEP_AGE_S - 60
    for crashed in (leftover, top):
        os.utime(crashed, (old, old))
    assert [k async for k, _ in vol.list()] == ["v/seg"]  # never listed
    reopened = LocalVolume(tmp_path / "vol")
    assert not leftover.exists() and not top.exists()
    assert in_flight.read_bytes() == b"being written"  # a fresh one is left to its writer
    assert await reopened.get("v/seg") == b"whole"
    assert reopened.sweep_temporaries() == 0
    assert reopened.sweep_temporaries(min_age_s=0) == 1 and not in_flight.exists()


async def test_key_colliding_with_a_directory(volume: LocalVolume) -> None:
    await volume.put("a/b", b"1")
    with pytest.raises(StorageError, match="collides"):
        await volume.put("a", b"2")
    await volume.put("c", b"3")
    with pytest.raises(StorageError, match="collides"):
        await volume.put("c/d", b"4")
    assert _files(volume.root) == {"objects/a/b", "objects/c"}
    assert not await volume.exists("a")
    await volume.delete("a")  # a directory, not an object: nothing to delete
