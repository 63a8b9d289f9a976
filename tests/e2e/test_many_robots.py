"""Four robots' visits at once (16 camera sessions), each robot's media through its own
emulated Wi-Fi link (`telemed netem` relaying the block of ports the server announces for
its visit): every unit stored once, the server's manifests equal to what the robots sent.

On PostgreSQL only, the database a hospital runs several robots on (SQLite, the embedded
default, is the single-installation store; the other end-to-end tests run on it)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e.hospital import Hospital, frames, free_udp_range

pytestmark = pytest.mark.slow
ROBOTS = 4
PORTS_PER_VISIT = 10  # five RTP/RTCP pairs: four cameras and the audio


@pytest.mark.parametrize("backend", ["postgresql"])
def test_four_robots_through_wifi_links(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    announce = free_udp_range(40)
    links: list[subprocess.Popen[bytes]] = []
    try:
        h.setup(robots=ROBOTS)
        h.start_admin()
        h.start_server("--media-announce", f"127.0.0.1:{announce}-{announce + 39}")
        for k in range(ROBOTS):  # visit k gets the k-th block of the range: one link each
            a, m = announce + PORTS_PER_VISIT * k, h.media_first + PORTS_PER_VISIT * k
            links.append(subprocess.Popen(  # noqa: S603
                [sys.executable, "-m", "shared.cli_entry", "netem", "--listen",
                 f"127.0.0.1:{a}-{a + PORTS_PER_VISIT - 1}", "--to",
                 f"127.0.0.1:{m}-{m + PORTS_PER_VISIT - 1}", "--profile", "wifi",
                 "--duration", "240", "--seed", str(k)],
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            ))  # fmt: skip
        for k in range(ROBOTS):
            h.book(k)
        for k in range(ROBOTS):
            h.start_robot(k, cameras="synthetic:1e6:15", seconds=8)
        results = [h.robot_result(k) for k in range(ROBOTS)]
        visits = {r["visit"] for r in results}
        assert len(visits) == ROBOTS and all(r["complete"] for r in results), results
        for k, r in enumerate(results):
            server, robot = h.manifests(r["visit"], robot=k)
            fs, fr = frames(server), frames(robot)
            assert sorted(fr) == ["audio", "camera-1", "camera-2", "camera-3", "camera-4"]
            assert fs == fr  # the four cameras and the voice, every unit once
            assert all(len(fr[f"camera-{i}"]) >= 100 for i in range(1, 5))  # 8 s at 15 fps
            assert len(fr["audio"]) >= 350  # 8 s in 20 ms packets
            sent_to = {int(m) for m in re.findall(r"(?:camera-\d|audio) -> 127\.0\.0\.1:(\d+)",
                                                  h.log(f"robot-{k}"))}  # fmt: skip
            assert sent_to, f"robot {k} never streamed live: {h.log(f'robot-{k}')[-3000:]}"
            assert all(announce <= p < announce + 40 for p in sent_to), sent_to
    finally:
        for link in links:
            link.terminate()
            link.wait(10)
        h.stop()
