"""Tariffs: the period and prices of any instant (`calendar`), and the cost of a grid series (`cost`).

Pure (numpy, and python-holidays for the public holidays); the configuration is `config.tariff`, the
definitions docs/tariffs.md and docs/kpis.md.
"""

from __future__ import annotations

from typing import Any

import numpy.typing as npt

from config.tariff import Tariff
from controller.tariff.calendar import UNPRICED, TariffCalendar
from controller.tariff.cost import CodeCache, CostAccumulator

__all__ = ["UNPRICED", "CodeCache", "CostAccumulator", "TariffCalendar", "cost_of"]


def cost_of(
    tariff: Tariff,
    tz: str,
    t_utc: npt.ArrayLike,
    grid_w: npt.ArrayLike,
    dt_s: float | npt.ArrayLike,
    *,
    no_battery_w: npt.ArrayLike | None = None,
) -> dict[str, Any]:
    """The ``cost`` entry of kpis.json for whole series (`CostAccumulator.result`)."""
    acc = CostAccumulator(TariffCalendar(tariff, tz))
    acc.add(t_utc, grid_w, dt_s, no_battery_w=no_battery_w)
    return acc.result()
