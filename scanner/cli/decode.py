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
    dec.add_argument("--gamma", default="auto", metavar="auto|phase|flats|none|VALUE",
                     help="with --sequence: compensate the projector gamma of phase-shift "
                          "fringes; auto (default) estimates it from the capture and "
                          "compensates it where it distorts the phase, phase / flats force that "
                          "estimate, none turns it off, a number gives the gamma")
    dec.add_argument("--out", type=Path, default=Path("maps.npz"), metavar="FILE.npz",
                     help="maps to write (proj_x, proj_y, mask); a PNG beside it "
                          "(default: maps.npz)")
    dec.set_defaults(func=cmd_decode)



def _gamma_option(text: str) -> float | str | None:
    """``--gamma``: a method name, ``none`` or a number."""
    from scanner.errors import InputError

    word = text.strip().lower()
    if word == "none":
        return None
    if word in ("auto", "phase", "flats"):
        return word
    try:
        return float(word)
    except ValueError:
        raise InputError(f"--gamma must be auto, phase, flats, none or a number, got "
                         f"{text!r}") from None


def cmd_decode(args: argparse.Namespace) -> int:
    """``triscan decode CAPTURE_DIR --projector-size WxH``."""
    from scanner.errors import InputError
    from scanner.io.capture import decode_folder, read_capture, write_maps
    from scanner.processing.structured.generic import decode_sequence_gamma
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
    gamma = _gamma_option(args.gamma)
    t0 = time.perf_counter()
    extra = ""
    if sequence is not None:
        images = read_capture(args.folder, sequence, pattern=args.frames)
        result, est = decode_sequence_gamma(images, sequence, gamma=gamma)
        write_maps(result, out, out.with_suffix(".png"))
        if any(r.kind == "phase" for r in sequence.roles()):
            extra = "; " + (f"{est.describe()} compensated" if est.ok else est.describe())
    else:
        if args.gamma != "auto":
            raise InputError("--gamma goes with --sequence (phase-shift fringes)")
        result = decode_folder(args.folder, args.projector_size, centred=args.centred,
                               out=out, pattern=args.frames)
    say(f"{args.folder}: {result.summary()}{extra}; maps written to {out} and "
        f"{out.with_suffix('.png')}; {time.perf_counter() - t0:.1f} s")
    return 0
