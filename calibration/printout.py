"""A printable calibration board: a PDF (or PNG) at exact scale, with a ruler to check it.

Printers scale pages "to fit" unless told not to, and a board printed 3 %
small scales the whole calibration by 3 % without any residual showing it.  So
the page carries a 100 mm ruler and says to measure it, and the square size
to type as ``--board``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calibration.board import BoardSpec
from scanner.errors import InputError

__all__ = ["PAGES_MM", "write_board"]

#: Paper sizes (width, height) in millimetres, portrait.
PAGES_MM = {"a4": (210.0, 297.0), "letter": (215.9, 279.4), "a3": (297.0, 420.0)}
_DPI = 600
_MARGIN_MM = 10.0  # white around the squares: detectors need a quiet border


def write_board(spec: BoardSpec, path: str | Path, page: str = "a4") -> tuple[float, float]:
    """Write ``spec`` as a printable page.

    Parameters
    ----------
    spec : BoardSpec
        The board (chessboard or ChArUco) at its real square size.
    path : str or Path
        ``.pdf`` (vector page of the chosen paper size) or ``.png`` (600 dpi,
        the board and its margin only, with the resolution recorded in the file).
    page : str
        ``a4``, ``letter`` or ``a3`` (PDF only); the board turns landscape if
        it fits better so.

    Returns
    -------
    (float, float)
        Printed board size (width, height), millimetres, margin included.

    Raises
    ------
    InputError
        For an unknown page, a board larger than the page, or a path that
        cannot be written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".pdf", ".png"):
        raise InputError(f"--out {path}: the board is written as .pdf or .png")
    if page not in PAGES_MM:
        raise InputError(f"--page {page}: use one of {', '.join(PAGES_MM)}")
    ppm = _DPI / 25.4
    image, _ = spec.pattern_image(ppm, margin_mm=_MARGIN_MM)
    h_mm, w_mm = image.shape[0] / ppm, image.shape[1] / ppm
    try:
        if suffix == ".png":
            plt.imsave(path, image, cmap="gray", vmin=0, vmax=255, dpi=_DPI)
            return w_mm, h_mm
        pw, ph = PAGES_MM[page]
        if (w_mm > h_mm) != (pw > ph):
            pw, ph = ph, pw
        if w_mm > pw - 10 or h_mm > ph - 40:
            raise InputError(f"board {spec} is {w_mm:.0f}x{h_mm:.0f} mm with its margin: too "
                             f"large for {page} ({pw:.0f}x{ph:.0f} mm); use --page a3 or "
                             "smaller squares")
        fig = plt.figure(figsize=(pw / 25.4, ph / 25.4))
        top = 25.0  # mm: the text and ruler go below the board
        ax = fig.add_axes((((pw - w_mm) / 2) / pw, 1 - (top + h_mm) / ph, w_mm / pw, h_mm / ph))
        ax.imshow(image, cmap="gray", vmin=0, vmax=255, interpolation="nearest",
                  extent=(0, w_mm, h_mm, 0))
        ax.set_axis_off()
        ruler_y = 1 - (top + h_mm + 15.0) / ph
        x0 = ((pw - 100.0) / 2) / pw
        line = fig.add_axes((x0, ruler_y, 100.0 / pw, 4.0 / ph))
        line.plot([0, 100], [0, 0], color="black", linewidth=1.2)
        for t in np.arange(0, 101, 10):
            line.plot([t, t], [0, 1.0 if t % 50 else 2.0], color="black", linewidth=0.8)
        line.set_xlim(0, 100)
        line.set_ylim(-0.2, 2.2)
        line.set_axis_off()
        fig.text(0.5, ruler_y - 6.0 / ph, "this line is 100 mm: measure it; print at 100 % "
                 "(no 'fit to page')", ha="center", va="top", fontsize=9)
        fig.text(0.5, ruler_y - 12.0 / ph, f"triscan calibrate --board {spec}", ha="center",
                 va="top", fontsize=10, family="monospace")
        fig.text(0.5, 1 - 10.0 / ph, "glue flat on a rigid board (glass, aluminium, "
                 "foam board); a bent board bends the calibration", ha="center", va="top",
                 fontsize=9)
        fig.savefig(path)
        plt.close(fig)
    except OSError as exc:
        raise InputError(f"--out {path}: cannot write it: {exc.strerror or exc}") from None
    return w_mm, h_mm
