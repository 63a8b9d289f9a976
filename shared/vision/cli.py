"""``telemed vision``: camera calibration and calibration targets (more commands to come)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(help="Robot vision: calibration (seed section 3).", no_args_is_help=True)


def _emit(result: dict[str, Any], out: Path | None) -> None:
    """Print the JSON result, and keep a copy in ``out`` when asked."""
    text = json.dumps(result, indent=2)
    if out is not None:
        out.write_text(text + "\n")
    print(text)


@app.command()
def calibrate(
    images: Annotated[list[Path], typer.Argument(help="views of the board")],
    board: Annotated[str, typer.Option(help="KIND:COLSxROWS inner corners, e.g. chessboard:9x6")],
    square_mm: Annotated[float, typer.Option(help="square (or circle pitch) size, mm")],
    out: Annotated[Path | None, typer.Option(help="also write the JSON here")] = None,
) -> None:
    """Calibrate one camera; JSON on standard output."""
    from shared.vision.calibration import Board, calibrate_images

    _emit(calibrate_images(images, Board.parse(board), square_mm).to_json(), out)


@app.command("stereo-calibrate")
def stereo_calibrate(
    left: Annotated[list[Path], typer.Option(help="left views (repeat the option)")],
    right: Annotated[list[Path], typer.Option(help="right views, paired in order")],
    board: Annotated[str, typer.Option(help="KIND:COLSxROWS inner corners")],
    square_mm: Annotated[float, typer.Option(help="square size, mm")],
    out: Annotated[Path | None, typer.Option(help="also write the JSON here")] = None,
) -> None:
    """Calibrate a camera pair; JSON with both cameras, R, T, baseline_mm, rms_px."""
    from shared.vision.calibration import Board, stereo_calibrate_images

    _emit(stereo_calibrate_images(left, right, Board.parse(board), square_mm).to_json(), out)


@app.command("rig-calibrate")
def rig_calibrate(
    captures: Annotated[Path, typer.Argument(help="one folder per pose: board-N.png, spot-N.png")],
    board: Annotated[str, typer.Option(help="the target, e.g. charuco:10x7")],
    square_mm: Annotated[float, typer.Option(help="square size, mm")],
    out: Annotated[Path, typer.Option(help="RIG.json to write")],
    intrinsics: Annotated[
        list[Path] | None,
        typer.Option(help="per-camera JSON from `telemed vision calibrate` (repeat, in order)"),
    ] = None,
) -> None:
    """Calibrate the rig: extrinsics in the rig frame, the beam, and the error model."""
    import cv2
    import numpy as np

    from shared.vision.calibration import (
        Board,
        CalibrationError,
        CameraCalibration,
        read_gray,
    )
    from shared.vision.rigcal import PoseCapture, calibrate_rig

    if not captures.is_dir():
        raise CalibrationError(f"cannot read {captures}: not a directory")
    folders = sorted(p for p in captures.iterdir() if p.is_dir())
    poses = []
    for folder in folders:
        boards = sorted(folder.glob("board-*.png"), key=lambda p: int(p.stem.split("-")[1]))
        spots = [folder / f"spot-{p.stem.split('-')[1]}.png" for p in boards]
        if not boards:
            continue
        colour = []
        for path in spots:
            image = cv2.imread(str(path), cv2.IMREAD_COLOR) if path.is_file() else None
            if image is None:
                raise CalibrationError(f"cannot read spot image {path}")
            colour.append(np.asarray(image, np.uint8))
        poses.append(PoseCapture([read_gray(p) for p in boards], colour))
    if not poses:
        raise CalibrationError(f"{captures} holds no pose folders with board-N.png images")
    given = None
    if intrinsics:
        given = []
        for path in intrinsics:
            try:
                data = json.loads(path.read_text())
                given.append(CameraCalibration.from_json(data))
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise CalibrationError(f"cannot read intrinsics {path}: {exc}") from None
    result = calibrate_rig(poses, Board.parse(board), square_mm, given)
    out.write_text(json.dumps(result.rig_json, indent=2) + "\n")
    _emit(result.report(), None)


@app.command()
def measure(
    images: Annotated[
        list[Path] | None, typer.Argument(help="image i is camera i's view (fixed cameras)")
    ] = None,
    rig: Annotated[Path, typer.Option(help="RIG.json (cameras, laser, optional error_model)")] = (
        Path("RIG.json")
    ),
    angles_deg: Annotated[
        str | None,
        typer.Option(
            "--angles-deg",
            help="pan/tilt cameras instead of images: 'THETA,PHI;THETA,PHI;...' per camera",
        ),
    ] = None,
    confidence: Annotated[float, typer.Option(help="interval probability, a fraction")] = 0.99,
    method: Annotated[
        str | None,
        typer.Option(
            help="calibrated, propagated, seed-gamma, seed-gamma-shortest, student-t "
            "(default: calibrated with the rig's error model, else propagated)"
        ),
    ] = None,
    estimator: Annotated[
        str,
        typer.Option(help="closest-approach, law-of-sines (seed eqs. 16/17), least-squares"),
    ] = "closest-approach",
) -> None:
    """Distance to the laser spot and its tolerance interval; JSON on standard output.

    The JSON's ``consistency`` compares the estimators and the cameras; ``remeasure`` is
    true when they disagree beyond the measurement's uncertainty (a bad spot or a moved
    camera).
    """
    import math

    import cv2
    import numpy as np

    from shared.vision.rig import Rig, RigError, check_estimator, measure_angles
    from shared.vision.rig import measure as measure_distance

    check_estimator(estimator)
    loaded = Rig.load(rig)
    if angles_deg is not None:
        if images:
            raise RigError("give images (fixed cameras) or --angles-deg (pan/tilt), not both")
        try:
            pairs = [tuple(float(x) for x in item.split(",")) for item in angles_deg.split(";")]
        except ValueError:
            raise RigError(f"--angles-deg {angles_deg!r} is not THETA,PHI;... numbers") from None
        if any(len(p) != 2 or not all(math.isfinite(x) for x in p) for p in pairs):
            raise RigError("--angles-deg needs one finite THETA,PHI pair per camera")
        rad = [(math.radians(p[0]), math.radians(p[1])) for p in pairs]
        if estimator != "closest-approach":
            raise RigError("--angles-deg measures with closest-approach only")
        _emit(measure_angles(loaded, rad, confidence, method).to_json(), None)
        return
    if not images:
        raise RigError("give one image per camera, or --angles-deg for pan/tilt cameras")
    views: list[np.ndarray[Any, np.dtype[np.uint8]]] = []
    for path in images:
        data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
        image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data is not None else None
        if image is None:
            raise RigError(f"cannot read image {path}")
        views.append(np.asarray(image, dtype=np.uint8))
    _emit(measure_distance(loaded, views, confidence, method, estimator=estimator).to_json(), None)


@app.command()
def deinterlace(
    src: Annotated[Path, typer.Argument(metavar="IN", help="interlaced .y4m or any video")],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="progressive .y4m, twice the rate")],
    method: Annotated[
        str,
        typer.Option(help="motion-adaptive, seed-int, seed-sinc8, lanczos4, linear, line-double"),
    ] = "motion-adaptive",
    field_order: Annotated[
        str | None, typer.Option(help="tff or bff (default: the y4m I flag, else tff)")
    ] = None,
) -> None:
    """Each interlaced frame becomes two progressive frames (bob); prints JSON counts."""
    from shared.vision import y4m
    from shared.vision.deinterlace import DeinterlaceError, Deinterlacer, check_method
    from shared.vision.video import open_video

    check_method(method)
    if field_order not in (None, "tff", "bff"):
        raise DeinterlaceError("--field-order must be tff or bff")
    frames_in = frames_out = 0
    tmp = dst.with_name(dst.name + ".part")
    try:
        with open_video(src) as (header, frames), tmp.open("wb") as fout:
            order = field_order or ("bff" if header.interlacing == "b" else "tff")
            out_header = y4m.progressive_header(header)
            y4m.write_header(fout, out_header)
            engines: list[Deinterlacer] = []

            def write(ready: list[list[y4m.Plane]]) -> None:
                nonlocal frames_out
                for planes in zip(*ready, strict=True):
                    y4m.write_frame(fout, out_header, list(planes))
                    frames_out += 1

            for planes in frames:
                if not engines:
                    engines = [Deinterlacer(method, order) for _ in planes]  # type: ignore[arg-type]
                write([e.push(p) for e, p in zip(engines, planes, strict=True)])
                frames_in += 1
            write([e.flush() for e in engines])
    except BaseException:
        tmp.unlink(missing_ok=True)  # a failed run leaves no partial output behind
        raise
    tmp.replace(dst)  # only a complete output appears under the requested name
    _emit(
        {
            "frames_in": frames_in,
            "frames_out": frames_out,
            "method": method,
            "field_order": order,
        },
        None,
    )


@app.command()
def target(
    out: Annotated[Path, typer.Argument(help="SVG file to write")],
    board: Annotated[str, typer.Option(help="chessboard:COLSxROWS inner corners")] = (
        "chessboard:9x6"
    ),
    square_mm: Annotated[float, typer.Option(help="square size, mm")] = 25.0,
) -> None:
    """Write a printable chessboard at exact millimetres."""
    from shared.vision.calibration import Board
    from shared.vision.target import chessboard_svg

    out.write_text(chessboard_svg(Board.parse(board), square_mm))
