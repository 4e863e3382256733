"""LinkDelay: how late a rover's poses arrive now, over the last one to two windows."""

from __future__ import annotations

from services.core.link_watch import LinkDelay

S = 1_000_000_000


def test_the_largest_recent_lag_is_kept_for_one_to_two_windows_then_forgotten():
    d = LinkDelay(2, window_ns=S)
    assert d.recent_s(0, 0) == 0.0
    d.add(0, 300_000_000, 10 * S + 100)      # a slow spell...
    d.add(0, 20_000_000, 10 * S + 500)
    assert d.recent_s(0, 10 * S + 600) == 0.3 and d.recent_s(1, 10 * S) == 0.0
    d.add(0, 20_000_000, 11 * S + 1)         # next window: the spike is still within reach
    assert d.recent_s(0, 11 * S + 2) == 0.3
    d.add(0, 25_000_000, 12 * S + 1)         # two windows on: gone
    assert d.recent_s(0, 12 * S + 2) == 0.025
    assert d.recent_s(0, 13 * S + 2) == 0.025  # no pose this window: the last window's
    assert d.recent_s(0, 15 * S) == 0.0        # nothing for two windows: nothing known
    d.add(0, 40_000_000, 20 * S)              # a gap of windows: the old bucket is not carried
    assert d.recent_s(0, 20 * S + 1) == 0.04
