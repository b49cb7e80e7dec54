"""What the fuzz tests share: byte and JSON mutations, and the check of a refusal.

Each fuzz test starts from a valid input (a file triscan wrote, a real session,
a firmware reply), damages it with Hypothesis-drawn mutations and feeds it to
the reader a user or a device reaches.  The reader must either accept it (and
then give something valid) or refuse it with a :class:`~scanner.errors.TriscanError`
whose message is one line naming the file or device; any other exception, a
traceback on the command line or a hang fails the test.

The number of cases comes from the Hypothesis profile (``conftest.py``):
fixed seeds and a few dozen cases each in the default run, many more with
``TRISCAN_FUZZ_EXAMPLES`` (``bench/bench_fuzz.py``).
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hypothesis import strategies as st

from scanner.errors import TriscanError

#: Cases tried per fuzz test in this process, by test name (for bench/bench_fuzz.py).
TRIED: dict[str, int] = {}


def count(name: str) -> None:
    """Count one case of fuzz test ``name``."""
    TRIED[name] = TRIED.get(name, 0) + 1


@st.composite
def mutated(draw: st.DrawFn, data: bytes, max_ops: int = 4) -> bytes:
    """``data`` with 1 to ``max_ops`` random damages: truncation, bit flips, bytes
    inserted, deleted, duplicated or overwritten with random bytes."""
    out = bytearray(data)
    for _ in range(draw(st.integers(1, max_ops))):
        op = draw(st.sampled_from(["truncate", "flip", "insert", "delete", "duplicate",
                                   "overwrite"]))
        n = len(out)
        at = draw(st.integers(0, max(n - 1, 0)))
        if op == "truncate":
            del out[at:]
        elif op == "flip" and n:
            out[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "insert":
            out[at:at] = draw(st.binary(min_size=1, max_size=64))
        elif op == "delete":
            del out[at:at + draw(st.integers(1, 256))]
        elif op == "duplicate":
            size = draw(st.integers(1, 512))
            out[at:at] = out[at:at + size]
        elif op == "overwrite" and n:
            chunk = draw(st.binary(min_size=1, max_size=32))
            out[at:at + len(chunk)] = chunk
    return bytes(out)


#: JSON values that break readers: NaN and infinities, huge numbers, wrong types.
ODD_VALUES = st.one_of(
    st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e308, 2**64, -1, 0, True,
                     None, "", "x" * 10_000, [], {}, [[1, 2], [3]], [math.nan] * 3]),
    st.integers(-2**70, 2**70), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=20), st.lists(st.floats(), max_size=12),
    st.lists(st.lists(st.floats(), max_size=4), max_size=4),
)


def _paths(doc: Any, prefix: tuple = ()) -> list[tuple]:
    """Every key path into a JSON document (dict keys and list indices)."""
    out = [prefix] if prefix else []
    if isinstance(doc, dict):
        for k, v in doc.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(doc, list) and len(doc) <= 16:  # not every element of a long array
        for i, v in enumerate(doc):
            out += _paths(v, (*prefix, i))
    return out


@st.composite
def mutated_json(draw: st.DrawFn, doc: Any, max_ops: int = 3) -> Any:
    """``doc`` with 1 to ``max_ops`` damages at random places: a value replaced by an
    odd one, a key removed, an extra key, a list shortened or lengthened."""
    doc = copy.deepcopy(doc)
    for _ in range(draw(st.integers(1, max_ops))):
        paths = _paths(doc)
        if not paths:
            return draw(ODD_VALUES)
        path = draw(st.sampled_from(paths))
        parent = doc
        for key in path[:-1]:
            parent = parent[key]
        key = path[-1]
        op = draw(st.sampled_from(["replace", "remove", "extra", "resize"]))
        if op == "replace":
            parent[key] = draw(ODD_VALUES)
        elif op == "remove":
            del parent[key]
        elif op == "extra" and isinstance(parent, dict):
            parent[draw(st.text(min_size=1, max_size=8))] = draw(ODD_VALUES)
        elif op == "resize" and isinstance(parent[key], list):
            value = parent[key]
            parent[key] = value[:-1] if value and draw(st.booleans()) else value + value[:1]
        else:
            parent[key] = draw(ODD_VALUES)
    return doc


def dumps(doc: Any) -> str:
    """JSON text, NaN and infinities included (as Python writes them)."""
    return json.dumps(doc, allow_nan=True)


def refused_or_valid(call: Callable[[], Any], needle: str,
                     valid: Callable[[Any], None] | None = None) -> TriscanError | None:
    """Run ``call``: a :class:`TriscanError` must be one line holding ``needle``; a
    result must pass ``valid``.  Any other exception propagates (the test fails).

    Returns
    -------
    TriscanError or None
        The refusal, or None when the input was accepted.
    """
    try:
        result = call()
    except TriscanError as exc:
        message = str(exc)
        assert "\n" not in message, f"a multi-line error: {message!r}"
        assert needle in message, f"the error does not name {needle!r}: {message!r}"
        return exc
    if valid is not None:
        valid(result)
    return None


def run_cli(*argv: str) -> tuple[int, str]:
    """``triscan ARGV`` in this process: the exit status and what went to stderr.

    A traceback (an exception escaping ``main``) fails the calling test, as it
    would show on a user's terminal.
    """
    from scanner.cli.main import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = main(list(argv))
    return code, err.getvalue()


def assert_cli_refused(code: int, stderr: str, needle: str,
                       outputs: tuple[Path, ...] = ()) -> None:
    """A non-zero exit with one ``triscan: error:`` line naming ``needle``, and none of
    ``outputs`` written (not even in part)."""
    errors = [ln for ln in stderr.splitlines() if ln.startswith("triscan: error:")]
    assert code != 0 and len(errors) == 1, stderr
    assert needle in errors[0], errors[0]
    for out in outputs:
        assert not out.exists(), f"{out} was written although the command failed"
