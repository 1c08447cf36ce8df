"""What a report is made of: the results of a simulation, strategy name -> an object with the attributes
of `StrategyResult` (``simulator.engine.RunResult`` is one), and the paper's reference figures."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]

STRATEGY_LABELS = {"scm": "SCM", "scm-rr": "SCM+RR", "scm-rr-wf": "SCM+RR+WF"}
RAMP_STRATEGIES = frozenset({"scm-rr", "scm-rr-wf"})
RAMP_METHOD_NAMES = ("limiter", "paper")

# Foles et al., Table 4 (simulated week 1-7 January 2018) [%]
PAPER_TABLE4: dict[str, dict[str, float]] = {
    "scm": {"SCR": 58.6, "SSR": 21.8, "GRF": 57.9, "BCR": 38.7, "EG": 98.8,
            "FGU": 57.2, "TGU": 0.71, "FBU": 13.2, "TBU": 20.9, "CRR": 0.0},
    "scm-rr": {"SCR": 58.7, "SSR": 22.9, "GRF": 63.3, "BCR": 37.4, "EG": 95.2,
               "FGU": 60.2, "TGU": 3.06, "FBU": 10.8, "TBU": 18.1, "CRR": 85.9},
    "scm-rr-wf": {"SCR": 59.2, "SSR": 21.8, "GRF": 60.8, "BCR": 40.9, "EG": 94.9,
                  "FGU": 57.7, "TGU": 3.09, "FBU": 22.2, "TBU": 32.0, "CRR": 100.0},
}  # fmt: skip
# The paper's "ideal best value" column of Table 4 (drawn in Fig. 8) [%]
IDEAL: dict[str, float] = {"SCR": 100.0, "SSR": 100.0, "GRF": 100.0, "BCR": 50.0, "EG": 100.0,
                           "FGU": 0.0, "TGU": 0.0, "FBU": 100.0, "TBU": 0.0, "CRR": 100.0}  # fmt: skip


class StrategyResult(Protocol):
    """What the report needs of one strategy's simulation (one row per control step)."""

    @property
    def t_utc(self) -> F64: ...  # [s since 1970-01-01 UTC]
    @property
    def pv_w(self) -> F64: ...  # [W]
    @property
    def load_w(self) -> F64: ...  # [W]
    @property
    def grid_w(self) -> F64: ...  # [W], + = import
    @property
    def battery_cmd_w(self) -> F64: ...  # [W], + = discharge
    @property
    def battery_w(self) -> F64: ...  # delivered [W], + = discharge
    @property
    def soc(self) -> F64: ...  # [0..1]
    @property
    def mode(self) -> npt.NDArray[np.int8]: ...  # controller.core.MODE_*
    @property
    def ramp_violation(self) -> npt.NDArray[np.bool_]: ...
    @property
    def ramp_controlled(self) -> npt.NDArray[np.bool_]: ...
    @property
    def kpis(self) -> Mapping[str, Any]: ...  # controller.kpi.compute_kpis
    @property
    def meta(self) -> Mapping[str, Any]: ...  # period, profile and weather sources, ramp definition


Results = Mapping[str, StrategyResult]


class KpiResult(Protocol):
    """What kpis.json, the KPI table and the KPI plot need of a run (a streamed run has no arrays)."""

    @property
    def kpis(self) -> Mapping[str, Any]: ...
    @property
    def meta(self) -> Mapping[str, Any]: ...


KpiResults = Mapping[str, KpiResult]
