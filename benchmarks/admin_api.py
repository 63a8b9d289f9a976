"""Benchmark ``admin-api``: listing endpoints under concurrent load, SQLite and PostgreSQL.

The service runs as its own process (``telemed admin serve --no-tls``, one uvicorn worker)
on loopback; the load generator (aiohttp, asyncio) runs in this process, so both share the
machine's cores. The anchor is the same server's ``/health`` (framework + one ``SELECT 1``):
the ratio shows what the listing itself costs (auth, access rules, query, audit append).

Closed loop: ``connections`` workers send back to back for ``seconds``. Open loop: requests
start on a fixed schedule at ``rate``/s and latency counts from the scheduled start (no
coordinated omission).
"""

from __future__ import annotations

import asyncio
import json
import os
import platform
import secrets
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx

try:
    import aiohttp
except ImportError as exc:  # the load generator is a [dev] dependency
    raise SystemExit(
        "telemed: error: `telemed bench admin-api` needs aiohttp (pip install 'telemed[dev]')"
    ) from exc

from admin.client import connect
from admin.config import AdminSettings
from admin.launcher import admin_server
from admin.setup import initialise

ADMIN_PASSWORD = secrets.token_urlsafe(16)  # throwaway database in a temp folder
SEED_VISITS = 200
SEED_BOOKINGS = 200


def _percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    ordered = sorted(values)
    idx = min(len(ordered) - 1, max(0, round(q / 100 * (len(ordered) - 1))))
    return ordered[idx]


async def _seed(workdir: Path) -> dict[str, str]:
    async with connect(workdir) as c:
        await c.login("admin", ADMIN_PASSWORD)
        phys = await c.call(
            "POST",
            "/users",
            json={
                "username": "bench.doc",
                "role": "physician",
                "display_name": "Bench Doc",
                "password": ADMIN_PASSWORD,
            },
        )
        nurse = await c.call(
            "POST",
            "/users",
            json={
                "username": "bench.nurse",
                "role": "nurse",
                "display_name": "Bench Nurse",
                "password": ADMIN_PASSWORD,
            },
        )
        robot = (
            await c.call(
                "POST", "/robots", json={"serial_number": "BENCH-1", "display_name": "bench"}
            )
        )["robot"]
        patient = await c.call(
            "POST",
            "/patients",
            json={"identifier": "BENCH-MRN", "family_name": "Bench", "given_name": "Pat"},
        )
        t0 = datetime(2027, 1, 1, tzinfo=UTC)
        common = {
            "robot_id": robot["id"],
            "patient_id": patient["id"],
            "practitioner_id": phys["id"],
            "nurse_id": nurse["id"],
        }
        for i in range(SEED_BOOKINGS):
            s = t0 + timedelta(minutes=30 * i)
            await c.call(
                "POST",
                "/appointments",
                json={
                    **common,
                    "starts_at": s.isoformat(),
                    "ends_at": (s + timedelta(minutes=30)).isoformat(),
                },
            )
        for i in range(SEED_VISITS):
            await c.call(
                "POST",
                "/visits",
                json={
                    **common,
                    "period_start": (t0 - timedelta(days=i)).isoformat(),
                    "duration_s": 600,
                    "status": "completed",
                },
            )
        return {"robot": robot["id"], "patient": patient["id"]}


async def _get_ok(client: aiohttp.ClientSession, path: str) -> bool:
    """One request, body read; a transport error counts as a failed request, not a crash."""
    try:
        async with client.get(path) as resp:
            await resp.read()
            return resp.status == 200
    except aiohttp.ClientError:
        return False


async def _closed_loop(
    client: aiohttp.ClientSession, path: str, seconds: float, connections: int
) -> dict[str, Any]:
    latencies: list[float] = []
    errors = 0
    deadline = time.perf_counter() + seconds

    async def worker() -> None:
        nonlocal errors
        while time.perf_counter() < deadline:
            t = time.perf_counter()
            if not await _get_ok(client, path):
                errors += 1
            latencies.append(time.perf_counter() - t)

    start = time.perf_counter()
    await asyncio.gather(*(worker() for _ in range(connections)))
    elapsed = time.perf_counter() - start
    return {
        "requests": len(latencies),
        "errors": errors,
        "rps": len(latencies) / elapsed,
        "p50_ms": 1000 * _percentile(latencies, 50),
        "p99_ms": 1000 * _percentile(latencies, 99),
    }


async def _open_loop(
    client: aiohttp.ClientSession, paths: list[str], rate: float, seconds: float
) -> dict[str, Any]:
    latencies: list[float] = []
    errors = 0
    n = int(rate * seconds)
    start = time.perf_counter()

    async def one(i: int) -> None:
        nonlocal errors
        scheduled = start + i / rate
        await asyncio.sleep(max(0.0, scheduled - time.perf_counter()))
        if not await _get_ok(client, paths[i % len(paths)]):
            errors += 1
        latencies.append(time.perf_counter() - scheduled)

    await asyncio.gather(*(one(i) for i in range(n)))
    elapsed = time.perf_counter() - start
    return {
        "target_rps": rate,
        "requests": n,
        "errors": errors,
        "achieved_rps": n / elapsed,
        "p50_ms": 1000 * _percentile(latencies, 50),
        "p99_ms": 1000 * _percentile(latencies, 99),
    }


def _bench_backend(
    db_url: str | None, seconds: float, connections: int, rates: list[float], workers: int
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp)
        env = {**os.environ, "TELEMED_ADMIN_ACCESS_TOKEN_TTL_S": "3600"}
        if db_url:
            env["TELEMED_DATABASE_URL"] = db_url
            os.environ["TELEMED_DATABASE_URL"] = db_url
        else:
            env.pop("TELEMED_DATABASE_URL", None)
            os.environ.pop("TELEMED_DATABASE_URL", None)
        asyncio.run(initialise(AdminSettings(workdir=workdir), "admin", ADMIN_PASSWORD))
        ids = asyncio.run(_seed(workdir))
        with admin_server(workdir, env=env, workers=workers) as server:
            base = server.base_url
            token = httpx.post(
                base + "/auth/token",
                data={
                    "grant_type": "password",
                    "username": "admin",
                    "password": ADMIN_PASSWORD,
                },
            ).json()["access_token"]
            endpoints = {
                "health (anchor)": "/health",
                "robot agenda": f"/robots/{ids['robot']}/agenda?limit=50",
                "patient visits": f"/patients/{ids['patient']}/visits?limit=50",
            }

            async def load() -> dict[str, Any]:
                connector = aiohttp.TCPConnector(limit=connections, keepalive_timeout=2.0)
                async with aiohttp.ClientSession(
                    base_url=base,
                    connector=connector,
                    headers={"Authorization": f"Bearer {token}"},
                    timeout=aiohttp.ClientTimeout(total=60),
                ) as c:
                    for path in endpoints.values():  # warm-up
                        await _closed_loop(c, path, 1.0, 8)
                    result: dict[str, Any] = {}
                    for label, path in endpoints.items():
                        result[label] = await _closed_loop(c, path, seconds, connections)
                    both = [endpoints["robot agenda"], endpoints["patient visits"]]
                    for rate in rates:
                        result[f"open loop {rate:g}/s"] = await _open_loop(c, both, rate, seconds)
                    return result

            return asyncio.run(load())


def _pg_database(admin_url: str) -> tuple[str, str]:
    import asyncpg

    name = f"telemed_bench_{uuid.uuid4().hex[:8]}"
    dsn = admin_url.replace("postgresql+asyncpg", "postgresql")

    async def create() -> None:
        conn = await asyncpg.connect(dsn)
        await conn.execute(f'CREATE DATABASE "{name}"')
        await conn.close()

    asyncio.run(create())
    base, _, _ = admin_url.rpartition("/")
    return f"{base}/{name}", name


def _drop_pg(admin_url: str, name: str) -> None:
    import asyncpg

    async def drop() -> None:
        conn = await asyncpg.connect(admin_url.replace("postgresql+asyncpg", "postgresql"))
        await conn.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')
        await conn.close()

    asyncio.run(drop())


def run(
    *,
    seconds: float,
    connections: int,
    rates: list[float],
    postgres_url: str,
    backends: list[str],
    workers: int,
    out: Path,
) -> None:
    results: dict[str, Any] = {}
    for backend in backends:
        if backend == "sqlite":
            results["sqlite"] = _bench_backend(None, seconds, connections, rates, workers)
        elif backend == "postgresql":
            url, name = _pg_database(postgres_url)
            try:
                results["postgresql"] = _bench_backend(url, seconds, connections, rates, workers)
            finally:
                _drop_pg(postgres_url, name)
        else:
            raise SystemExit(f"unknown backend {backend!r}")
    report = {
        "benchmark": "admin-api",
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
        "setup": {
            "seconds": seconds,
            "connections": connections,
            "open_loop_rates": rates,
            "seed": {"bookings": SEED_BOOKINGS, "visits": SEED_VISITS},
            "page": 50,
            "server": f"{workers} uvicorn worker(s) (uvloop, httptools), plain HTTP on "
            "loopback; load from aiohttp in another process on the same 2 cores",
        },
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"{'backend':<11} {'endpoint':<27} {'req/s':>8} {'p50 ms':>8} {'p99 ms':>8} "
        f"{'vs anchor':>9} {'errors':>6}"
    )
    for backend, rows in results.items():
        anchor = rows["health (anchor)"]["rps"]
        for label, row in rows.items():
            rps = row.get("rps", row.get("achieved_rps"))
            ratio = f"{rps / anchor:.2f}" if "rps" in row else "-"
            print(
                f"{backend:<11} {label:<27} {rps:8.0f} {row['p50_ms']:8.1f} "
                f"{row['p99_ms']:8.1f} {ratio:>9} {row['errors']:6d}"
            )
    print(f"wrote {out}")
