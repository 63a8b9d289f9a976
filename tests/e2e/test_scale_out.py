"""Scale-out: two file server processes against one PostgreSQL and one S3 store.

A hospital that outgrows one machine runs several ``telemed server serve`` processes, each
with its own media port range, on the same database and bucket. Each robot streams to one of
them; either serves every visit afterwards (the frames come from the shared store), and the
scrub of the shared store is clean.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import pytest
from aiobotocore.session import get_session
from moto.server import ThreadedMotoServer

from tests.e2e.hospital import DOCTOR_PW, Hospital, frames, free_port, free_udp_range

pytestmark = pytest.mark.slow

BUCKET = "telemed-scale-out"
CREDENTIALS = {"AWS_ACCESS_KEY_ID": "testing", "AWS_SECRET_ACCESS_KEY": "testing"}


@pytest.fixture
def s3_url() -> Iterator[str]:
    """A loopback S3 API server (moto's server mode) with an empty bucket."""
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"

    async def make_bucket() -> None:
        async with get_session().create_client(
            "s3", endpoint_url=endpoint, region_name="us-east-1",
            aws_access_key_id="testing", aws_secret_access_key="testing",
        ) as s3:  # fmt: skip
            await s3.create_bucket(Bucket=BUCKET)

    with ThreadPoolExecutor(1) as pool:
        pool.submit(asyncio.run, make_bucket()).result()
    try:
        yield f"s3://{BUCKET}/hospital?endpoint={endpoint}&region=us-east-1"
    finally:
        server.stop()


@pytest.mark.parametrize("backend", ["postgresql"])
def test_two_servers_share_one_database_and_one_bucket(
    tmp_path: Path, db_url: str, s3_url: str
) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    h.env.update(CREDENTIALS)
    h.env["TELEMED_SERVER_STORAGE_URL"] = s3_url
    try:
        h.setup(robots=2)
        h.start_admin()
        first = h.start_server()
        media = free_udp_range(40)
        second = h.start_server(name="server-2", port=free_port(), env={
            "TELEMED_SERVER_MEDIA_FIRST_PORT": str(media),
            "TELEMED_SERVER_MEDIA_LAST_PORT": str(media + 39),
        })  # fmt: skip
        h.book(0)
        h.book(1)
        h._spawn("robot-0", h.robot_args(0, seconds=4, server_url=first))
        h._spawn("robot-1", h.robot_args(1, seconds=4, server_url=second))
        results = [h.robot_result(0), h.robot_result(1)]
        assert all(r["complete"] for r in results), results
        visits = [str(r["visit"]) for r in results]
        for robot, visit in enumerate(visits):
            server, mine = h.manifests(visit, robot=robot)
            assert frames(server) == frames(mine) and len(frames(mine)) == 5  # 4 cameras + audio
        # either server serves either visit, its frames read from the shared bucket
        tls = h.tls()
        token = httpx.post(h.admin_url + "/auth/token", verify=tls, data={
            "grant_type": "password", "username": "dr.e2e", "password": DOCTOR_PW,
        }).json()["access_token"]  # fmt: skip
        doctor = {"Authorization": f"Bearer {token}"}
        for url in (first, second):
            for visit in visits:
                r = httpx.get(f"{url}/visits/{visit}/streams/camera-2/frames/0", verify=tls,
                              headers=doctor, timeout=30)  # fmt: skip
                assert r.status_code == 200 and r.headers["content-type"] == "image/png", r.text
        assert not (h.workdir / "storage").exists() or not any(
            (h.workdir / "storage").rglob("*.tso")
        )  # nothing went to the local volume
        report = json.loads(h.cli("server", "scrub", "--workdir", str(h.workdir)).stdout)
        assert report["objects"] > 0 and not report["corrupt"] and not report["missing"]
    finally:
        h.stop()
