"""Energy-flow decomposition and the key-performance indicators of Foles et al. (Table 2).

Shared by the offline simulator and by the daemon's ``vrfb-ems kpi --db``; numpy only.

Conventions: every power is AC [W] per control step; battery power + = discharge, grid power
+ = import, ``grid = load - pv - battery``; energies are in Wh.

Each step's power is split into seven flows by a fixed priority (``docs/kpis.md``):

- PV serves the load first, then charges the battery, and the rest goes to the grid;
- the battery's discharge serves what is left of the load first, then goes to the grid;
- the grid covers the remaining load and whatever charge the PV did not supply.

A negative PV power (the inverter's consumption at night) is folded into the load; a negative load (only
possible when the load is derived from meters, as noise) is folded into the PV. With these, per step,
``pv + from_grid + from_battery = load + to_grid + to_battery`` holds exactly.

The KPIs are fractions 0..1 computed as the paper prints them, where the paper's own numbers disagree with
its formulas or prose this module follows the formula and ``docs/kpis.md`` says where and why. A ratio
whose denominator is zero is None, never NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from controller.jit import njit
from controller.ramps import RampCounts

FloatArray = npt.NDArray[np.float64]

FLOW_NAMES: tuple[str, ...] = (
    "pv_to_load",
    "pv_to_battery",
    "pv_to_grid",
    "grid_to_load",
    "grid_to_battery",
    "battery_to_load",
    "battery_to_grid",
)
KPI_NAMES: tuple[str, ...] = ("SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU", "CRR")
TOTAL_NAMES: tuple[str, ...] = (
    "E_load",
    "E_pv",
    "E_from_grid",
    "E_to_grid",
    "E_to_battery",
    "E_from_battery",
)

BALANCE_TOLERANCE = 1e-3  # |balance error| / E_load the simulator accepts (0.1 %)
_CHUNK = 1 << 20  # steps per chunk: bounds the temporary memory for a year at 2 s to ~100 MB


class BalanceError(ValueError):
    """The energy balance does not close within the tolerance."""


def _floats(x: npt.ArrayLike, name: str) -> FloatArray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 1:
        raise ValueError(f"{name}: expected a 1-D series, got shape {a.shape}")
    return a


def _effective(pv: FloatArray, load: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(generation, consumption) [W] after folding negative PV into the load and negative load into PV."""
    gen = np.maximum(pv, 0.0) + np.maximum(-load, 0.0)
    use = np.maximum(load, 0.0) + np.maximum(-pv, 0.0)
    return gen, use


def step_totals_w(pv_w: float, load_w: float, battery_w: float) -> dict[str, float]:
    """One step's powers behind the six energy totals of `energy_flows`, for a running count (scalars).

    Parameters
    ----------
    pv_w, load_w, battery_w : float
        One step's AC powers [W], finite (see `step_flows`); battery + = discharge.

    Returns
    -------
    dict of str to float
        `TOTAL_NAMES` -> power [W], all >= 0, with the sign folding of `energy_flows` (negative PV counts as
        load, negative load as PV) and the grid as ``load - pv - battery``: integrated over a period they
        are its ``E_load``, ``E_pv``, ``E_from_grid``, ``E_to_grid``, ``E_to_battery``, ``E_from_battery``.
    """
    gen = max(pv_w, 0.0) + max(-load_w, 0.0)
    use = max(load_w, 0.0) + max(-pv_w, 0.0)
    grid = use - gen - battery_w
    return {
        "E_load": use,
        "E_pv": gen,
        "E_from_grid": max(grid, 0.0),
        "E_to_grid": max(-grid, 0.0),
        "E_to_battery": max(-battery_w, 0.0),
        "E_from_battery": max(battery_w, 0.0),
    }


def step_flows(pv_w: npt.ArrayLike, load_w: npt.ArrayLike, battery_w: npt.ArrayLike) -> dict[str, FloatArray]:
    """Split each step's power into the seven energy flows.

    Parameters
    ----------
    pv_w : array_like
        PV AC power [W]; negative values (night consumption of the inverter) count as load.
    load_w : array_like
        Building load [W]; negative values count as generation.
    battery_w : array_like
        Battery AC power [W], + = discharge, - = charge.

    Returns
    -------
    dict of str to numpy.ndarray
        ``FLOW_NAMES`` -> per-step power [W], all >= 0: ``pv_to_load``, ``pv_to_battery``, ``pv_to_grid``,
        ``grid_to_load``, ``grid_to_battery``, ``battery_to_load``, ``battery_to_grid``. NaN inputs give NaN
        flows. Per step: PV flows sum to the generation, the ``*_to_load`` flows to the consumption,
        ``pv_to_battery + grid_to_battery`` to the charge power and the ``battery_to_*`` flows to the
        discharge power; ``grid_to_* - *_to_grid`` is the grid power ``load - pv - battery``.
    """
    pv = _floats(pv_w, "pv_w")
    load = _floats(load_w, "load_w")
    bat = _floats(battery_w, "battery_w")
    if not (pv.shape == load.shape == bat.shape):
        raise ValueError(f"shape mismatch: pv {pv.shape}, load {load.shape}, battery {bat.shape}")
    gen, use = _effective(pv, load)
    discharge = np.maximum(bat, 0.0)
    charge = np.maximum(-bat, 0.0)
    pv_to_load = np.minimum(gen, use)
    surplus = gen - pv_to_load
    pv_to_battery = np.minimum(surplus, charge)
    deficit = use - pv_to_load
    battery_to_load = np.minimum(discharge, deficit)
    return {
        "pv_to_load": pv_to_load,
        "pv_to_battery": pv_to_battery,
        "pv_to_grid": surplus - pv_to_battery,
        "grid_to_load": deficit - battery_to_load,
        "grid_to_battery": charge - pv_to_battery,
        "battery_to_load": battery_to_load,
        "battery_to_grid": discharge - battery_to_load,
    }


@dataclass(frozen=True, slots=True)
class EnergyFlows:
    """Energy totals and flows over a period [Wh].

    Attributes
    ----------
    e_load_wh, e_pv_wh : float
        Consumption and PV generation (after the sign folding of `step_flows`) [Wh].
    e_from_grid_wh, e_to_grid_wh : float
        Grid import and export [Wh], from the measured grid power if one was given, else from
        ``load - pv - battery``.
    e_to_battery_wh, e_from_battery_wh : float
        Battery charge and discharge, AC side [Wh].
    flows_wh : dict of str to float
        The seven flows of `step_flows` [Wh].
    losses_wh : float or None
        ``E_to_battery - E_from_battery - stored energy change`` [Wh]: what the battery and its inverter
        lost; None when the change of stored energy is not known.
    balance_error : float or None
        ``(E_pv + E_from_grid + E_from_battery - E_load - E_to_grid - E_to_battery) / E_load`` [-];
        None when ``E_load`` is 0.
    steps : int
        Steps summed.
    steps_missing : int
        Steps left out because an input was NaN.
    """

    e_load_wh: float
    e_pv_wh: float
    e_from_grid_wh: float
    e_to_grid_wh: float
    e_to_battery_wh: float
    e_from_battery_wh: float
    flows_wh: dict[str, float]
    losses_wh: float | None
    balance_error: float | None
    steps: int
    steps_missing: int

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready form (the ``"energy_wh"`` entry of kpis.json)."""
        return {
            "E_load": self.e_load_wh,
            "E_pv": self.e_pv_wh,
            "E_from_grid": self.e_from_grid_wh,
            "E_to_grid": self.e_to_grid_wh,
            "E_to_battery": self.e_to_battery_wh,
            "E_from_battery": self.e_from_battery_wh,
            "flows": dict(self.flows_wh),
            "losses_wh": self.losses_wh,
            "balance_error": self.balance_error,
            "steps": self.steps,
            "steps_missing": self.steps_missing,
        }


def energy_flows(
    pv_w: npt.ArrayLike,
    load_w: npt.ArrayLike,
    battery_w: npt.ArrayLike,
    dt_s: float | npt.ArrayLike,
    *,
    grid_w: npt.ArrayLike | None = None,
    stored_energy_change_wh: float | None = None,
) -> EnergyFlows:
    """Integrate the per-step flows and the six energy totals over a period.

    Parameters
    ----------
    pv_w, load_w, battery_w : array_like
        Per-step AC powers [W] (see `step_flows`); battery + = discharge.
    dt_s : float or array_like
        Control step [s], or one duration per step [s] for irregular records.
    grid_w : array_like, optional
        Measured grid power [W], + = import. Given, the grid totals come from it and the balance error
        measures how far the meters disagree; absent, the grid is ``load - pv - battery`` and the balance
        checks the arithmetic.
    stored_energy_change_wh : float, optional
        Stored energy at the end minus at the start [Wh]; gives ``losses_wh``.

    Returns
    -------
    EnergyFlows
        Totals, flows, losses and balance error. Steps where any input is NaN are left out of every sum.

    Notes
    -----
    The totals are summed from the inputs, independently of the flows, so that the balance is a check and
    not an identity of the decomposition. Work proceeds in chunks: a year at 2 s needs ~100 MB.
    """
    pv = _floats(pv_w, "pv_w")
    load = _floats(load_w, "load_w")
    bat = _floats(battery_w, "battery_w")
    grid = None if grid_w is None else _floats(grid_w, "grid_w")
    if not (pv.shape == load.shape == bat.shape) or (grid is not None and grid.shape != pv.shape):
        raise ValueError("pv_w, load_w, battery_w (and grid_w) must have the same length")
    dt = np.asarray(dt_s, dtype=np.float64)
    if dt.ndim == 0:
        if not float(dt) > 0:
            raise ValueError(f"dt_s must be > 0, got {float(dt)}")
    elif dt.shape != pv.shape:
        raise ValueError(f"dt_s must be a scalar or one duration per step, got shape {dt.shape}")

    flows = dict.fromkeys(FLOW_NAMES, 0.0)
    totals = dict.fromkeys(TOTAL_NAMES, 0.0)
    n = pv.size
    used = 0
    for lo in range(0, n, _CHUNK):
        hi = min(lo + _CHUNK, n)
        p, lw, b = pv[lo:hi], load[lo:hi], bat[lo:hi]
        ok = ~(np.isnan(p) | np.isnan(lw) | np.isnan(b))
        g = None
        if grid is not None:
            g = grid[lo:hi]
            ok &= ~np.isnan(g)
        d = dt if dt.ndim == 0 else dt[lo:hi]
        if dt.ndim != 0:
            ok &= ~np.isnan(d)
        if not ok.all():
            p, lw, b = p[ok], lw[ok], b[ok]
            g = None if g is None else g[ok]
            d = d if dt.ndim == 0 else d[ok]
        used += int(p.size)
        hours = d / 3600.0

        def integral(x: FloatArray, hours: FloatArray = hours) -> float:
            return float(np.sum(x * hours))  # [W] x [h] = [Wh]

        for name, x in step_flows(p, lw, b).items():
            flows[name] += integral(x)
        gen, use = _effective(p, lw)
        if g is None:
            g = use - gen - b  # = load - pv - battery
        totals["E_load"] += integral(use)
        totals["E_pv"] += integral(gen)
        totals["E_from_grid"] += integral(np.maximum(g, 0.0))
        totals["E_to_grid"] += integral(np.maximum(-g, 0.0))
        totals["E_to_battery"] += integral(np.maximum(-b, 0.0))
        totals["E_from_battery"] += integral(np.maximum(b, 0.0))

    e_load = totals["E_load"]
    residual = (
        totals["E_pv"]
        + totals["E_from_grid"]
        + totals["E_from_battery"]
        - e_load
        - totals["E_to_grid"]
        - totals["E_to_battery"]
    )
    losses = None
    if stored_energy_change_wh is not None:
        losses = totals["E_to_battery"] - totals["E_from_battery"] - float(stored_energy_change_wh)
    return EnergyFlows(
        e_load_wh=e_load,
        e_pv_wh=totals["E_pv"],
        e_from_grid_wh=totals["E_from_grid"],
        e_to_grid_wh=totals["E_to_grid"],
        e_to_battery_wh=totals["E_to_battery"],
        e_from_battery_wh=totals["E_from_battery"],
        flows_wh=flows,
        losses_wh=losses,
        balance_error=_ratio(residual, e_load),
        steps=used,
        steps_missing=n - used,
    )


def check_balance(flows: EnergyFlows, tolerance: float = BALANCE_TOLERANCE) -> None:
    """Raise `BalanceError` if the energy balance does not close.

    Parameters
    ----------
    flows : EnergyFlows
        Result of `energy_flows`.
    tolerance : float
        Largest accepted ``|balance_error|`` [-], relative to ``E_load``; default 0.1 %.

    Raises
    ------
    BalanceError
        If ``|balance_error| > tolerance``. A period with no load (``balance_error`` None) passes when the
        absolute residual is below ``tolerance`` Wh.
    """
    if flows.balance_error is None:
        residual = (
            flows.e_pv_wh
            + flows.e_from_grid_wh
            + flows.e_from_battery_wh
            - flows.e_to_grid_wh
            - flows.e_to_battery_wh
        )
        if abs(residual) > tolerance:
            raise BalanceError(f"energy balance does not close: residual {residual:.6g} Wh with no load")
        return
    if abs(flows.balance_error) > tolerance:
        raise BalanceError(
            f"energy balance does not close: error {flows.balance_error:.3%} of E_load "
            f"({flows.e_load_wh:.1f} Wh), tolerance {tolerance:.3%}"
        )


def _ratio(num: float, den: float) -> float | None:
    return float(num / den) if den != 0.0 else None


def kpis(flows: EnergyFlows, ramps: RampCounts | None = None) -> dict[str, Any]:
    """The ten KPIs of the paper's Table 2 as fractions, with the energy and ramp details.

    Parameters
    ----------
    flows : EnergyFlows
        Result of `energy_flows`.
    ramps : RampCounts, optional
        Result of `controller.ramps.count_ramps`; absent, CRR is None and ``"ramps"`` is None.

    Returns
    -------
    dict
        ``{"SCR", "SSR", "GRF", "BCR", "EG", "FGU", "TGU", "FBU", "TBU", "CRR", "CRR_commanded"}`` -> float
        in 0..1 (SSR may go below 0 when the grid charges the battery more than the PV covers the load) or
        None on a zero denominator, plus ``"energy_wh"`` (`EnergyFlows.as_dict`) and ``"ramps"``
        (`controller.ramps.RampCounts.as_dict`). JSON-ready.

    Notes
    -----
    - SCR = (PV->load + PV->battery) / E_pv.
    - SSR = 1 - E_from_grid / E_load (one of the paper's two printed forms, with E_Grid read as the
      import; the other, E_PVconsumed / E_load, disagrees with it; Table 4 fits neither).
    - GRF = (E_from_grid + E_to_grid) / E_load, as printed (Table 4 satisfies GRF = FGU + TGU); the prose
      ("energy not exchanged with the grid") contradicts the numbers.
    - BCR = E_to_battery / (E_to_battery + E_from_battery), as the text defines it; Table 4 instead holds
      the discharge share FBU / (FBU + TBU).
    - EG = E_from_grid / (E_from_grid + E_to_grid) (= FGU / GRF).
    - FGU, TGU, FBU, TBU = E_from_grid, E_to_grid, E_from_battery, E_to_battery over E_load.
    - CRR = raw-PV violations at which the grid exchange stayed within the limit / raw-PV violations
      (the outcome); CRR_commanded = the paper's count, violations the core commanded away / raw-PV
      violations (`controller.ramps.RampCounts`).
    """
    e_load = flows.e_load_wh
    e_grid = flows.e_from_grid_wh + flows.e_to_grid_wh
    e_battery = flows.e_to_battery_wh + flows.e_from_battery_wh
    fgu = _ratio(flows.e_from_grid_wh, e_load)
    pv_consumed = flows.flows_wh["pv_to_load"] + flows.flows_wh["pv_to_battery"]
    return {
        "SCR": _ratio(pv_consumed, flows.e_pv_wh),
        "SSR": None if fgu is None else 1.0 - fgu,
        "GRF": _ratio(e_grid, e_load),
        "BCR": _ratio(flows.e_to_battery_wh, e_battery),
        "EG": _ratio(flows.e_from_grid_wh, e_grid),
        "FGU": fgu,
        "TGU": _ratio(flows.e_to_grid_wh, e_load),
        "FBU": _ratio(flows.e_from_battery_wh, e_load),
        "TBU": _ratio(flows.e_to_battery_wh, e_load),
        "CRR": None if ramps is None else ramps.crr,
        "CRR_commanded": None if ramps is None else ramps.crr_commanded,
        "energy_wh": flows.as_dict(),
        "ramps": None if ramps is None else ramps.as_dict(),
    }


def compute_kpis(
    pv_w: npt.ArrayLike,
    load_w: npt.ArrayLike,
    battery_w: npt.ArrayLike,
    dt_s: float | npt.ArrayLike,
    *,
    ramps: RampCounts | None = None,
    grid_w: npt.ArrayLike | None = None,
    stored_energy_change_wh: float | None = None,
) -> dict[str, Any]:
    """`energy_flows` then `kpis`: the kpis.json entry of one strategy.

    Parameters
    ----------
    pv_w, load_w, battery_w : array_like
        Per-step AC powers [W]; battery + = discharge.
    dt_s : float or array_like
        Control step [s], or one duration per step [s].
    ramps : RampCounts, optional
        Ramp counts for the CRR (`controller.ramps.count_ramps`).
    grid_w : array_like, optional
        Measured grid power [W], + = import.
    stored_energy_change_wh : float, optional
        End minus start stored energy [Wh], for the losses.

    Returns
    -------
    dict
        See `kpis`.
    """
    flows = energy_flows(
        pv_w, load_w, battery_w, dt_s, grid_w=grid_w, stored_energy_change_wh=stored_energy_change_wh
    )
    return kpis(flows, ramps)


# --- integrating over consecutive chunks -------------------------------------------------------------------

ACCUMULATED: tuple[str, ...] = FLOW_NAMES + TOTAL_NAMES
"""The columns of `EnergyAccumulator.bucket_energies_wh`: the seven flows, then the six totals."""


RUN_STEPS = 2048
"""`_accumulate` sums at most this many steps plainly before compensating (error <= 2048 ulp)."""


@njit(cache=True, nogil=True)
def _flush(row: int, run: FloatArray, sums: FloatArray, compensation: FloatArray) -> None:
    """Add a run's sums into its bucket with Neumaier's compensation, and clear the run."""
    for i in range(len(run)):
        x = run[i]
        s = sums[row, i]
        t = s + x
        if abs(s) >= abs(x):
            compensation[row, i] += (s - t) + x
        else:
            compensation[row, i] += (x - t) + s
        sums[row, i] = t
        run[i] = 0.0


@njit(cache=True, nogil=True)
def _accumulate(
    pv: FloatArray,
    load: FloatArray,
    battery: FloatArray,
    grid: FloatArray,
    bucket: npt.NDArray[np.int64],
    use_grid: bool,
    use_bucket: bool,
    hours: float,
    sums: FloatArray,
    compensation: FloatArray,
    steps: npt.NDArray[np.int64],
) -> None:
    """`step_flows` and the totals of `energy_flows`, step by step, into per-bucket sums [Wh].

    The steps of a run of one bucket (an hour: 1,800 steps of 2 s; at most `RUN_STEPS`) are summed
    plainly, then each run's sums go into its bucket with Neumaier's compensation: a year of steps adds
    up to the exact sum within about 1e-13 relative, at a fifth of the cost of compensating every step."""
    run = np.zeros(13)
    row = bucket[0] if use_bucket and len(pv) else 0
    length = 0
    for k in range(len(pv)):
        p, lw, b = pv[k], load[k], battery[k]
        g = grid[k] if use_grid else 0.0
        if (use_bucket and bucket[k] != row) or length == RUN_STEPS:
            _flush(row, run, sums, compensation)
            row = bucket[k] if use_bucket else 0
            length = 0
        length += 1
        if p != p or lw != lw or b != b or g != g:
            steps[row, 1] += 1
            continue
        steps[row, 0] += 1
        gen = max(p, 0.0) + max(-lw, 0.0)
        use = max(lw, 0.0) + max(-p, 0.0)
        discharge = max(b, 0.0)
        charge = max(-b, 0.0)
        pv_to_load = min(gen, use)
        surplus = gen - pv_to_load
        pv_to_battery = min(surplus, charge)
        deficit = use - pv_to_load
        battery_to_load = min(discharge, deficit)
        if not use_grid:
            g = use - gen - b
        run[0] += pv_to_load * hours
        run[1] += pv_to_battery * hours
        run[2] += (surplus - pv_to_battery) * hours
        run[3] += (deficit - battery_to_load) * hours
        run[4] += (charge - pv_to_battery) * hours
        run[5] += battery_to_load * hours
        run[6] += (discharge - battery_to_load) * hours
        run[7] += use * hours
        run[8] += gen * hours
        run[9] += max(g, 0.0) * hours
        run[10] += max(-g, 0.0) * hours
        run[11] += charge * hours
        run[12] += discharge * hours
    _flush(row, run, sums, compensation)


class EnergyAccumulator:
    """`energy_flows` over series that arrive in consecutive chunks (one control step `dt_s`).

    One compiled pass per chunk splits each step into the seven flows and the six totals, exactly as
    `step_flows` and `energy_flows` do, and adds them up: plainly within a bucket's run of at most
    `RUN_STEPS` steps, with compensated summation from run to run. The result is the exact sum of the
    steps' energies to within about 1e-13 relative, whatever the chunking (the whole-array
    `energy_flows` agrees with it as closely). Sums can also be kept per bucket
    (an integer per step, e.g. the hour of the period): `bucket_energies_wh`.

    Parameters
    ----------
    dt_s : float
        Control step [s].
    """

    def __init__(self, dt_s: float) -> None:
        if not dt_s > 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s}")
        self.dt_s = float(dt_s)
        self._sums = np.zeros((1, len(ACCUMULATED)))
        self._compensation = np.zeros((1, len(ACCUMULATED)))
        self._steps = np.zeros((1, 2), dtype=np.int64)  # used, missing
        self._grid: bool | None = None

    def add(
        self,
        pv_w: npt.ArrayLike,
        load_w: npt.ArrayLike,
        battery_w: npt.ArrayLike,
        *,
        grid_w: npt.ArrayLike | None = None,
        bucket: npt.ArrayLike | None = None,
    ) -> None:
        """Add the next chunk: per-step powers [W] as for `energy_flows`; `bucket`: an integer >= 0 a step."""
        pv = np.ascontiguousarray(_floats(pv_w, "pv_w"))
        load = np.ascontiguousarray(_floats(load_w, "load_w"))
        bat = np.ascontiguousarray(_floats(battery_w, "battery_w"))
        grid = None if grid_w is None else np.ascontiguousarray(_floats(grid_w, "grid_w"))
        if not (pv.shape == load.shape == bat.shape) or (grid is not None and grid.shape != pv.shape):
            raise ValueError("pv_w, load_w, battery_w (and grid_w) must have the same length")
        if self._grid is None:
            self._grid = grid is not None
        elif self._grid != (grid is not None):
            raise ValueError("give grid_w with every chunk or with none")
        rows = None if bucket is None else np.ascontiguousarray(bucket, dtype=np.int64)
        if rows is not None:
            if rows.shape != pv.shape:
                raise ValueError(f"shape mismatch: pv {pv.shape}, bucket {rows.shape}")
            if rows.size and int(rows.min()) < 0:
                raise ValueError("buckets must be >= 0")
            self._grow(int(rows.max()) + 1 if rows.size else 1)
        _accumulate(
            pv, load, bat, np.zeros(0) if grid is None else grid,
            np.zeros(0, dtype=np.int64) if rows is None else rows,
            grid is not None, rows is not None, self.dt_s / 3600.0,
            self._sums, self._compensation, self._steps,
        )  # fmt: skip

    def _grow(self, size: int) -> None:
        if size > len(self._sums):
            size = max(size, 2 * len(self._sums))
            for name in ("_sums", "_compensation", "_steps"):
                old = getattr(self, name)
                new = np.zeros((size, old.shape[1]), dtype=old.dtype)
                new[: len(old)] = old
                setattr(self, name, new)

    def bucket_energies_wh(self) -> FloatArray:
        """Energies per bucket [Wh], one row per bucket, columns `ACCUMULATED`."""
        return np.asarray(self._sums + self._compensation, dtype=np.float64)

    def bucket_steps(self) -> npt.NDArray[np.int64]:
        """(steps summed, steps left out for a NaN input) per bucket."""
        return self._steps.copy()

    def flows(self, stored_energy_change_wh: float | None = None) -> EnergyFlows:
        """The `EnergyFlows` of everything added so far (as `energy_flows` of the whole series)."""
        per_bucket = self.bucket_energies_wh()
        total = {name: math.fsum(per_bucket[:, i]) for i, name in enumerate(ACCUMULATED)}
        e_load = total["E_load"]
        residual = (
            total["E_pv"] + total["E_from_grid"] + total["E_from_battery"]
            - e_load - total["E_to_grid"] - total["E_to_battery"]
        )  # fmt: skip
        losses = None
        if stored_energy_change_wh is not None:
            losses = total["E_to_battery"] - total["E_from_battery"] - float(stored_energy_change_wh)
        used, missing = (int(x) for x in self._steps.sum(axis=0))
        return EnergyFlows(
            e_load_wh=e_load,
            e_pv_wh=total["E_pv"],
            e_from_grid_wh=total["E_from_grid"],
            e_to_grid_wh=total["E_to_grid"],
            e_to_battery_wh=total["E_to_battery"],
            e_from_battery_wh=total["E_from_battery"],
            flows_wh={name: total[name] for name in FLOW_NAMES},
            losses_wh=losses,
            balance_error=_ratio(residual, e_load),
            steps=used,
            steps_missing=missing,
        )


# --- curtailment -------------------------------------------------------------------------------------------


class CurtailedEnergy:
    """The PV a curtailable PV inverter held back, summed over chunks of steps: `add` each chunk's available
    and delivered PV [W]; `kpis` gives ``curtailed_wh`` and ``curtailed_pct_of_pv`` (of the PV available)."""

    def __init__(self, dt_s: float) -> None:
        self.dt_s = float(dt_s)
        self._available: list[float] = []
        self._curtailed: list[float] = []

    def add(self, available_w: npt.ArrayLike, delivered_w: npt.ArrayLike) -> None:
        available = _floats(available_w, "available_w")
        delivered = _floats(delivered_w, "delivered_w")
        hours = self.dt_s / 3600.0
        self._available.append(math.fsum(np.maximum(available, 0.0)) * hours)
        self._curtailed.append(math.fsum(np.maximum(available - delivered, 0.0)) * hours)

    def kpis(self) -> dict[str, float | None]:
        available, curtailed = math.fsum(self._available), math.fsum(self._curtailed)
        return {
            "curtailed_wh": curtailed,
            "curtailed_pct_of_pv": None if available <= 0.0 else 100.0 * curtailed / available,
        }
