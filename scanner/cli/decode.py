"""``triscan decode``: a Gray-code capture folder turned into projector maps."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from scanner.cli.common import check_output, resolution, say

__all__ = ["add_parser", "cmd_decode"]


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add ``decode`` to the top-level subparsers."""
    dec = sub.add_parser("decode", help="decode a structured-light capture folder into "
                                        "projector maps")
    dec.add_argument("folder", type=Path, metavar="CAPTURE_DIR",
                     help="the frames, in name order (numbers compared as numbers); without "
                          "--sequence: OpenCV GrayCodePattern order, then white, then black")
    dec.add_argument("--sequence", metavar="NAME|FILE.json",
                     help="what each frame shows: a preset (opencv-graycode, slstudio-gray, "
                          "slstudio-2x3, slstudio-calibration, kamino410) or a pattern-sequence "
                          "file (see scanner/processing/structured/sequence.py)")
    dec.add_argument("--frames", default="*", metavar="GLOB",
                     help="only the files matching this, e.g. 'pat*.png' (default: every image)")
    dec.add_argument("--projector-size", type=resolution, metavar="WxH",
                     help="projector resolution, e.g. 1024x768 (needed without --sequence; "
                          "with a preset, default its rig's)")
    dec.add_argument("--centred", action="store_true",
                     help="the patterns used centred codes (not OpenCV's)")
    dec.add_argument("--out", type=Path, default=Path("maps.npz"), metavar="FILE.npz",
                     help="maps to write (proj_x, proj_y, mask); a PNG beside it "
                          "(default: maps.npz)")
    dec.set_defaults(func=cmd_decode)



def cmd_decode(args: argparse.Namespace) -> int:
    """``triscan decode CAPTURE_DIR --projector-size WxH``."""
    from scanner.errors import InputError
    from scanner.io.capture import decode_folder
    from scanner.processing.structured.sequence import PRESETS, load_sequence

    out = check_output(args.out, ".npz", "the maps are written as .npz")
    sequence = None
    if args.sequence is not None:
        if args.centred:
            raise InputError("--centred is for triscan's own Gray code; a --sequence file "
                             "gives the code's offset itself")
        if args.projector_size is not None and args.sequence not in PRESETS:
            raise InputError("--projector-size goes with a preset; a sequence file gives "
                             "its projector size")
        sequence = load_sequence(args.sequence, args.projector_size)
    elif args.projector_size is None:
        raise InputError("--projector-size WxH is needed (or --sequence NAME|FILE)")
    t0 = time.perf_counter()
    result = decode_folder(args.folder, args.projector_size, centred=args.centred, out=out,
                           sequence=sequence, pattern=args.frames)
    say(f"{args.folder}: {result.summary()}; maps written to {out} and "
        f"{out.with_suffix('.png')}; {time.perf_counter() - t0:.1f} s")
    return 0
