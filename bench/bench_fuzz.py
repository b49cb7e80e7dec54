"""The fuzz tests at length: many more cases per input kind, other seeds, and the count.

Run ``python bench/bench_fuzz.py`` from the repository root (``--examples``
cases per test, default 2000; ``--seed`` for other cases than the default
run's fixed ones).  It runs ``tests/fuzz`` in this process with that many
Hypothesis cases and prints, per input kind, how many damaged inputs were
tried, then pytest's verdict: every case must be accepted as valid or refused
with a one-line error naming the file or device (see ``tests/fuzz/fuzzkit.py``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    """Run the fuzz tests with many cases; the exit status is pytest's."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=2000, help="cases per fuzz test")
    ap.add_argument("--seed", type=int, default=None,
                    help="Hypothesis seed (default: the tests' fixed cases)")
    ap.add_argument("-k", default=None, help="only the fuzz tests matching this expression")
    args = ap.parse_args(argv)
    os.environ["TRISCAN_FUZZ_EXAMPLES"] = str(args.examples)
    extra = []
    if args.seed is not None:
        os.environ["TRISCAN_FUZZ_SEED"] = str(args.seed)
        extra = [f"--hypothesis-seed={args.seed}"]
    if args.k:
        extra += ["-k", args.k]
    import pytest

    sys.path.insert(0, str(ROOT / "tests" / "fuzz"))
    import fuzzkit

    t0 = time.perf_counter()
    code = pytest.main(["-q", "-p", "no:cacheprovider", str(ROOT / "tests" / "fuzz"), *extra])
    wall = time.perf_counter() - t0
    print(f"\nfuzz campaign: {args.examples} cases per test, seed "
          f"{'fixed' if args.seed is None else args.seed}, {wall:.0f} s")
    print(f"{'input kind':28s} {'cases tried':>12s}")
    for kind, n in sorted(fuzzkit.TRIED.items()):
        print(f"{kind:28s} {n:12d}")
    print(f"{'total':28s} {sum(fuzzkit.TRIED.values()):12d}")
    print("result:", "every case accepted as valid or refused in one line" if code == 0
          else f"FAILURES (pytest exit status {code})")
    return int(code)


if __name__ == "__main__":
    sys.exit(main())
