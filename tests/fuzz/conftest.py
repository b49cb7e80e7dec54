"""The Hypothesis profile of the fuzz tests: fixed seeds, a bounded number of cases.

``derandomize`` makes every run draw the same cases (a failure reproduces, CI is
stable); ``TRISCAN_FUZZ_EXAMPLES`` sets the cases per test (default 40; the
longer run in ``bench/bench_fuzz.py`` sets thousands and, with
``TRISCAN_FUZZ_SEED``, other seeds).
"""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

_SEED = os.environ.get("TRISCAN_FUZZ_SEED")
settings.register_profile(
    "triscan-fuzz",
    max_examples=int(os.environ.get("TRISCAN_FUZZ_EXAMPLES", "40")),
    derandomize=_SEED is None,
    deadline=None,  # file readers touch the disk: their time is not the property
    database=None,  # nothing written into the checkout
    print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.function_scoped_fixture],
)
settings.load_profile("triscan-fuzz")
