"""Every definition of a ramp violation on one series (`controller.ramps.series`): on a series counted by
hand, against a plain count written here, whole and in chunks."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from controller import ramps

# 20 s steps and a 60 s window: three samples a window; 10 %/min of 1000 W is 100 W over a window and
# 33.3 W between two samples.
DT, PN, LIMIT = 20.0, 1000.0, 10.0


def by_hand_series() -> np.ndarray:
    """A 330 W step up at sample 7 and down at 15, then a two-sample pulse at 30-31 (40 samples)."""
    return np.array([0.0] * 7 + [330.0] * 8 + [0.0] * 9 + [0.0] * 6 + [330.0] * 2 + [0.0] * 8)


# Counted by hand:
# - per sample: the steps at 7, 15, 30 and 32: 4.
# - sliding window, |x(t) - x(t - 3)| >= 100: samples 7, 8, 9 and 15, 16, 17 (each step straddled three
#   times), 30, 31 (the pulse against 0) and 33, 34 (0 against the pulse): 10 samples. Events: 7-9, then
#   15-17 (6 samples after 9: a window apart, a new event), then 30-34 (gaps of 1 and 2 samples, under a
#   window: one event): 3.
# - 60 s averages from sample 0: 0, 0, 220, 330, 330, 0, 0, 0, 0, 0, 220, 0, 0 (sample 39 left over):
#   differences 220, 110, -330, 220, -220 reach 100 W: 5.
# - from sample 1: 0, 0, 330, 330, 220, 0, 0, 0, 0, 110, 110, 0, 0: 330, -110, -220, 110, -110: 5.
# - from sample 2: 0, 110, 330, 330, 110, 0, 0, 0, 0, 220, 0, 0: 110, 220, -220, -110, 220, -220: 6, the worst.
# - the largest step: 330 W.
BY_HAND = ramps.SeriesRamps(
    per_sample=4, interval_average=5, interval_average_worst=6, sliding_window=10, sliding_events=3,
    largest_step_w=330.0, window_s=60.0,
)  # fmt: skip


def test_every_definition_of_a_series_counted_by_hand() -> None:
    assert ramps.series_ramps(by_hand_series(), DT, PN, LIMIT) == BY_HAND


def test_a_series_cut_into_chunks_anywhere_gives_the_same_counts() -> None:
    x = by_hand_series()
    cuts_tried = [[c] for c in range(1, x.size)] + [list(range(1, x.size))] + [[2, 3, 9, 30, 31, 38]]
    for cuts in cuts_tried:
        counter = ramps.SeriesCounter(DT, PN, LIMIT)
        masks = [counter.add(x[a:b]) for a, b in itertools.pairwise([0, *cuts, x.size])]
        assert counter.counts() == BY_HAND, cuts
        sliding = np.concatenate([m.sliding_window for m in masks])
        assert np.flatnonzero(sliding).tolist() == [7, 8, 9, 15, 16, 17, 30, 31, 33, 34], cuts
        assert np.flatnonzero(np.concatenate([m.per_sample for m in masks])).tolist() == [7, 15, 30, 32]


def test_a_change_of_exactly_the_limit_violates() -> None:
    x = np.array([0.0, 0.0, 0.0, 100.0, 100.0, 100.0])  # 100 W in 60 s: exactly 10 %/min of 1000 W
    got = ramps.series_ramps(x, DT, PN, LIMIT)
    assert (got.sliding_window, got.sliding_events) == (3, 1)
    assert ramps.series_ramps(x * 0.999, DT, PN, LIMIT).sliding_window == 0


def test_missing_samples_never_violate_and_do_not_count_as_steps() -> None:
    x = by_hand_series()
    x[7] = np.nan  # the step now shows at 8; sample 7 compares with nothing
    got = ramps.series_ramps(x, DT, PN, LIMIT)
    assert got.largest_step_w == 330.0
    assert got.per_sample == 3  # 7 (NaN) and 8 (against NaN) compare nothing: the step up is lost
    assert got.sliding_window == 9  # 7 is missing; 8 and 9 still see 0 W a window earlier
    empty = ramps.series_ramps(np.full(5, np.nan), DT, PN, LIMIT)
    assert empty.largest_step_w is None and empty.per_sample == empty.sliding_window == 0


def plain_counts(x: list[float], lag: int, limit_w: float, step_limit_w: float) -> ramps.SeriesRamps:
    """Every definition, counted the long way: lists, loops and sums."""
    per_sample = sum(1 for a, b in itertools.pairwise(x) if abs(b - a) >= step_limit_w)
    bad = [t for t in range(lag, len(x)) if abs(x[t] - x[t - lag]) >= limit_w]
    events = sum(1 for i, t in enumerate(bad) if i == 0 or t - bad[i - 1] >= lag)
    per_start = []
    for k in range(lag):
        means = [sum(x[s : s + lag]) / lag for s in range(k, len(x) - lag + 1, lag)]
        per_start.append(sum(1 for a, b in itertools.pairwise(means) if abs(b - a) >= limit_w))
    return ramps.SeriesRamps(
        per_sample=per_sample, interval_average=per_start[0], interval_average_worst=max(per_start),
        sliding_window=len(bad), sliding_events=events,
        largest_step_w=max(abs(b - a) for a, b in itertools.pairwise(x)), window_s=lag * 2.0,
    )  # fmt: skip


@pytest.mark.parametrize("window_s", [60.0, 14.0])
def test_counts_agree_with_a_plain_count_and_with_each_definition(window_s: float) -> None:
    rng = np.random.default_rng(7)
    n, pn = 20_000, 6740.0
    x = (
        np.cumsum(rng.normal(0.0, 12.0, n))
        + np.where(rng.random(n) < 0.01, rng.normal(0, 500, n), 0).cumsum()
    )
    lag = int(window_s / 2.0)
    limit_w, step_w = LIMIT / 100.0 * pn * window_s / 60.0, LIMIT / 100.0 * pn * 2.0 / 60.0
    expected = plain_counts(x.tolist(), lag, limit_w, step_w)
    got = ramps.series_ramps(x, 2.0, pn, LIMIT, window_s)
    assert got.largest_step_w == pytest.approx(expected.largest_step_w)
    assert got == ramps.SeriesRamps(**{**_fields(expected), "largest_step_w": got.largest_step_w})
    assert got.sliding_events < got.sliding_window and got.interval_average_worst > got.interval_average > 10
    # ... and each equals that definition's own count
    for definition, count in (("paper", got.per_sample), ("sliding-window", got.sliding_window),
                              ("interval-average", got.interval_average)):  # fmt: skip
        assert ramps.count_violations(x, 2.0, pn, LIMIT, definition, window_s) == count, definition
    counter = ramps.SeriesCounter(2.0, pn, LIMIT, window_s)
    for a in range(0, n, 997):
        counter.add(x[a : a + 997])
    assert counter.counts() == got


def _fields(s: ramps.SeriesRamps) -> dict[str, object]:
    return {name: getattr(s, name) for name in s.__slots__}


def test_periods_add_up_and_the_counts_read_back() -> None:
    a = ramps.series_ramps(by_hand_series(), DT, PN, LIMIT)
    total = a + ramps.series_ramps(np.zeros(10), DT, PN, LIMIT)
    assert total == a
    assert ramps.SeriesRamps.from_dict(a.as_dict()) == a
    assert a.as_dict()["sliding_window"] == {"samples": 10, "events": 3}
    with pytest.raises(ValueError, match="window"):
        _ = a + ramps.series_ramps(by_hand_series(), DT, PN, LIMIT, window_s=120.0)
