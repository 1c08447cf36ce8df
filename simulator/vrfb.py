"""The VRFB electrical model: a 40-cell vanadium redox flow stack behind a bidirectional inverter.

Used by the offline simulator (inside its compiled loop) and by the software plant. The model is physical,
not an energy bucket; per cell and for a signed stack current ``i`` (+ = discharge):

- open-circuit voltage, Nernst with the proton term folded into the formal potential
  ``E = E0' + 2 RT/F ln(SOC / (1 - SOC))``;
- terminal voltage ``V = E - i R - sign(i) eta_c`` with the ohmic resistance ``R`` (ohmic, ionic and the
  small linearised activation losses) and the concentration overpotential of both electrodes
  ``eta_c = 2 RT/F ln(1 / (1 - |i| / i_lim))``, whose limiting current is proportional to the
  reactant concentration: ``i_lim = i_L SOC`` in discharge, ``i_L (1 - SOC)`` in charge;
- coulombic losses as a shunt/crossover current ``i_sh`` that discharges the electrolyte while the pumps
  run; the electrolyte (and so the SOC) sees ``i + i_sh``;
- pumps on the DC bus while the battery operates, ``p_pump = p0 + k |i|``;
- the inverter: constant AC/DC efficiency each way, a standby draw on the AC side drawn always.

The charge and discharge power limits follow from the cell voltage limits through the OCV, the resistance
and the overpotential (the Power-SOC relation), capped by the inverter. Everything the compiled functions
need is precomputed at construction into one float64 table (`VrfbModel.tables`), so that a step is two
linear interpolations and no root finding. See docs/vrfb-model.md for the derivation, the parameter
sources and the calibration.

Conventions: AC power at the inverter terminals [W], + = discharge; SOC is the electrolyte state of
charge 0..1; "DC" is the battery's DC bus (the inverter's DC side, pumps inside the battery boundary).
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, overload

import numba
import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from config.schema import Battery

FloatArray = npt.NDArray[np.float64]

FARADAY_C_PER_MOL = 96_485.332_12
GAS_CONSTANT_J_PER_MOL_K = 8.314_462_618

# --- table layout -------------------------------------------------------------------------------------
# tables[0, :] is the header; tables[1 + j, :] is SOC grid point j (SOC = j / (n_soc - 1)).
H_N_SOC = 0  # number of SOC grid points
H_N_POWER = 1  # number of points of the power axis of the current tables, per direction
H_CAPACITY_AS = 2  # electrolyte charge capacity, SOC 0 -> 1 [A s]
H_INV_CAPACITY_AS = 3  # its reciprocal [1/(A s)]
H_STANDBY_W = 4  # AC standby draw [W]
H_Y_PER_W_DISCHARGE = 5  # (n_power - 1) / inverter discharge limit: power-axis index per W [1/W]
H_Y_PER_W_CHARGE = 6  # (n_power - 1) / inverter charge limit [1/W]
H_N_CELLS = 7
H_FORMAL_POTENTIAL_V = 8  # per cell [V]
H_NERNST_SLOPE_V = 9  # 2 RT/F [V]
H_CAPACITY_AH = 10  # [Ah]
H_LAYOUT = 11  # layout version
H_SIZE = 12
LAYOUT_VERSION = 1.0

C_OCV_V = 0  # stack open-circuit voltage [V]
C_P_CHARGE_MAX_W = 1  # available AC charge power, capped by the inverter [W] (>= 0)
C_P_DISCHARGE_MAX_W = 2  # available AC discharge power, capped by the inverter [W] (>= 0)
C_I_SHUNT_A = 3  # shunt/crossover current while operating [A]
C_I_DISCHARGE = 4  # discharge block: electrolyte current [A] at the AC command k / (n_power - 1) P_dis_cap
# The charge block follows it: column C_I_DISCHARGE + n_power + k holds the current at -k/(n_power-1)
# P_ch_cap (P_cap = the inverter limits). The electrolyte current is signed (+ = discharging the
# electrolyte) and includes the shunt current. Past a row's available power the entries continue the
# physics (beyond the voltage limit, up to the maximum-power point) so that interpolating between two
# SOC rows at a power one of them cannot deliver stays exact.
N_FIXED_COLUMNS = 4

OCV_SOC_EPS = 1e-6  # the Nernst OCV diverges at SOC 0 and 1: the tables clamp the SOC to [eps, 1 - eps]
IDLE_DEADBAND_W = 1e-3
"""An AC command or inverter power closer to 0 than this [W] is idle: no current, pumps off. One value for
the simulator and the software plant: a first-order lag that decays toward 0 W never reaches it exactly,
and a battery 'operating' at 1e-300 W would drain its SOC through the pumps and the shunt current."""


@dataclass(frozen=True)
class VrfbParams:
    """All parameters of the VRFB model, with the defaults of the reference site.

    Sources: "paper" = Foles et al. (the reference site's measurements), "lit." = literature (see
    docs/vrfb-model.md), "calibrated" = fitted so the model reproduces a measured figure of the paper.
    """

    n_cells: int = 40
    """Cells in series in the stack [-] (paper, section 2.2)."""
    formal_potential_v: float = 1.40
    """Formal cell potential E0' incl. the proton term [V] (lit.: Knehr & Kumbur 2011; ~1.4 V at 50 %)."""
    temperature_k: float = 298.15
    """Electrolyte temperature [K] (assumed constant)."""
    resistance_ohm: float = 0.0758
    """Stack ohmic (area-specific, lumped) resistance [Ohm] (calibrated: DC round trip 77 %)."""
    limiting_current_a: float = 1500.0
    """Limiting current at full reactant concentration and nominal flow [A] (chosen: the paper's
    Power-SOC relation; 2.5 kW DC still deliverable at SOC 0.075)."""
    cell_voltage_max_v: float = 1.60
    """Charge cut-off cell voltage [V] (lit.: 1.6-1.7 V to stay below gassing)."""
    cell_voltage_min_v: float = 1.05
    """Discharge cut-off cell voltage [V] (lit.: 1.0-1.1 V)."""
    pump_base_w: float = 60.0
    """Pump power while operating, constant part, DC bus [W] (lit.: pumps a few % of rated power)."""
    pump_w_per_a: float = 1.0
    """Pump power while operating, part proportional to |stack current| [W/A] (flow follows current)."""
    shunt_current_a: float = 1.0
    """Shunt/crossover current at the OCV of SOC 0.5, scales with the OCV, only while operating [A]
    (lit.: coulombic efficiency 93-97 % at nominal current)."""
    capacity_wh: float = 66_500.0
    """Useful capacity [Wh] (paper: 66.5 +- 4 kWh): the DC energy delivered at `capacity_test_power_w`
    from `capacity_test_soc_high` down to `capacity_test_soc_low`; the charge capacity follows."""
    capacity_test_power_w: float = 2500.0
    """DC power of the capacity definition [W] (half the rated power)."""
    capacity_test_soc_high: float = 0.925
    """Upper SOC of the capacity definition [-] (paper: operated at 85 % depth of discharge)."""
    capacity_test_soc_low: float = 0.075
    """Lower SOC of the capacity definition [-]."""
    ac_dc_efficiency: float = 0.88
    """Inverter efficiency, each way [-] (paper, measured)."""
    standby_w: float = 30.0
    """Standby consumption, AC side, drawn always [W] (paper)."""
    charge_power_max_w: float = 5000.0
    """Inverter AC charge power limit [W] (paper: 5 kW)."""
    discharge_power_max_w: float = 5000.0
    """Inverter AC discharge power limit [W] (paper: 5 kW)."""
    n_soc: int = 2001
    """SOC grid points of the tables [-]."""
    n_power: int = 65
    """Power-axis points of the current tables, per direction [-]."""

    def __post_init__(self) -> None:
        for name, value in vars(self).items():
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
                raise ValueError(f"VrfbParams.{name} must be a finite number, got {value!r}")
        for name in ("n_cells", "n_soc", "n_power"):
            if not isinstance(getattr(self, name), numbers.Integral):
                raise ValueError(f"VrfbParams.{name} must be an integer, got {getattr(self, name)!r}")
        positive = (
            "n_cells", "formal_potential_v", "temperature_k", "resistance_ohm", "limiting_current_a",
            "capacity_wh", "capacity_test_power_w", "ac_dc_efficiency",
        )  # fmt: skip
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"VrfbParams.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("pump_base_w", "pump_w_per_a", "shunt_current_a", "standby_w"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"VrfbParams.{name} must be >= 0, got {getattr(self, name)!r}")
        if not self.ac_dc_efficiency <= 1.0:
            raise ValueError(f"VrfbParams.ac_dc_efficiency must be <= 1, got {self.ac_dc_efficiency!r}")
        if not 0.0 < self.cell_voltage_min_v < self.formal_potential_v < self.cell_voltage_max_v:
            raise ValueError(
                "VrfbParams: need 0 < cell_voltage_min_v < formal_potential_v < cell_voltage_max_v, got "
                f"{self.cell_voltage_min_v!r}, {self.formal_potential_v!r}, {self.cell_voltage_max_v!r}"
            )
        if not 0.0 < self.capacity_test_soc_low < self.capacity_test_soc_high < 1.0:
            raise ValueError(
                "VrfbParams: need 0 < capacity_test_soc_low < capacity_test_soc_high < 1, got "
                f"{self.capacity_test_soc_low!r}, {self.capacity_test_soc_high!r}"
            )
        if self.charge_power_max_w < 0 or self.discharge_power_max_w < 0:
            raise ValueError(
                "VrfbParams: the inverter power limits must be >= 0, got charge "
                f"{self.charge_power_max_w!r} W, discharge {self.discharge_power_max_w!r} W"
            )
        if self.n_soc < 3:
            raise ValueError(f"VrfbParams.n_soc must be >= 3, got {self.n_soc!r}")
        if self.n_power < 3 or N_FIXED_COLUMNS + 2 * self.n_power < H_SIZE:
            raise ValueError(f"VrfbParams.n_power must be >= 4, got {self.n_power!r}")

    @classmethod
    def from_battery(cls, battery: Battery) -> VrfbParams:
        """The site's parameters with the configured battery's capacity, limits and inverter.

        Parameters
        ----------
        battery : the validated ``battery`` section of the configuration.
        """
        return cls(
            capacity_wh=battery.capacity_wh,
            charge_power_max_w=battery.charge_power_max_w,
            discharge_power_max_w=battery.discharge_power_max_w,
            ac_dc_efficiency=battery.ac_dc_efficiency,
            standby_w=battery.standby_w,
        )

    @property
    def nernst_slope_v(self) -> float:
        """2 RT/F, the Nernst slope per cell for ln(SOC / (1 - SOC)) [V]."""
        return 2.0 * GAS_CONSTANT_J_PER_MOL_K * self.temperature_k / FARADAY_C_PER_MOL


@dataclass(frozen=True)
class OperatingPoint:
    """Where the power of one command goes, at one SOC (all powers [W], + = out of the battery).

    Balance: ``p_chemical_w = p_metered_w + p_standby_w + p_inverter_loss_w + p_pump_w + p_ohmic_w
    + p_concentration_w + p_shunt_w``, where ``p_chemical_w`` is the rate at which the stored energy
    (``stored_energy_wh``) falls.
    """

    soc: float
    """Electrolyte SOC [-]."""
    p_ac_w: float
    """Inverter AC output after clipping to the available power [W], + = discharge."""
    p_metered_w: float
    """What the inverter's meter reports: `p_ac_w` minus the standby [W]."""
    p_dc_w: float
    """DC bus power into the inverter [W], + = discharge."""
    i_stack_a: float
    """Stack current [A], + = discharge."""
    v_stack_v: float
    """Stack terminal voltage [V]."""
    ocv_v: float
    """Stack open-circuit voltage [V]."""
    i_electrolyte_a: float
    """Current that changes the SOC: stack plus shunt current [A], + = discharge."""
    p_standby_w: float
    """Standby draw, AC side [W]."""
    p_inverter_loss_w: float
    """Inverter conversion loss [W]."""
    p_pump_w: float
    """Pump consumption, DC bus [W]."""
    p_ohmic_w: float
    """Ohmic loss i^2 R [W]."""
    p_concentration_w: float
    """Concentration-overpotential loss |i| eta_c [W]."""
    p_shunt_w: float
    """Shunt/crossover loss OCV i_sh [W]."""
    p_chemical_w: float
    """OCV times the electrolyte current: the rate of fall of the stored energy [W]."""

    @property
    def losses_w(self) -> float:
        """Sum of all losses, standby included [W]."""
        return (
            self.p_standby_w + self.p_inverter_loss_w + self.p_pump_w + self.p_ohmic_w
            + self.p_concentration_w + self.p_shunt_w
        )  # fmt: skip


# --- the physics, vectorised (construction time only) ------------------------------------------------


def _cell_ocv(p: VrfbParams, soc: FloatArray) -> FloatArray:
    s = np.clip(soc, OCV_SOC_EPS, 1.0 - OCV_SOC_EPS)
    ocv: FloatArray = p.formal_potential_v + p.nernst_slope_v * np.log(s / (1.0 - s))
    return ocv


def _shunt_current(p: VrfbParams, stack_ocv: FloatArray) -> FloatArray:
    reference = p.n_cells * p.formal_potential_v  # the OCV at SOC 0.5
    i_shunt: FloatArray = p.shunt_current_a * stack_ocv / reference
    return i_shunt


def _limiting_currents(p: VrfbParams, soc: FloatArray) -> tuple[FloatArray, FloatArray]:
    tiny = 1e-9 * p.limiting_current_a
    s = np.clip(soc, 0.0, 1.0)
    return np.maximum(p.limiting_current_a * s, tiny), np.maximum(p.limiting_current_a * (1.0 - s), tiny)


def _overpotential(p: VrfbParams, i_abs: FloatArray, i_lim: FloatArray) -> FloatArray:
    """Stack concentration overpotential [V] for a current magnitude below the limiting current."""
    ratio = np.minimum(i_abs / i_lim, 1.0 - 1e-15)
    eta: FloatArray = -p.n_cells * p.nernst_slope_v * np.log1p(-ratio)
    return eta


def _terminal_voltage(
    p: VrfbParams, i: FloatArray, ocv: FloatArray, i_lim_dis: FloatArray, i_lim_ch: FloatArray
) -> FloatArray:
    """Stack terminal voltage [V] at the signed stack current i [A] (+ = discharge)."""
    eta = _overpotential(p, np.abs(i), np.where(i >= 0.0, i_lim_dis, i_lim_ch))
    v: FloatArray = ocv - i * p.resistance_ohm - np.copysign(eta, i)
    return v


def _dc_power(
    p: VrfbParams, i: FloatArray, ocv: FloatArray, i_lim_dis: FloatArray, i_lim_ch: FloatArray
) -> FloatArray:
    """DC bus power [W] (+ = out of the battery) at stack current i, pumps running."""
    v = _terminal_voltage(p, i, ocv, i_lim_dis, i_lim_ch)
    p_dc: FloatArray = v * i - p.pump_base_w - p.pump_w_per_a * np.abs(i)
    return p_dc


def _bisect(fun: Callable[[FloatArray], FloatArray], lo: FloatArray, hi: FloatArray) -> FloatArray:
    """Elementwise root of an increasing `fun` in [lo, hi]; clamps to an end when there is none."""
    lo, hi = np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)
    for _ in range(48):  # the bracket shrinks below 1e-11 A
        mid = 0.5 * (lo + hi)
        below = fun(mid) < 0.0
        np.copyto(lo, mid, where=below)
        np.copyto(hi, mid, where=~below)
    root: FloatArray = 0.5 * (lo + hi)
    return root


def _solve_current(
    p: VrfbParams,
    target_w: FloatArray,
    ocv: FloatArray,
    i_lim_dis: FloatArray,
    i_lim_ch: FloatArray,
    lo: FloatArray,
    hi: FloatArray,
) -> FloatArray:
    """Elementwise stack current [A] in [lo, hi] with DC bus power `target_w` [W]: Newton, safeguarded.

    The DC power increases with the current over [lo, hi]; a Newton step that leaves the bracket is
    replaced by a bisection step, and a target outside the reachable range clamps to the bracket's end.
    """
    n_b = p.n_cells * p.nernst_slope_v

    def residual(i: FloatArray) -> tuple[FloatArray, FloatArray]:  # p_dc(i) - target and its slope
        i_abs = np.abs(i)
        i_lim = np.where(i >= 0.0, i_lim_dis, i_lim_ch)
        eta = -n_b * np.log1p(-np.minimum(i_abs / i_lim, 1.0 - 1e-15))
        v = ocv - i * p.resistance_ohm - np.copysign(eta, i)
        f = v * i - p.pump_base_w - p.pump_w_per_a * i_abs - target_w
        slope = v - i * (p.resistance_ohm + n_b / np.maximum(i_lim - i_abs, 1e-300))
        return f, slope - np.copysign(p.pump_w_per_a, i)

    shape = np.broadcast_shapes(np.shape(target_w), np.shape(ocv), np.shape(lo), np.shape(hi))
    lo, hi = np.array(np.broadcast_to(lo, shape)), np.array(np.broadcast_to(hi, shape))
    f_lo, _ = residual(lo)
    f_hi, _ = residual(hi)
    i = np.where(f_hi <= 0.0, hi, np.where(f_lo >= 0.0, lo, np.clip(target_w / ocv, lo, hi)))
    for _ in range(100):
        f, slope = residual(i)
        np.copyto(lo, i, where=f <= 0.0)
        np.copyto(hi, i, where=f >= 0.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = i - f / slope
        step = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        moved = float(np.max(np.abs(step - i), initial=0.0))
        i = step
        if moved < 1e-10:
            break
    return i


def _current_limits(p: VrfbParams, soc: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Largest discharge and charge stack currents [A] (all >= 0) allowed by the cell voltage limits.

    Discharge also stops at the maximum-power point, where more current would deliver less power; the
    third array is that point's current.
    """
    n = p.n_cells
    ocv = n * _cell_ocv(p, soc)
    i_lim_dis, i_lim_ch = _limiting_currents(p, soc)
    zero = np.zeros_like(soc)
    # discharge: V(i) - V_min decreases with i
    top_dis = i_lim_dis * (1.0 - 1e-12)
    i_vmin = _bisect(
        lambda i: n * p.cell_voltage_min_v - _terminal_voltage(p, i, ocv, i_lim_dis, i_lim_ch), zero, top_dis
    )

    def d_power(i: FloatArray) -> FloatArray:  # d(p_dc)/di, decreasing in i
        v = _terminal_voltage(p, i, ocv, i_lim_dis, i_lim_ch)
        dv = -p.resistance_ohm - n * p.nernst_slope_v / np.maximum(i_lim_dis - i, 1e-300)
        out: FloatArray = -(v + i * dv - p.pump_w_per_a)
        return out

    i_mpp = _bisect(d_power, zero, top_dis)
    i_dis = np.minimum(i_vmin, i_mpp)
    # charge: V(-i) - V_max increases with i
    i_ch = _bisect(
        lambda i: _terminal_voltage(p, -i, ocv, i_lim_dis, i_lim_ch) - n * p.cell_voltage_max_v,
        zero,
        i_lim_ch * (1.0 - 1e-12),
    )
    return i_dis, i_ch, i_mpp


def _stack_current_for_power(p: VrfbParams, soc: FloatArray, p_dc_w: FloatArray) -> FloatArray:
    """Stack current [A] (+ = discharge) that puts `p_dc_w` on the DC bus (+ = discharge), pumps running.

    Exact (bisection); `soc` and `p_dc_w` broadcast. Clamps at the current limits.
    """
    soc, p_dc_w = np.broadcast_arrays(np.asarray(soc, dtype=np.float64), np.asarray(p_dc_w, dtype=np.float64))
    i_dis, i_ch, _ = _current_limits(p, soc)
    ocv = p.n_cells * _cell_ocv(p, soc)
    i_lim_dis, i_lim_ch = _limiting_currents(p, soc)
    return _solve_current(p, p_dc_w, ocv, i_lim_dis, i_lim_ch, -i_ch, i_dis)


def _capacity_ah(p: VrfbParams) -> float:
    """Charge capacity [Ah] such that the capacity test delivers `p.capacity_wh`.

    The stack current at a given SOC and DC power does not depend on the tank size, so the discharge time
    over a SOC span, hence the delivered energy, is proportional to the charge capacity.
    """
    soc = np.linspace(p.capacity_test_soc_low, p.capacity_test_soc_high, 4001)
    i_stack = _stack_current_for_power(p, soc, np.full_like(soc, p.capacity_test_power_w))
    i_dis_max, _, _ = _current_limits(p, soc)
    if np.any(i_stack >= i_dis_max * (1.0 - 1e-9)):
        raise ValueError(
            f"the battery cannot deliver the capacity-test power {p.capacity_test_power_w} W DC down to "
            f"SOC {p.capacity_test_soc_low}; lower capacity_test_power_w or raise limiting_current_a"
        )
    i_e = i_stack + _shunt_current(p, p.n_cells * _cell_ocv(p, soc))
    hours_per_ah = float(np.trapezoid(1.0 / i_e, soc))  # discharge time of 1 Ah of capacity [h]
    return p.capacity_wh / (p.capacity_test_power_w * hours_per_ah)


def build_tables(p: VrfbParams) -> FloatArray:
    """The precomputed per-SOC lookup table of the compiled functions (layout: the ``H_*``/``C_*`` names).

    Parameters
    ----------
    p : the model parameters.

    Returns
    -------
    float64 array of shape (1 + p.n_soc, 4 + 2 p.n_power), C-contiguous.
    """
    n_soc, n_pow = p.n_soc, p.n_power
    soc = np.linspace(0.0, 1.0, n_soc)
    eta = p.ac_dc_efficiency
    ocv = p.n_cells * _cell_ocv(p, soc)
    i_lim_dis, i_lim_ch = _limiting_currents(p, soc)
    i_dis, i_ch, i_mpp = _current_limits(p, soc)
    p_dis_dc = np.maximum(_dc_power(p, i_dis, ocv, i_lim_dis, i_lim_ch), 0.0)
    p_ch_dc = np.maximum(-_dc_power(p, -i_ch, ocv, i_lim_dis, i_lim_ch), 0.0)
    p_dis_ac = np.minimum(p_dis_dc * eta, p.discharge_power_max_w)
    p_ch_ac = np.minimum(p_ch_dc / eta, p.charge_power_max_w)
    p_dis_ac[i_dis <= 1e-6] = 0.0  # at a voltage limit already (or no reactant left): nothing available,
    p_ch_ac[i_ch <= 1e-6] = 0.0  # not even the pumps' share
    p_dis_ac[0] = 0.0
    p_ch_ac[-1] = 0.0
    i_shunt = _shunt_current(p, ocv)

    k = np.arange(n_pow) / (n_pow - 1)
    targets = np.concatenate([k * (p.discharge_power_max_w / eta), -k * (p.charge_power_max_w * eta)])[
        None, :
    ]  # DC bus power [W] of each column: the discharge block, then the charge block
    col = (slice(None), None)
    i_stack = _solve_current(
        p, targets, ocv[col], i_lim_dis[col], i_lim_ch[col], -i_lim_ch[col] * (1.0 - 1e-9), i_mpp[col]
    )

    tables = np.zeros((1 + n_soc, N_FIXED_COLUMNS + 2 * n_pow), dtype=np.float64)
    capacity_ah = _capacity_ah(p)
    tables[0, H_N_SOC] = n_soc
    tables[0, H_N_POWER] = n_pow
    tables[0, H_CAPACITY_AS] = capacity_ah * 3600.0
    tables[0, H_INV_CAPACITY_AS] = 1.0 / (capacity_ah * 3600.0)
    tables[0, H_STANDBY_W] = p.standby_w
    tables[0, H_Y_PER_W_DISCHARGE] = (n_pow - 1) / p.discharge_power_max_w if p.discharge_power_max_w else 0.0
    tables[0, H_Y_PER_W_CHARGE] = (n_pow - 1) / p.charge_power_max_w if p.charge_power_max_w else 0.0
    tables[0, H_N_CELLS] = p.n_cells
    tables[0, H_FORMAL_POTENTIAL_V] = p.formal_potential_v
    tables[0, H_NERNST_SLOPE_V] = p.nernst_slope_v
    tables[0, H_CAPACITY_AH] = capacity_ah
    tables[0, H_LAYOUT] = LAYOUT_VERSION
    body = tables[1:]
    body[:, C_OCV_V] = ocv
    body[:, C_P_CHARGE_MAX_W] = p_ch_ac
    body[:, C_P_DISCHARGE_MAX_W] = p_dis_ac
    body[:, C_I_SHUNT_A] = i_shunt
    body[:, C_I_DISCHARGE:] = i_stack + i_shunt[:, None]
    return tables


# --- the compiled model ---------------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _grid(soc: float, tables: FloatArray) -> tuple[int, float]:
    """Row (into tables, header included) and weight of the SOC interval holding `soc`."""
    last = tables[0, H_N_SOC] - 1.0
    x = soc * last
    if not x > 0.0:  # also NaN: the caller has checked it
        x = 0.0
    elif x > last:
        x = last
    j = int(x)
    if j > last - 1.0:
        j -= 1
    return 1 + j, x - j


@numba.njit(cache=True, inline="always")
def _limits(row: int, w: float, tables: FloatArray) -> tuple[float, float]:
    p_ch = tables[row, C_P_CHARGE_MAX_W]
    p_ch += w * (tables[row + 1, C_P_CHARGE_MAX_W] - p_ch)
    p_dis = tables[row, C_P_DISCHARGE_MAX_W]
    p_dis += w * (tables[row + 1, C_P_DISCHARGE_MAX_W] - p_dis)
    return p_ch, p_dis


@numba.njit(cache=True, inline="always")
def available_power(soc: float, tables: FloatArray) -> tuple[float, float]:
    """The available AC power at a SOC, capped by the inverter.

    Parameters
    ----------
    soc : electrolyte state of charge [-] (clamped to 0..1).
    tables : `VrfbModel.tables`.

    Returns
    -------
    (p_charge_max_ac_w, p_discharge_max_ac_w) : both >= 0 [W]; (0, 0) for a NaN SOC.
    """
    if soc != soc:
        return 0.0, 0.0
    row, w = _grid(soc, tables)
    return _limits(row, w, tables)


@numba.njit(cache=True, inline="always")
def _interpolate(row: int, w: float, column: int, y: float, tables: FloatArray) -> float:
    """Bilinear interpolation of the current block at SOC rows (row, row + 1) and power index y."""
    k = int(y)
    last_cell = int(tables[0, H_N_POWER]) - 2
    if k > last_cell:
        k = last_cell
    v = y - k
    c = column + k
    i0 = tables[row, c]
    i0 += v * (tables[row, c + 1] - i0)
    i1 = tables[row + 1, c]
    i1 += v * (tables[row + 1, c + 1] - i1)
    return float(i0 + w * (i1 - i0))


@numba.njit(cache=True, inline="always")
def _command(soc: float, p_ac_cmd_w: float, tables: FloatArray) -> tuple[float, float]:
    """The command clipped to the available power, and the electrolyte current it draws [A]."""
    if soc != soc:
        return 0.0, 0.0
    row, w = _grid(soc, tables)
    cmd = p_ac_cmd_w
    # The power axis is fixed (a fraction of the inverter limit), so the column follows from the command
    # alone and only the row depends on the SOC; the clipping is a branch, taken rarely, so that the
    # SOC -> SOC dependency chain of a simulation stays short.
    if cmd >= IDLE_DEADBAND_W:
        column = C_I_DISCHARGE
        p_dis = tables[row, C_P_DISCHARGE_MAX_W]
        p_dis += w * (tables[row + 1, C_P_DISCHARGE_MAX_W] - p_dis)
        if cmd > p_dis:
            cmd = p_dis
            if not cmd >= IDLE_DEADBAND_W:  # nothing available
                return 0.0, 0.0
            return cmd, _interpolate(row, w, column, cmd * tables[0, H_Y_PER_W_DISCHARGE], tables)
        return cmd, _interpolate(row, w, column, cmd * tables[0, H_Y_PER_W_DISCHARGE], tables)
    if cmd <= -IDLE_DEADBAND_W:
        column = C_I_DISCHARGE + int(tables[0, H_N_POWER])
        p_ch = tables[row, C_P_CHARGE_MAX_W]
        p_ch += w * (tables[row + 1, C_P_CHARGE_MAX_W] - p_ch)
        if cmd < -p_ch:
            cmd = -p_ch
            if not cmd <= -IDLE_DEADBAND_W:
                return 0.0, 0.0
            return cmd, _interpolate(row, w, column, -cmd * tables[0, H_Y_PER_W_CHARGE], tables)
        return cmd, _interpolate(row, w, column, -cmd * tables[0, H_Y_PER_W_CHARGE], tables)
    return 0.0, 0.0  # within the idle deadband, or NaN: idle, pumps off


@numba.njit(cache=True, inline="always")
def idle_or(p_ac_w: float) -> float:
    """An inverter's AC power [W] as delivered: 0 within the idle deadband."""
    return p_ac_w if abs(p_ac_w) >= IDLE_DEADBAND_W else 0.0


@numba.njit(cache=True)
def electrolyte_current(soc: float, p_ac_cmd_w: float, tables: FloatArray) -> tuple[float, float]:
    """The command clipped to the available power, and the current that changes the SOC.

    Parameters
    ----------
    soc : electrolyte state of charge [-].
    p_ac_cmd_w : AC power command at the inverter terminals [W], + = discharge.
    tables : `VrfbModel.tables`.

    Returns
    -------
    (p_ac_w, i_electrolyte_a) : the clipped AC command [W] and the stack-plus-shunt current [A],
        + = discharge; (0, 0) when idle.
    """
    return _command(soc, p_ac_cmd_w, tables)


@numba.njit(cache=True, inline="always")
def advance(soc: float, p_ac_cmd_w: float, dt_s: float, tables: FloatArray) -> tuple[float, float]:
    """Deliver a command for `dt_s` seconds.

    Parameters
    ----------
    soc : electrolyte state of charge at the start [-].
    p_ac_cmd_w : AC power command at the inverter terminals [W], + = discharge; NaN counts as 0.
    dt_s : duration [s].
    tables : `VrfbModel.tables`.

    Returns
    -------
    (soc_next, p_ac_metered_w) : the SOC at the end [-], in 0..1, and the mean metered AC power over the
        step [W], + = discharge: the command clipped to the available power (and to the part of the step
        before the SOC reaches 0 or 1), minus the standby.
    """
    cmd, i_e = _command(soc, p_ac_cmd_w, tables)
    standby = tables[0, H_STANDBY_W]
    d_soc = i_e * (dt_s * tables[0, H_INV_CAPACITY_AS])
    soc_next = soc - d_soc
    if 0.0 <= soc_next <= 1.0:
        return soc_next, cmd - standby
    if soc_next != soc_next:  # a NaN SOC stays NaN
        return soc_next, -standby
    # the electrolyte runs out part-way (or the SOC came in outside 0..1): the rest of the step idles
    bound = 0.0 if soc_next < 0.0 else 1.0
    fraction = (soc - bound) / d_soc if d_soc != 0.0 else 0.0
    return bound, min(max(fraction, 0.0), 1.0) * cmd - standby


@numba.njit(cache=True)
def stored_energy_wh(soc: float, tables: FloatArray) -> float:
    """The DC energy content above SOC 0: the integral of the stack OCV over the charge [Wh].

    Parameters
    ----------
    soc : electrolyte state of charge [-] (clamped to 0..1).
    tables : `VrfbModel.tables`.

    Returns
    -------
    N Q (E0' s + 2RT/F (s ln s + (1 - s) ln(1 - s))) [Wh], Q the charge capacity [Ah].
    """
    s = min(max(soc, 0.0), 1.0)
    entropy = 0.0
    if s > 0.0:
        entropy += s * math.log(s)
    if s < 1.0:
        entropy += (1.0 - s) * math.log(1.0 - s)
    h = tables[0]
    per_cell_ah_v = h[H_FORMAL_POTENTIAL_V] * s + h[H_NERNST_SLOPE_V] * entropy
    return float(h[H_N_CELLS] * h[H_CAPACITY_AH] * per_cell_ah_v)


# --- the Python face ----------------------------------------------------------------------------------


def _checked_soc(soc: float) -> float:
    value = float(soc)
    if not 0.0 <= value <= 1.0:  # also NaN
        raise ValueError(f"the SOC must be a number in 0..1, got {soc!r}")
    return value


class VrfbModel:
    """A VRFB with its precomputed tables; thin wrappers over the compiled functions.

    Parameters
    ----------
    params : the model parameters, e.g. ``VrfbParams.from_battery(config.battery)``.
    """

    __slots__ = ("params", "tables")

    params: VrfbParams
    tables: FloatArray
    """The lookup table of the compiled functions (read-only); pass it to them in compiled loops."""

    def __init__(self, params: VrfbParams) -> None:
        self.params = params
        self.tables = build_tables(params)
        self.tables.setflags(write=False)

    @property
    def capacity_ah(self) -> float:
        """Electrolyte charge capacity, SOC 0 -> 1 [Ah], derived from `params.capacity_wh`."""
        return float(self.tables[0, H_CAPACITY_AH])

    def available_power(self, soc: float) -> tuple[float, float]:
        """(p_charge_max_ac_w, p_discharge_max_ac_w) at `soc`, both >= 0 [W]; see `available_power`.

        Raises ValueError for a SOC that is not a finite number in 0..1.
        """
        p_ch, p_dis = available_power(_checked_soc(soc), self.tables)
        return float(p_ch), float(p_dis)

    def available_power_series(self, soc: FloatArray) -> tuple[FloatArray, FloatArray]:
        """`available_power` for a series of SOCs [-] (NaN gives 0 W): (charge, discharge) [W]."""
        s = np.asarray(soc, dtype=np.float64)
        grid = np.linspace(0.0, 1.0, int(self.tables[0, H_N_SOC]))
        body = self.tables[1:]
        x = np.clip(np.nan_to_num(s, nan=0.0), 0.0, 1.0)
        p_ch = np.interp(x, grid, body[:, C_P_CHARGE_MAX_W])
        p_dis = np.interp(x, grid, body[:, C_P_DISCHARGE_MAX_W])
        nan = np.isnan(s)
        p_ch[nan] = 0.0
        p_dis[nan] = 0.0
        return p_ch, p_dis

    def advance(self, soc: float, p_ac_cmd_w: float, dt_s: float) -> tuple[float, float]:
        """(soc_next [-], p_ac_metered_w [W]) after delivering the command for `dt_s` [s]; see `advance`.

        Raises ValueError for a SOC outside 0..1, a non-finite command or a negative or non-finite
        duration (the compiled function does not check, to stay fast; it idles on a NaN command).
        """
        cmd = float(p_ac_cmd_w)
        if not math.isfinite(cmd):
            raise ValueError(f"the AC power command must be a finite number of W, got {p_ac_cmd_w!r}")
        dt = float(dt_s)
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"the step duration must be a finite number of s >= 0, got {dt_s!r}")
        soc_next, p_metered = advance(_checked_soc(soc), cmd, dt, self.tables)
        return float(soc_next), float(p_metered)

    def stored_energy_wh(self, soc: float) -> float:
        """DC energy content above SOC 0 [Wh]; see `stored_energy_wh`. Raises ValueError as `advance`."""
        return float(stored_energy_wh(_checked_soc(soc), self.tables))

    @overload
    def ocv_v(self, soc: float) -> float: ...
    @overload
    def ocv_v(self, soc: FloatArray) -> FloatArray: ...
    def ocv_v(self, soc: float | FloatArray) -> float | FloatArray:
        """Stack open-circuit voltage [V] at `soc` [-] (Nernst, SOC clamped to [1e-6, 1 - 1e-6])."""
        v = self.params.n_cells * _cell_ocv(self.params, np.asarray(soc, dtype=np.float64))
        return float(v) if np.ndim(v) == 0 else v

    @overload
    def soc_from_ocv(self, ocv_v: float) -> float: ...
    @overload
    def soc_from_ocv(self, ocv_v: FloatArray) -> FloatArray: ...
    def soc_from_ocv(self, ocv_v: float | FloatArray) -> float | FloatArray:
        """The SOC [-] whose stack open-circuit voltage is `ocv_v` [V] (how the site reads its SOC)."""
        p = self.params
        x = (np.asarray(ocv_v, dtype=np.float64) / p.n_cells - p.formal_potential_v) / p.nernst_slope_v
        soc = 0.5 * (1.0 + np.tanh(0.5 * x))  # the logistic function, overflow-free
        return float(soc) if np.ndim(soc) == 0 else soc

    def operating_point(self, soc: float, p_ac_cmd_w: float) -> OperatingPoint:
        """Voltages, currents and the loss breakdown of a command at a SOC.

        Uses the same tabulated current as `advance`, so the SOC it implies is the simulated one; the
        voltages and losses are then evaluated exactly, so the power balance closes to the accuracy of the
        tables (see `OperatingPoint`).

        Parameters
        ----------
        soc : electrolyte state of charge [-].
        p_ac_cmd_w : AC power command at the inverter terminals [W], + = discharge.
        """
        p = self.params
        s = np.array([min(max(float(soc), 0.0), 1.0)])
        p_ac, i_e = electrolyte_current(float(s[0]), float(p_ac_cmd_w), self.tables)
        ocv = p.n_cells * _cell_ocv(p, s)
        standby = p.standby_w
        if p_ac == 0.0:
            zero = 0.0
            return OperatingPoint(
                float(s[0]), 0.0, -standby, zero, zero, float(ocv[0]), float(ocv[0]), zero, standby,
                zero, zero, zero, zero, zero, zero,
            )  # fmt: skip
        eta = p.ac_dc_efficiency
        p_dc = p_ac / eta if p_ac > 0.0 else p_ac * eta
        i_shunt = _shunt_current(p, ocv)
        i_stack = np.array([i_e]) - i_shunt
        i_lim_dis, i_lim_ch = _limiting_currents(p, s)
        v = _terminal_voltage(p, i_stack, ocv, i_lim_dis, i_lim_ch)
        i_abs = float(abs(i_stack[0]))
        i_lim = i_lim_dis if i_stack[0] >= 0.0 else i_lim_ch
        return OperatingPoint(
            soc=float(s[0]),
            p_ac_w=float(p_ac),
            p_metered_w=float(p_ac) - standby,
            p_dc_w=float(p_dc),
            i_stack_a=float(i_stack[0]),
            v_stack_v=float(v[0]),
            ocv_v=float(ocv[0]),
            i_electrolyte_a=float(i_e),
            p_standby_w=standby,
            p_inverter_loss_w=float(abs(p_dc - p_ac)),
            p_pump_w=p.pump_base_w + p.pump_w_per_a * i_abs,
            p_ohmic_w=i_abs * i_abs * p.resistance_ohm,
            p_concentration_w=i_abs * float(_overpotential(p, np.array([i_abs]), i_lim)[0]),
            p_shunt_w=float(ocv[0] * i_shunt[0]),
            p_chemical_w=float(ocv[0] * i_e),
        )

    def stack_current_exact_a(self, soc: float, p_dc_w: float) -> float:
        """Stack current [A] (+ = discharge) for a DC bus power [W] (+ = discharge), solved exactly.

        For checks of the tables; slow (a bisection), not for loops.
        """
        i = _stack_current_for_power(self.params, np.array([float(soc)]), np.array([float(p_dc_w)]))
        return float(i[0])


__all__ = [
    "OperatingPoint",
    "VrfbModel",
    "VrfbParams",
    "advance",
    "available_power",
    "build_tables",
    "electrolyte_current",
    "stored_energy_wh",
]
