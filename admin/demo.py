"""``telemed demo``: the admin service on embedded defaults with sample records.

Until the robot and file server exist, the demo initialises a fresh working directory
(``./telemed-demo``, recreated at every run; it refuses a folder it did not make), fills it
with sample staff, robots, patients, care teams, bookings and visits (through the API, so
everything is audited), prints the sign-in details and serves the API over HTTPS.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import shutil
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import typer

from admin.client import AdminClient, connect
from admin.config import AdminSettings
from admin.setup import initialise

app = typer.Typer(help="Run the system on one machine with sample data.")

DEMO_MARKER = "DEMO-DATA"
SAMPLE_PASSWORD_ENV = "TELEMED_DEMO_PASSWORD"  # noqa: S105 (a variable name)


async def seed(client: AdminClient, staff_password: str) -> dict[str, Any]:
    """Create sample records unless the robot ``RBT-001`` exists already."""
    robots = await client.call("GET", "/robots", params={"q": "RBT-001"})
    if robots["total"]:
        return {"seeded": False}
    ids: dict[str, str] = {}
    for username, name, role in (
        ("dr.house", "Dr Gregory House", "physician"),
        ("dr.quinn", "Dr Michaela Quinn", "physician"),
        ("nurse.ratched", "Mildred Ratched", "nurse"),
        ("nurse.joy", "Joy Hayes", "nurse"),
    ):
        user = await client.call(
            "POST",
            "/users",
            json={
                "username": username,
                "display_name": name,
                "role": role,
                "password": staff_password,
            },
        )
        ids[username] = user["id"]
    for serial, name in (("RBT-001", "Ward 3 robot"), ("RBT-002", "Ward 5 robot")):
        creds = await client.call(
            "POST",
            "/robots",
            json={
                "serial_number": serial,
                "display_name": name,
                "location": name.split(" robot")[0],
            },
        )
        ids[serial] = creds["robot"]["id"]
    for mrn, family, given, physician in (
        ("MRN-1001", "Doe", "Jane", "dr.house"),
        ("MRN-1002", "Roe", "Richard", "dr.house"),
        ("MRN-1003", "Major", "Mary", "dr.quinn"),
    ):
        patient = await client.call(
            "POST",
            "/patients",
            json={"identifier": mrn, "family_name": family, "given_name": given},
        )
        ids[mrn] = patient["id"]
        await client.call(
            "POST", f"/patients/{patient['id']}/care-team", json={"practitioner_id": ids[physician]}
        )
    base = datetime.now(UTC).replace(minute=0, second=0, microsecond=0) + timedelta(hours=1)
    for i, (mrn, physician, nurse) in enumerate(
        (
            ("MRN-1001", "dr.house", "nurse.ratched"),
            ("MRN-1002", "dr.house", "nurse.joy"),
            ("MRN-1003", "dr.quinn", "nurse.ratched"),
        )
    ):
        start = base + timedelta(minutes=30 * i)
        await client.call(
            "POST",
            "/appointments",
            json={
                "robot_id": ids["RBT-001"],
                "patient_id": ids[mrn],
                "practitioner_id": ids[physician],
                "nurse_id": ids[nurse],
                "starts_at": start.isoformat(),
                "ends_at": (start + timedelta(minutes=30)).isoformat(),
            },
        )
        await client.call(
            "POST",
            "/visits",
            json={
                "robot_id": ids["RBT-001"],
                "patient_id": ids[mrn],
                "practitioner_id": ids[physician],
                "nurse_id": ids[nurse],
                "period_start": (start - timedelta(days=7)).isoformat(),
                "duration_s": 900,
                "status": "completed",
            },
        )
    return {"seeded": True, "staff": ["dr.house", "dr.quinn", "nurse.ratched", "nurse.joy"]}


@app.callback(invoke_without_command=True)
def demo(
    workdir: Annotated[Path, typer.Option(help="demo data folder (recreated)")] = Path(
        "telemed-demo"
    ),
    host: Annotated[str, typer.Option()] = "127.0.0.1",
    port: Annotated[int, typer.Option()] = 8443,
    serve: Annotated[bool, typer.Option("--serve/--no-serve", help="serve after seeding")] = True,
) -> None:
    """Initialise ``workdir``, add sample records, and serve the admin API."""
    if (workdir / DEMO_MARKER).exists():
        shutil.rmtree(workdir)  # the demo's own sample data: start afresh every time
    elif workdir.exists() and any(workdir.iterdir()):
        raise typer.BadParameter(f"{workdir} exists and is not a demo folder; choose another")
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / DEMO_MARKER).write_text("sample data of `telemed demo`; deleted on next run\n")
    settings = AdminSettings(workdir=workdir, host=host, port=port)
    admin_password = os.environ.get("TELEMED_ADMIN_PASSWORD") or secrets.token_urlsafe(18)
    staff_password = os.environ.get(SAMPLE_PASSWORD_ENV) or secrets.token_urlsafe(18)

    async def prepare() -> dict[str, Any]:
        created = await initialise(settings, "admin", admin_password)
        async with connect(workdir) as client:
            await client.login("admin", admin_password)
            info = await seed(client, staff_password)
        info["admin_created"] = created
        return info

    info = asyncio.run(prepare())
    out: dict[str, Any] = {
        "url": f"https://{host}:{port}",
        "docs": f"https://{host}:{port}/docs",
        "ca_file": str((settings.tls_dir / "ca.pem").resolve()),
        **info,
    }
    if info["admin_created"] and "TELEMED_ADMIN_PASSWORD" not in os.environ:
        out["admin_password"] = admin_password
    if info.get("seeded") and SAMPLE_PASSWORD_ENV not in os.environ:
        out["staff_password"] = staff_password
    print(json.dumps(out, indent=2), flush=True)
    if serve:
        from admin.cli import serve as serve_command

        serve_command(workdir=workdir, host=host, port=port, tls=True)
