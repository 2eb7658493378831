"""``replay://`` at any speed delivers the same samples for the same span of file time
(issue 20, item 12): ``speed=100 --duration 5`` kept 3,400 samples once and 2,400 the next,
``speed=1e6 --duration 1`` kept none."""

from __future__ import annotations

import numpy as np
import pytest

from softlab.store import SessionReader

from .conftest import REPLAYS

SOURCE = REPLAYS / "sperling-arm-pull.h5"


def _seq(cli, tmp_path, query: str, duration: str) -> np.ndarray:
    out = tmp_path / f"r-{abs(hash(query))}-{duration}.h5"
    result = cli("record", "-d", f"replay://{SOURCE}?{query}", "--duration", duration, "-o", out,
                 "--force")
    assert result.code == 0, result
    with SessionReader(out) as r:
        return r.stream(columns=["seq"])["seq"]


@pytest.mark.parametrize("query, duration", [("speed=1e6", "1"), ("speed=100", "3"),
                                             ("speed=1", "0.5")])
def test_any_speed_keeps_the_samples_of_the_same_span_of_file_time(cli, tmp_path, query,
                                                                   duration):
    with SessionReader(SOURCE) as r:
        recorded = r.stream(columns=["seq", "host_time"])
    reference = _seq(cli, tmp_path, "clock=virtual", duration)
    # The reference itself: every recorded sample that arrived in that span of file time.
    np.testing.assert_array_equal(reference,
                                  recorded["seq"][recorded["host_time"] <= float(duration)])
    assert len(reference) >= 50
    for _ in range(2):  # and the same twice
        np.testing.assert_array_equal(_seq(cli, tmp_path, query, duration), reference)
