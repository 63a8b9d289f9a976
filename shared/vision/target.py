"""Printable calibration targets at exact millimetres (SVG: print at 100 %, no scaling)."""

from __future__ import annotations

from shared.vision.calibration import Board, CalibrationError

MARGIN_MM = 10.0


def chessboard_svg(board: Board, square_mm: float) -> str:
    """An SVG chessboard whose *inner* corners are ``board.cols`` x ``board.rows``.

    The page is sized in mm (``width="...mm"``), so printers keep the scale; the squares are
    ``square_mm`` wide. Measure one square on the print before trusting it.
    """
    if board.kind != "chessboard":
        raise CalibrationError("only chessboard targets are generated")
    if not square_mm > 0:
        raise CalibrationError("the square size must be positive (mm)")
    nx, ny = board.cols + 1, board.rows + 1
    width = nx * square_mm + 2 * MARGIN_MM
    height = ny * square_mm + 2 * MARGIN_MM
    squares = [
        f'<rect x="{MARGIN_MM + i * square_mm:g}" y="{MARGIN_MM + j * square_mm:g}" '
        f'width="{square_mm:g}" height="{square_mm:g}"/>'
        for j in range(ny)
        for i in range(nx)
        if (i + j) % 2 == 0
    ]
    return (
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:g}mm" height="{height:g}mm" '
        f'viewBox="0 0 {width:g} {height:g}">\n'
        f"<title>chessboard {board.cols}x{board.rows} inner corners, {square_mm:g} mm</title>\n"
        f'<rect width="{width:g}" height="{height:g}" fill="white"/>\n<g fill="black">\n'
        + "\n".join(squares)
        + "\n</g>\n</svg>\n"
    )
