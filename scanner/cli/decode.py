"""``triscan decode``: a Gray-code capture folder turned into projector maps."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.common import check_output, resolution, say

__all__ = ["add_parser", "cmd_decode"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``decode`` to the top-level subparsers."""
    dec = sub.add_parser("decode", help="decode a Gray-code capture folder into projector maps")
    dec.add_argument("folder", type=Path, metavar="CAPTURE_DIR",
                     help="frames in OpenCV GrayCodePattern order, then white, then black")
    dec.add_argument("--projector-size", type=resolution, required=True, metavar="WxH",
                     help="projector resolution, e.g. 1024x768")
    dec.add_argument("--centred", action="store_true",
                     help="the patterns used centred codes (not OpenCV's)")
    dec.add_argument("--out", type=Path, default=Path("maps.npz"), metavar="FILE.npz",
                     help="maps to write (proj_x, proj_y, mask); a PNG beside it "
                          "(default: maps.npz)")
    dec.set_defaults(func=cmd_decode)



def cmd_decode(args: argparse.Namespace) -> int:
    """``triscan decode CAPTURE_DIR --projector-size WxH``."""
    from scanner.io.capture import decode_folder

    out = check_output(args.out, ".npz", "the maps are written as .npz")
    t0 = time.perf_counter()
    result = decode_folder(args.folder, args.projector_size, centred=args.centred, out=out)
    say(f"{args.folder}: {result.summary()}; maps written to {out} and "
        f"{out.with_suffix('.png')}; {time.perf_counter() - t0:.1f} s")
    return 0
