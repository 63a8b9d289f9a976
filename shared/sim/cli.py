"""``telemed sim``: write simulated captures (calibration procedure, patient views) to disk."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import cv2
import typer

app = typer.Typer(help="The simulated rig: captures with their ground truth.", no_args_is_help=True)


def _write(path: Path, image: object) -> None:
    if not cv2.imwrite(str(path), image):  # type: ignore[call-overload]
        raise OSError(f"cannot write {path}")


@app.command("rig-captures")
def rig_captures(
    out: Annotated[Path, typer.Argument(help="directory to fill (one folder per pose)")],
    board: Annotated[str, typer.Option(help="the target")] = "charuco:10x7",
    square_mm: Annotated[float, typer.Option(help="square size, mm")] = 40.0,
    depth_mm: Annotated[list[float] | None, typer.Option(help="target depths")] = None,
    per_depth: Annotated[int, typer.Option(help="poses per depth")] = 3,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """The rig's calibration procedure: POSE/board-N.png and POSE/spot-N.png per camera N,
    and truth.json with each pose's true beam distance and the simulated RIG.json."""
    from shared.sim.boards import rig_captures as make
    from shared.sim.cross import CrossRig
    from shared.vision.calibration import Board

    sim = CrossRig()
    spec = Board.parse(board)
    poses = make(sim, spec, square_mm, tuple(depth_mm or (600.0, 1000.0, 1400.0)), per_depth, seed)
    out.mkdir(parents=True, exist_ok=True)
    truth = []
    for k, pose in enumerate(poses):
        folder = out / f"pose-{k:03d}"
        folder.mkdir(exist_ok=True)
        for i, (b, s) in enumerate(zip(pose.boards, pose.spots, strict=True), start=1):
            _write(folder / f"board-{i}.png", b)
            _write(folder / f"spot-{i}.png", s)
        truth.append({"pose": folder.name, "distance_mm": pose.distance_mm})
    (out / "truth.json").write_text(json.dumps({"poses": truth, "rig": sim.rig_json()}, indent=2))
    print(json.dumps({"poses": len(poses), "cameras": len(poses[0].boards), "dir": str(out)}))


@app.command("patient")
def patient(
    out: Annotated[Path, typer.Argument(help="directory for view-N.png, mask-N.png, truth.json")],
    shape: Annotated[str, typer.Option(help="plane or cylinder")] = "plane",
    distance_mm: Annotated[float, typer.Option(help="laser to skin")] = 600.0,
    photo: Annotated[bool, typer.Option(help="normal exposure, laser off")] = False,
    interlaced: Annotated[bool, typer.Option(help="fields 1/60 s apart")] = False,
    breathing_mm: Annotated[float, typer.Option(help="skin motion amplitude")] = 0.0,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """One capture of the simulated patient by the four cameras, with its ground truth."""
    from shared.errors import InputError
    from shared.sim.scene import MEASUREMENT, PHOTO, Patient, capture

    if shape not in ("plane", "cylinder"):
        raise InputError(f"--shape must be plane or cylinder, not {shape!r}")
    scene = Patient(shape=shape, distance_mm=distance_mm, breathing_mm=breathing_mm)  # type: ignore[arg-type]
    shot = capture(
        scene, interlaced=interlaced, exposure=PHOTO if photo else MEASUREMENT, seed=seed
    )
    out.mkdir(parents=True, exist_ok=True)
    for i, view in enumerate(shot.views, start=1):
        _write(out / f"view-{i}.png", view.image)
        _write(out / f"mask-{i}.png", view.wound_mask.astype("uint8") * 255)
    truth = {
        "distance_mm": shot.distance_mm,
        "wound_area_mm2": shot.area_mm2,
        "spots_px": [v.spot_px.tolist() for v in shot.views],
    }
    (out / "truth.json").write_text(json.dumps(truth, indent=2))
    print(json.dumps(truth))
