"""`CostMeter`: the cost of the metered grid exchange, counted live from the cycle records (in-memory).

A record's grid power holds until the next record, as `controller.daemon.energy` counts the energy (a step
across a gap counts one nominal period, the last record one period at the stop), priced at the tariff
period of the step's start (`controller.tariff`): so the counters equal the cost that `vrfb-ems kpi`
computes from the same rows. It keeps the totals since the start (/metrics: `CostCollector`) and today's,
by the site's local day (the live page). A record with a missing grid power adds nothing (the same load
and PV with no battery, ``load - pv``, neither). The control loop feeds it through the live page's
`LiveView`; HTTP threads read it under a lock held only to copy a few numbers.

A restart neither loses nor doubles the day's cost: at its first record the meter prices the telemetry
rows of the same local day before it (`CostMeter.resume`, SQLite, read-only), the same rows `vrfb-ems kpi`
prices, so today's cost is that of the whole day's telemetry. The counters on /metrics are this run's
(a Prometheus counter starts again at a restart; ``rate`` and ``increase`` take that into account).
"""

from __future__ import annotations

import datetime as dt
import math
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import structlog
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily, Metric
from prometheus_client.registry import Collector

from controller.daemon.energy import EnergyIntegrator
from controller.tariff import UNPRICED, CodeCache, CostAccumulator, TariffCalendar
from controller.tariff.cost import cost_summary
from controller.telemetry_kpis import step_durations

if TYPE_CHECKING:
    from config.schema import Config
    from controller.daemon.record import CycleRecord

log = structlog.get_logger("vrfb_ems.cost")

NAMESPACE: Final = "vrfb_ems"
DIRECTIONS: Final = ("import", "export")


def _finite(x: float | None) -> bool:
    return x is not None and math.isfinite(x)


class CostMeter:
    """The cost since the start and today's, from the cycle records.

    Parameters
    ----------
    config : Config
        Its ``tariff`` (not None), the site's time zone and the control period.
    telemetry_db : str or Path, optional
        The daemon's telemetry file: today's rows before the first record are priced at that record
        (`resume`); None: today starts with this run.
    """

    def __init__(self, config: Config, telemetry_db: str | Path | None = None) -> None:
        assert config.tariff is not None
        self.calendar = TariffCalendar(config.tariff, config.site.timezone)
        self._zone = config.site.tz
        self._codes = CodeCache(self.calendar)
        self._steps = EnergyIntegrator(config.setpoints.control_period_s)
        self._lock = threading.Lock()
        self._total = CostAccumulator(self.calendar)
        self._day: tuple[dt.date, CostAccumulator] | None = None
        self._held: tuple[float, float | None, float | None] | None = None  # t_utc, grid, load - pv
        self._now: tuple[int, float] | None = None  # the code in force, at the latest record
        self._resume_from = None if telemetry_db is None else Path(telemetry_db)
        self._held_resumed = False  # the held record is an earlier run's: its step is today's, not this run's

    def apply_config(self, config: Config) -> None:
        """A live edit: the control period (the step counted across a gap). The tariff needs a restart."""
        self._steps.period_s = config.setpoints.control_period_s

    def cycle(self, record: CycleRecord) -> None:
        """Take one record: the step the previous record began ends here."""
        if self._resume_from is not None:
            db, self._resume_from = self._resume_from, None
            self.resume(db, record.t_utc)
        held = self._held
        if held is not None:
            self._count(held, self._steps.step_s(held[0], record.t_utc), total=not self._held_resumed)
            self._held_resumed = False
        net = None
        if _finite(record.load_w) and _finite(record.pv_w):
            net = float(record.load_w) - float(record.pv_w)  # type: ignore[arg-type]  # finite: checked
        self._held = (record.t_utc, record.grid_w, net)
        code = self._codes.code(record.t_utc)
        with self._lock:
            self._now = (code, record.t_utc)

    def resume(self, db: str | Path, before_utc: float) -> int:
        """Today's cost so far from the telemetry rows of the local day of `before_utc` that precede it
        (an earlier run's), each row's step as `vrfb-ems kpi` counts it; the last row's step ends at the
        next record. The number of rows; 0 with none or no readable file (logged: ``cost_resume_failed``),
        and today then starts with this run."""
        from controller.daemon.telemetry import read_cycles
        from controller.daemon.telemetry.db import TelemetryError

        date = dt.datetime.fromtimestamp(before_utc, dt.UTC).astimezone(self._zone).date()
        midnight = dt.datetime.combine(date, dt.time(0), tzinfo=self._zone).timestamp()
        try:
            rows = read_cycles(db, midnight, before_utc, columns=("grid_w", "load_w", "pv_w"))
        except (TelemetryError, sqlite3.Error, OSError, ValueError) as exc:
            if Path(db).exists():
                log.warning(
                    "cost_resume_failed", db=str(db), error=str(exc), detail="today's cost starts now"
                )
            return 0
        t = rows["t_utc"]
        if t.size == 0:
            return 0
        dt_s, _, _ = step_durations(t, self._steps.period_s)  # as `vrfb-ems kpi` integrates them
        net = rows["load_w"] - rows["pv_w"]
        acc = CostAccumulator(self.calendar)
        acc.add(t[:-1], rows["grid_w"][:-1], dt_s[:-1], no_battery_w=net[:-1])
        last_grid, last_net = float(rows["grid_w"][-1]), float(net[-1])
        with self._lock:
            self._day = (date, acc)
        self._held = (float(t[-1]), last_grid if math.isfinite(last_grid) else None,
                      last_net if math.isfinite(last_net) else None)  # fmt: skip
        self._held_resumed = True
        log.info("cost_resumed", db=str(db), rows=int(t.size), day=date.isoformat())
        return int(t.size)

    def finish(self) -> None:
        """The run ends: the last record's step, one nominal period."""
        held, self._held = self._held, None
        if held is not None:
            self._count(held, self._steps.period_s)

    def _count(
        self, held: tuple[float, float | None, float | None], seconds: float, total: bool = True
    ) -> None:
        t_utc, grid, net = held
        code = self._codes.code(t_utc)
        date = dt.datetime.fromtimestamp(t_utc, dt.UTC).astimezone(self._zone).date()
        with self._lock:
            if self._day is None or self._day[0] != date:
                self._day = (date, CostAccumulator(self.calendar))
            for acc in (self._total, self._day[1]) if total else (self._day[1],):
                acc.add_step(code, grid, seconds, net)

    # -- the readers' side (HTTP threads)

    def totals(self) -> dict[str, dict[str, tuple[float, float]]]:
        """Per period and direction, the cost since the start and with no battery [EUR]."""
        with self._lock:
            eur = self._total.eur_by_code()
        out: dict[str, dict[str, tuple[float, float]]] = {}
        for code, (_, period) in enumerate(self.calendar.codes):
            e = out.setdefault(period, {d: (0.0, 0.0) for d in DIRECTIONS})
            for d in DIRECTIONS:
                cost, nb = e[d]
                e[d] = (cost + float(eur[f"{d}_eur"][code]), nb + float(eur[f"nb_{d}_eur"][code]))
        return out

    def price_now(self) -> tuple[str | None, float, float]:
        """(period, import, export price [EUR/kWh]) at the latest record; (None, NaN, NaN) before one or
        before the tariff's first schedule."""
        with self._lock:
            now = self._now
        if now is None or now[0] == UNPRICED:
            return None, math.nan, math.nan
        code = now[0]
        period = self.calendar.period_of([code])[0]
        return period, float(self.calendar.import_price[code]), float(self.calendar.export_price[code])

    def today(self) -> dict[str, Any]:
        """Today's cost so far (the local day of the latest step counted), JSON-ready, rounded to 0.1 cent
        of a euro (EUR 0.0001)."""
        with self._lock:
            day = self._day
            result = None if day is None else day[1].result()
        period, imp, exp = self.price_now()
        doc: dict[str, Any] = {
            "tariff": self.calendar.tariff.name,
            "currency": self.calendar.tariff.currency,
            "day": None if day is None else day[0].isoformat(),
            "period_now": period,
            "import_price_now": None if math.isnan(imp) else imp,
            "export_price_now": None if math.isnan(exp) else exp,
        }
        if result is not None:
            doc.update(cost_summary(result))
        return doc


class CostCollector(Collector):
    """The meter on /metrics, read at scrape time: ``vrfb_ems_cost_eur_total{period,direction}`` (import
    cost and export revenue, both >= 0), the same with no battery, and the prices in force."""

    def __init__(self, meter: CostMeter) -> None:
        self._meter = meter

    def collect(self) -> Iterator[Metric]:
        totals = self._meter.totals()
        cost = CounterMetricFamily(
            f"{NAMESPACE}_cost_eur",
            "energy cost of the metered grid exchange under the configured tariff, by tariff period: "
            "direction import = what the import cost, export = what the export earned [EUR]; the energy "
            "cost is import - export",
            labels=["period", "direction"],
        )
        none = CounterMetricFamily(
            f"{NAMESPACE}_cost_no_battery_eur",
            "the same for the same load and PV with no battery (load - pv) [EUR]",
            labels=["period", "direction"],
        )
        for name, by in totals.items():
            for d in DIRECTIONS:
                cost.add_metric([name, d], by[d][0])
                none.add_metric([name, d], by[d][1])
        yield cost
        yield none
        period, imp, exp = self._meter.price_now()
        price = GaugeMetricFamily(
            f"{NAMESPACE}_tariff_price_eur_per_kwh",
            "the tariff's price in force at the latest cycle [EUR/kWh]; NaN before one",
            labels=["direction"],
        )
        price.add_metric(["import"], imp)
        price.add_metric(["export"], exp)
        yield price
        active = GaugeMetricFamily(
            f"{NAMESPACE}_tariff_period",
            "1 for the tariff period in force at the latest cycle",
            labels=["period"],
        )
        for name in self._meter.calendar.period_names:
            active.add_metric([name], 1.0 if name == period else 0.0)
        yield active
