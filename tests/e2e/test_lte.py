"""A mobile unit's visit over LTE (issue 16): the robot's media through `telemed netem
--profile lte` (8 Mbit/s, 30 ms, fades) with its handover gaps made frequent, so that the
link goes dead for seconds during the visit: every unit reaches the server all the same
(live where the link let it, the rest from the spool), the manifests equal."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from tests.e2e.hospital import Hospital, frames, free_udp_range

pytestmark = pytest.mark.slow
PORTS_PER_VISIT = 10  # five RTP/RTCP pairs: four cameras and the audio


@pytest.mark.parametrize("backend", ["sqlite"])
def test_visit_over_lte_with_handover_gaps(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    announce = free_udp_range(40)  # as long as the server's range; the visit gets its first block
    stats = tmp_path / "netem.json"
    link: subprocess.Popen[bytes] | None = None
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server("--media-announce", f"127.0.0.1:{announce}-{announce + 39}")
        with stats.open("wb") as out:
            link = subprocess.Popen(  # noqa: S603
                [sys.executable, "-m", "shared.cli_entry", "netem", "--listen",
                 f"127.0.0.1:{announce}-{announce + PORTS_PER_VISIT - 1}", "--to",
                 f"127.0.0.1:{h.media_first}-{h.media_first + PORTS_PER_VISIT - 1}",
                 "--profile", "lte", "--handover-every", "3", "--handover-gap", "2",
                 "--duration", "300", "--seed", "5"],
                stdout=out, stderr=subprocess.DEVNULL,
            )  # fmt: skip
        h.book(0)
        h.start_robot(0, cameras="synthetic:1e6:15", seconds=8)
        result = h.robot_result(0)
        link.send_signal(signal.SIGTERM)  # netem prints its counts and exits
        assert link.wait(20) == 0
        counts = json.loads(stats.read_text())
        assert result["complete"] and result["frames_captured"] == result["frames_acknowledged"]
        server, robot = h.manifests(result["visit"])
        fs, fr = frames(server), frames(robot)
        assert sorted(fr) == ["audio", "camera-1", "camera-2", "camera-3", "camera-4"]
        assert fs == fr  # every unit once, despite the dead link
        assert all(len(fr[f"camera-{i}"]) >= 110 for i in range(1, 5))  # 8 s at 15 fps
        # the link did go dead during the visit, for seconds: gaps began, datagrams dropped
        assert counts["handovers"] >= 1, counts
        assert counts["rtp"]["forward"]["gap_drops"] > 50, counts
        with sqlite3.connect(tmp_path / "telemed.db") as db:  # the db_url fixture's file
            paths = dict(db.execute("SELECT live, COUNT(*) FROM media_frame GROUP BY live"))
        assert paths.get(1, 0) > 0 and paths.get(0, 0) > 0, paths  # live, and from the spool
    finally:
        if link is not None and link.poll() is None:
            link.kill()
            link.wait(10)
        h.stop()
