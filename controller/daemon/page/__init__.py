"""The live page at / of the daemon's HTTP endpoint, and the state `vrfb-ems status` reads.

- `view`: `LiveView`, the control loop's sink that keeps the state in force (latest cycle, devices, the
  night-charge decision in force, the configuration in force);
- `curves`: `DayCurves`, today's curves from the telemetry, downsampled in SQLite and cached;
- `routes`: `PageRoutes`, the page's paths (``/``, ``/api/now``, ``/api/today``, ``/api/config``,
  ``/api/status``) for `controller.daemon.metrics.server`;
- ``static/``: the page (HTML, CSS, JavaScript; no build step, no third-party code).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from controller.daemon.page.curves import MAX_POINTS, CurvesBusy, DayCurves
from controller.daemon.page.routes import PageRoutes, Response
from controller.daemon.page.view import Decisions, LiveView, PlanSummary

if TYPE_CHECKING:
    from config.schema import Config
    from controller.daemon.metrics import Health, Metrics

__all__ = ["MAX_POINTS", "CurvesBusy", "DayCurves", "LiveView", "Page", "PageRoutes", "Response", "make_page"]


@dataclass(frozen=True)
class Page:
    """The live page's parts: the loop's sink (`view`), the curves, the routes for the HTTP endpoint."""

    view: LiveView
    curves: DayCurves
    routes: PageRoutes

    def apply_config(self, config: Config) -> None:
        self.view.apply_config(config)
        self.curves.apply_config(config)

    def close(self) -> None:
        self.curves.close()


def make_page(config: Config, telemetry_db: str | Path, decisions: Decisions, metrics: Metrics,
              health: Health, config_path: str | None = None,
              plan: PlanSummary | None = None) -> Page:  # fmt: skip
    """The page of a daemon: the decision in force goes to the metrics' forecast gauges too, and the cost
    under the configured tariff (`controller.daemon.cost`) to /metrics; `plan`: scm-rr-plan's plans
    (`controller.daemon.plan.PlanService`)."""
    cost = None
    if config.tariff is not None:
        from controller.daemon.cost import CostMeter

        cost = CostMeter(config, telemetry_db)
        metrics.bind_cost(cost)
    view = LiveView(config, decisions, on_forecast=metrics.set_forecast, config_path=config_path, cost=cost,
                    plan=plan)  # fmt: skip
    curves = DayCurves(telemetry_db, config)
    return Page(view, curves, PageRoutes(view, curves, health))
