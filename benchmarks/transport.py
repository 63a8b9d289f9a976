"""Benchmark ``transport``: four 1080p camera sessions and the audio through the network
emulator on loopback, for NACK only, FEC only and FEC + NACK.

Topology (three processes on this machine's cores, real UDP sockets): the robot (five
``send_stream`` sessions), the emulator (five :class:`~shared.net.netem.Relay` port pairs,
each direction of each port its own link), the file server (five ``receive_stream``
sessions). Cameras: synthetic access units of a 4 Mbit/s, 30 fps, GOP-50 H.264-like stream
(key frames 4x the others); audio: 64 kbit/s in 20 ms frames. SRTP (AES-128-GCM) on every
packet. Loss points use a 20 ms one-way delay in each direction (RTT 40 ms); the link
profiles use their own figures. A frame counts as *delivered* when all its packets are there
within 200 ms of its first packet's arrival. The anchor for SRTP throughput is the raw
AES-128-GCM of ``cryptography`` on the same payloads (the cipher alone).
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from shared.net.netem import LinkProfile, bursty
from shared.net.netem import profile as named_profile

MODES: dict[str, dict[str, Any]] = {
    "nack": {"fec": "off", "nack": True},
    "fec": {"fec": "auto", "nack": False},
    "fec+nack": {"fec": "auto", "nack": True},
}
STREAMS = [("cam1", 4e6, 30.0, 50), ("cam2", 4e6, 30.0, 50), ("cam3", 4e6, 30.0, 50),
           ("cam4", 4e6, 30.0, 50), ("audio", 64e3, 50.0, 1)]  # fmt: skip
DELAY = 0.02


def points() -> dict[str, LinkProfile]:
    """The link conditions measured."""
    out = {
        "random-1%": LinkProfile(name="random-1%", loss=0.01, delay=DELAY),
        "random-5%": LinkProfile(name="random-5%", loss=0.05, delay=DELAY),
        "random-10%": LinkProfile(name="random-10%", loss=0.10, delay=DELAY),
        "bursty-5%": bursty(0.05, 4.0, name="bursty-5% (burst 4)", delay=DELAY),
        "bursty-10%": bursty(0.10, 4.0, name="bursty-10% (burst 4)", delay=DELAY),
    }
    for name in ("wifi", "wimax", "epon"):
        out[name] = named_profile(name)
    return out


# --- the three roles, each in its own process ------------------------------------------


async def _sender(cfg: dict[str, Any]) -> dict[str, Any]:
    from shared.net.endpoints import StreamPlan, send_stream
    from shared.protocol.session import SenderConfig
    from shared.sim.stream import SyntheticStream

    key = bytes.fromhex(cfg["key"])
    tasks = []
    for i, (name, bitrate, fps, gop) in enumerate(STREAMS):
        stream = SyntheticStream(
            bitrate=bitrate, fps=fps, gop=gop, key_ratio=4.0 if gop > 1 else 1.0, seed=i
        )
        sc = SenderConfig(clock_hz=48_000 if name == "audio" else 90_000, **MODES[cfg["mode"]])
        plan = StreamPlan(cfg["seconds"], stream, drain=1.0)
        tasks.append(send_stream(("127.0.0.1", cfg["relay"] + 2 * i), key, plan, sc))
    return dict(zip([s[0] for s in STREAMS], await asyncio.gather(*tasks), strict=True))


async def _receiver(cfg: dict[str, Any]) -> dict[str, Any]:
    from shared.net.endpoints import receive_stream
    from shared.protocol.session import ReceiverConfig

    key = bytes.fromhex(cfg["key"])
    tasks = []
    for i, (name, *_) in enumerate(STREAMS):
        rc = ReceiverConfig(
            clock_hz=48_000 if name == "audio" else 90_000, nack=MODES[cfg["mode"]]["nack"]
        )
        tasks.append(
            receive_stream(("127.0.0.1", cfg["port"] + 2 * i), key, cfg["seconds"] + 10, rc)
        )
    return dict(zip([s[0] for s in STREAMS], await asyncio.gather(*tasks), strict=True))


async def _netem(cfg: dict[str, Any]) -> dict[str, Any]:
    from contextlib import AsyncExitStack

    from shared.net.netem import Relay

    link = LinkProfile(**cfg["link"])
    async with AsyncExitStack() as stack:
        relays = [
            await stack.enter_async_context(
                Relay(
                    ("127.0.0.1", cfg["relay"] + 2 * i),
                    ("127.0.0.1", cfg["port"] + 2 * i),
                    link,
                    seed=cfg["seed"] + i,
                )
            )
            for i in range(len(STREAMS))
        ]
        await asyncio.sleep(cfg["seconds"] + 3.0)
        return {s[0]: r.stats() for s, r in zip(STREAMS, relays, strict=True)}


def worker(role: str, cfg: dict[str, Any]) -> None:
    """Entry point of one role's process: prints its result and CPU seconds as JSON."""
    run = {"sender": _sender, "receiver": _receiver, "netem": _netem}[role]
    result = asyncio.run(run(cfg))
    print(json.dumps({"result": result, "cpu_s": time.process_time()}))


# --- one measurement point ----------------------------------------------------------------


def measure(link: LinkProfile, mode: str, seconds: float, port: int, seed: int) -> dict[str, Any]:
    """One (link, mode) run: the three processes, their JSON, the figures."""
    cfg = {"key": os.urandom(32).hex(), "mode": mode, "seconds": seconds, "port": port,
           "relay": port + 12, "seed": seed, "link": asdict(link)}  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))

    # The configuration (with the session key) goes in the environment, not the argv `ps`
    # shows to every user.
    env["TELEMED_BENCH_CONFIG"] = json.dumps(cfg)

    def spawn(role: str) -> subprocess.Popen[str]:
        return subprocess.Popen(  # noqa: S603 (our own interpreter and module)
            [sys.executable, "-m", "benchmarks.transport", role],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
        )  # fmt: skip

    before = _udp_buffer_errors()
    rx = spawn("receiver")
    em = spawn("netem")
    time.sleep(1.5)
    tx = spawn("sender")
    outs = {}
    for role, proc in (("sender", tx), ("receiver", rx), ("netem", em)):
        out, err = proc.communicate(timeout=seconds + 60)
        if proc.returncode != 0:
            raise RuntimeError(f"{role} failed: {err.strip().splitlines()[-1:]}")
        outs[role] = json.loads(out)
    fig = summarise(outs, seconds)
    fig["kernel_udp_buffer_drops"] = _udp_buffer_errors() - before  # whole machine
    return fig


def _udp_buffer_errors() -> int:
    """The kernel's count of UDP datagrams dropped for full socket buffers (Linux)."""
    try:
        lines = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines()]
    except OSError:
        return 0
    udp = [line for line in lines if line and line[0] == "Udp:"]
    if len(udp) < 2 or "RcvbufErrors" not in udp[0]:
        return 0
    return int(udp[1][udp[0].index("RcvbufErrors")])


def summarise(outs: dict[str, Any], seconds: float) -> dict[str, Any]:
    sent, got = outs["sender"]["result"], outs["receiver"]["result"]
    cams = [s[0] for s in STREAMS if s[0] != "audio"]

    def total(side: dict[str, Any], key: str, names: list[str]) -> int:
        return sum(int(side[n][key]) for n in names)

    frames = total(sent, "frames_sent", cams)
    media = (
        total(sent, "packets_sent", cams)
        - total(sent, "fec_packets", cams)
        - total(sent, "rtx_packets", cams)
    )
    a_frames = sent["audio"]["frames_sent"]
    p99 = [got[n]["latency_ms_p99"] for n in cams if got[n]["latency_ms_p99"] is not None]
    p50 = [got[n]["latency_ms_p50"] for n in cams if got[n]["latency_ms_p50"] is not None]
    n = len(STREAMS)
    return {
        "frames_sent": frames,
        "delivered": round(total(got, "frames_complete", cams) / frames, 5),
        "audio_delivered": round(got["audio"]["frames_complete"] / a_frames, 5),
        "loss_before": round(total(got, "packets_lost_before_repair", cams) / media, 5),
        "residual_loss": round(total(got, "packets_lost_after_repair", cams) / media, 6),
        "overhead": round(
            (total(sent, "fec_packets", cams) + total(sent, "rtx_packets", cams)) / media, 4
        ),
        "fec_overhead": round(total(sent, "fec_packets", cams) / media, 4),
        "rtx_overhead": round(total(sent, "rtx_packets", cams) / media, 4),
        "latency_ms_p50": round(sorted(p50)[len(p50) // 2], 1) if p50 else None,
        "latency_ms_p99": max(p99) if p99 else None,
        "cpu_ms_per_s_per_stream": {
            "sender": round(outs["sender"]["cpu_s"] * 1000 / (seconds + 1) / n, 1),
            "receiver": round(outs["receiver"]["cpu_s"] * 1000 / (seconds + 1) / n, 1),
        },
        "dropped": {k: v for n_ in cams for k, v in got[n_]["dropped"].items()},
    }


# --- SRTP throughput ----------------------------------------------------------------------


def srtp_throughput(packets: int = 20_000, size: int = 1100) -> dict[str, Any]:
    """Protect + unprotect rates of our SRTP endpoints and the raw AES-GCM anchor."""
    from cryptography.hazmat.primitives.ciphers.aead import AESGCM

    from shared.protocol.rtp import RtpPacket
    from shared.protocol.srtp import KEY_ID_EXTENSION, PROFILES, RECEIVER, SENDER, SrtpEndpoint

    key = os.urandom(32)
    payload = os.urandom(size)
    out: dict[str, Any] = {}
    for profile in PROFILES:
        tx, rx = SrtpEndpoint(key, SENDER, profile), SrtpEndpoint(key, RECEIVER, profile)
        raw = [
            RtpPacket(
                96, i & 0xFFFF, i, 1, payload, extensions={KEY_ID_EXTENSION: tx.current_key_id}
            ).serialize()
            for i in range(packets)
        ]
        t = time.perf_counter()
        wire = [tx.protect(p) for p in raw]
        t_protect = time.perf_counter() - t
        t = time.perf_counter()
        for w in wire:
            rx.unprotect(w)
        t_unprotect = time.perf_counter() - t
        out[profile] = {
            "protect_pkt_s": round(packets / t_protect),
            "unprotect_pkt_s": round(packets / t_unprotect),
            "protect_mbit_s": round(packets * size * 8 / t_protect / 1e6),
        }
    aes = AESGCM(os.urandom(16))
    nonce = os.urandom(12)
    t = time.perf_counter()
    for _ in range(packets):
        aes.encrypt(nonce, payload, b"header")
    t_raw = time.perf_counter() - t
    out["anchor-cryptography-aesgcm"] = {"encrypt_pkt_s": round(packets / t_raw)}
    gcm = out["aes-128-gcm"]["protect_pkt_s"]
    out["gcm_protect_vs_anchor"] = round(
        gcm / out["anchor-cryptography-aesgcm"]["encrypt_pkt_s"], 2
    )
    return out


def run(seconds: float, modes: list[str], names: list[str] | None, out: Path) -> dict[str, Any]:
    """Every (point, mode); prints a table, writes the JSON."""
    from shared.net.endpoints import free_udp_ports

    results: dict[str, Any] = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "seconds_per_point": seconds,
        "streams": [{"name": s[0], "bitrate": s[1], "fps": s[2], "gop": s[3]} for s in STREAMS],
        "srtp": srtp_throughput(),
        "points": {},
    }
    all_points = points()
    for name in names or list(all_points):
        link = all_points[name]
        results["points"][name] = {"link": asdict(link), "modes": {}}
        for mode in modes:
            fig = measure(replace(link), mode, seconds, free_udp_ports(24), seed=17)
            results["points"][name]["modes"][mode] = fig
            cpu = fig["cpu_ms_per_s_per_stream"]
            print(
                f"{name:12s} {mode:9s} delivered {fig['delivered'] * 100:7.3f} %  "
                f"residual {fig['residual_loss'] * 100:6.3f} %  "
                f"overhead {fig['overhead'] * 100:5.1f} %  "
                f"p50 {fig['latency_ms_p50']} p99 {fig['latency_ms_p99']} ms  "
                f"cpu tx/rx {cpu['sender']}/{cpu['receiver']} ms/s",
                flush=True,
            )
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=1) + "\n")
    print(json.dumps(results["srtp"]))
    return results


if __name__ == "__main__":
    worker(sys.argv[1], json.loads(os.environ["TELEMED_BENCH_CONFIG"]))
