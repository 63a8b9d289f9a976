"""`telemed stream send/receive` through `telemed netem` on loopback: real processes, real
UDP sockets, the JSON counts of the command contract."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shared.net.endpoints import free_udp_ports
from tests.shared.net.ready import wait_bound

TELEMED = [sys.executable, "-m", "shared.cli_entry"]


def _telemed(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [*TELEMED, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _json(proc: subprocess.Popen[str], timeout: float = 60) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    return json.loads(out)


def _receiver(port: int, key: Path, duration: str) -> subprocess.Popen[str]:
    args = ["--listen", f"127.0.0.1:{port}", "--key-file", str(key), "--duration", duration]
    return _telemed("stream", "receive", *args)


def _sender(port: int, key: Path, duration: str, *extra: str) -> subprocess.Popen[str]:
    args = ["--to", f"127.0.0.1:{port}", "--key-file", str(key), "--duration", duration, *extra]
    return _telemed("stream", "send", *args)


@pytest.fixture
def key_file(tmp_path: Path) -> Path:
    path = tmp_path / "device.key"
    path.write_bytes(os.urandom(32))
    return path


def test_send_receive_through_a_lossy_relay(key_file: Path) -> None:
    port = free_udp_ports(12)
    relay = port + 4
    rx = _receiver(port, key_file, "30")
    em = _telemed(
        "netem", "--listen", f"127.0.0.1:{relay}", "--to", f"127.0.0.1:{port}",
        "--profile", "random-0.05", "--delay-ms", "20", "--duration", "120", "--seed", "4",
    )  # fmt: skip
    wait_bound(port, port + 1, process=rx)  # the receiver's RTP/RTCP pair
    wait_bound(relay, relay + 1, process=em)  # the relay's listening pair
    tx = _sender(relay, key_file, "6")
    sent, got = _json(tx), _json(rx)  # the receiver ends at the sender's BYE
    assert em.poll() is None  # the relay stops at SIGTERM, not at a clock that load can beat
    em.terminate()
    link = _json(em)
    assert sent["frames_sent"] == 180
    media = sent["packets_sent"] - sent["fec_packets"] - sent["rtx_packets"]
    assert link["rtp"]["forward"]["offered"] == sent["packets_sent"]
    assert got["packets_expected"] == media
    assert sent["fec_packets"] > 0 and sent["rtx_packets"] > 0
    assert got["packets_lost_before_repair"] > 0.02 * media
    assert got["packets_lost_after_repair"] <= 0.002 * media
    assert got["frames_complete"] + got["frames_late"] + got["frames_lost"] == 180
    assert got["frames_complete"] >= 178
    assert link["rtcp"]["backward"]["offered"] > 10  # feedback crossed the relay back


def test_wrong_key_receives_nothing_and_says_so(key_file: Path, tmp_path: Path) -> None:
    port = free_udp_ports(12)
    other = tmp_path / "other.key"
    other.write_bytes(os.urandom(32))
    # A BYE it cannot authenticate does not end it: it is stopped (SIGTERM) once the sender
    # is done, so no wall-clock window has to hold the sender's start on a loaded machine.
    rx = _receiver(port, other, "120")
    wait_bound(port, port + 1, process=rx)
    tx = _sender(port, key_file, "1", "--drain", "0.2")
    _json(tx)
    time.sleep(0.5)  # the last datagrams on loopback
    assert rx.poll() is None, rx.stderr.read() if rx.stderr else ""
    rx.terminate()
    got = _json(rx)
    assert got["frames_complete"] == 0 and got["dropped"].get("srtp-auth", 0) > 50, got


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["stream", "send", "--to", "127.0.0.1", "--key-file", "K", "--duration", "1"],
            "HOST:PORT",
        ),
        (
            [
                "stream",
                "send",
                "--to",
                "127.0.0.1:9",
                "--key-file",
                "/nonexistent",
                "--duration",
                "1",
            ],
            "cannot read key file",
        ),
        (
            ["stream", "send", "--to", "127.0.0.1:9", "--key-file", "SHORT", "--duration", "1"],
            "holds 5 bytes",
        ),
        (
            [
                "stream",
                "send",
                "--to",
                "127.0.0.1:9",
                "--key-file",
                "K",
                "--duration",
                "1",
                "--fec",
                "lots",
            ],
            "--fec must be",
        ),
        (
            [
                "stream",
                "receive",
                "--listen",
                "127.0.0.1:70000",
                "--key-file",
                "K",
                "--duration",
                "1",
            ],
            "PORT 1-65534",
        ),
        (
            ["netem", "--listen", "127.0.0.1:5000", "--to", "127.0.0.1:5002", "--duration", "-1"],
            "--duration must be",
        ),
        (
            [
                "netem",
                "--listen",
                "127.0.0.1:5000",
                "--to",
                "127.0.0.1:5002",
                "--duration",
                "1",
                "--profile",
                "x",
            ],
            "unknown link profile",
        ),
    ],
)
def test_bad_input_is_one_line_on_stderr(
    args: list[str], message: str, key_file: Path, tmp_path: Path
) -> None:
    short = tmp_path / "short.key"
    short.write_bytes(b"12345")
    args = [str(key_file) if a == "K" else str(short) if a == "SHORT" else a for a in args]
    proc = subprocess.run([*TELEMED, *args], capture_output=True, text=True, timeout=30)
    assert proc.returncode != 0
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and "Traceback" not in proc.stderr
