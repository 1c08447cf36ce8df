"""The planner's efficiency curve: its default points against the VRFB model, and its LP segments."""

from __future__ import annotations

import numpy as np
import pytest

from controller.planner import REFERENCE_SITE_CURVE, EfficiencyCurve, PlanError
from simulator.planner_curve import curve_from_model
from simulator.vrfb import VrfbParams


def test_the_default_curve_is_the_vrfb_model_s() -> None:
    model = curve_from_model(VrfbParams())
    ref = REFERENCE_SITE_CURVE
    assert model.charge_w == ref.charge_w and model.discharge_w == ref.discharge_w
    np.testing.assert_allclose(model.charge_efficiency, ref.charge_efficiency, atol=5e-4)
    np.testing.assert_allclose(model.discharge_efficiency, ref.discharge_efficiency, atol=5e-4)


def test_the_ac_round_trip_is_the_vrfb_s() -> None:
    # the figure: an AC round trip of ~58-63 %, standby apart
    assert 0.58 <= REFERENCE_SITE_CURVE.best_round_trip() <= 0.63


@pytest.mark.parametrize("limit_w", [800.0, 2500.0, 5000.0, 7000.0])
def test_segments_cover_the_limit_with_falling_efficiency(limit_w: float) -> None:
    for segs in (
        REFERENCE_SITE_CURVE.charge_segments(limit_w),
        REFERENCE_SITE_CURVE.discharge_segments(limit_w),
    ):
        assert segs.power_max_w == pytest.approx(limit_w)
        assert (segs.width_w > 0).all()
        assert (np.diff(segs.efficiency) <= 1e-12).all()  # concave gain: the LP fills in order
        assert (segs.efficiency > 0).all() and (segs.efficiency <= 1).all()


def test_the_hull_is_on_or_above_every_point() -> None:
    c = REFERENCE_SITE_CURVE
    segs = c.charge_segments(5000.0)
    p = np.concatenate([[0.0], np.cumsum(segs.width_w)])
    gain = np.concatenate([[0.0], np.cumsum(segs.width_w * segs.efficiency)])
    for w, eta in zip(c.charge_w, c.charge_efficiency, strict=True):
        assert np.interp(w, p, gain) >= w * eta - 1e-9
    # the most efficient power is a vertex: its efficiency is the first segment's
    assert segs.efficiency[0] == pytest.approx(max(c.charge_efficiency))
    d = c.discharge_segments(5000.0)
    assert d.efficiency[0] == pytest.approx(max(c.discharge_efficiency))


@pytest.mark.parametrize(
    ("kwargs", "says"),
    [
        ({"charge_w": (), "charge_efficiency": ()}, "non-zero lengths"),
        ({"charge_w": (100.0, 50.0)}, "increasing"),
        ({"discharge_efficiency": (0.5, float("nan"))}, "finite"),
        ({"discharge_efficiency": (0.5, 1.2)}, "<= 1"),
        ({"charge_efficiency": (-0.1, -0.2)}, "positive efficiency"),
    ],
)
def test_a_bad_curve_is_refused_in_one_line(kwargs: dict[str, tuple[float, ...]], says: str) -> None:
    base: dict[str, tuple[float, ...]] = {
        "charge_w": (1000.0, 2000.0),
        "charge_efficiency": (0.6, 0.65),
        "discharge_w": (1000.0, 2000.0),
        "discharge_efficiency": (0.85, 0.84),
    }
    with pytest.raises(PlanError, match=says) as exc:
        EfficiencyCurve(**{**base, **kwargs})
    assert "\n" not in str(exc.value)
