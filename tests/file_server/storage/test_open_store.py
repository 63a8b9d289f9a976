"""The ``open_store`` factory."""

from __future__ import annotations

from pathlib import Path

import pytest

from file_server.storage import LocalVolume, open_store
from file_server.storage.s3 import S3Store


async def test_paths_open_a_local_volume(tmp_path: Path) -> None:
    for target in (tmp_path / "a", str(tmp_path / "b"), f"file://{tmp_path / 'c'}"):
        store = open_store(target, reserve_bytes=5)
        assert isinstance(store, LocalVolume)
        assert store.reserve_bytes == 5
        assert (store.root / "objects").is_dir()


async def test_s3_url(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "id")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "secret")
    store = open_store("s3://media/telemed/prod?endpoint=http://127.0.0.1:9000&region=eu-west-3")
    assert isinstance(store, S3Store)
    assert (store.bucket, store.prefix) == ("media", "telemed/prod/")
    assert store._client_args["endpoint_url"] == "http://127.0.0.1:9000"
    assert store._client_args["region_name"] == "eu-west-3"
    plain = open_store("s3://media")
    assert isinstance(plain, S3Store) and plain.prefix == ""
    await store.aclose()


def test_bad_targets(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("AWS_ACCESS_KEY_ID", raising=False)
    with pytest.raises(ValueError, match="AWS_ACCESS_KEY_ID"):
        open_store("s3://media/x")
    with pytest.raises(ValueError, match="scheme"):
        open_store("gs://media/x")
    monkeypatch.setenv("AWS_ACCESS_KEY_ID", "id")
    monkeypatch.setenv("AWS_SECRET_ACCESS_KEY", "secret")
    with pytest.raises(ValueError, match="bucket"):
        open_store("s3:///x")
