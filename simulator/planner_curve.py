"""The planner's piecewise efficiency curve, measured on the VRFB model (`simulator.vrfb`).

The decision core may not import the simulator, so the planner takes its curve as data
(`controller.planner.curve.EfficiencyCurve`); this module computes those points from the model, and a
test checks the planner's default curve against it (tests/test_planner_curve.py). Run it to print the
points for the embedded defaults:

    python -m simulator.planner_curve [--soc 0.45]
"""

from __future__ import annotations

import argparse

from controller.planner.curve import EfficiencyCurve, nominal_wh_per_soc
from simulator.vrfb import VrfbModel, VrfbParams, electrolyte_current

DEFAULT_POWERS_W = (
    250.0,
    500.0,
    750.0,
    1000.0,
    1500.0,
    2000.0,
    2500.0,
    3000.0,
    3500.0,
    4000.0,
    4500.0,
    5000.0,
)
"""AC powers [W] at which the curve is measured: dense where the pumps make the efficiency change fast."""


def curve_from_model(
    params: VrfbParams,
    *,
    soc: float = 0.45,
    powers_w: tuple[float, ...] = DEFAULT_POWERS_W,
    capacity_soc_span: float = 0.85,
) -> EfficiencyCurve:
    """The charge and discharge efficiency of the model at `soc`, relative to the nominal DC energy per
    unit of SOC (`nominal_wh_per_soc`: ``capacity_wh / capacity_soc_span``).

    Parameters
    ----------
    params : the model's parameters, e.g. ``VrfbParams.from_battery(config.battery)``.
    soc : the SOC the efficiency is taken at [-] (the planner's curve does not depend on the SOC).
    powers_w : AC powers [W], increasing, within the inverter limits.
    capacity_soc_span : battery.capacity_soc_span [-].
    """
    model = VrfbModel(params)
    capacity_as = model.capacity_ah * 3600.0
    e_nom = nominal_wh_per_soc(params.capacity_wh, capacity_soc_span)
    charge, discharge = [], []
    for p in powers_w:
        _, i_charge = electrolyte_current(soc, -p, model.tables)  # < 0: the electrolyte charges
        _, i_discharge = electrolyte_current(soc, p, model.tables)
        soc_per_h_charge = -i_charge / capacity_as * 3600.0
        soc_per_h_discharge = i_discharge / capacity_as * 3600.0
        charge.append(round(soc_per_h_charge * e_nom / p, 4))
        discharge.append(round(p / (soc_per_h_discharge * e_nom), 4))
    return EfficiencyCurve(
        charge_w=powers_w,
        charge_efficiency=tuple(charge),
        discharge_w=powers_w,
        discharge_efficiency=tuple(discharge),
        source=f"simulator.vrfb at SOC {soc:g}",
    )


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--soc", type=float, default=0.45)
    args = parser.parse_args(argv)
    curve = curve_from_model(VrfbParams(), soc=args.soc)
    print(f"charge_w = {curve.charge_w}")
    print(f"charge_efficiency = {curve.charge_efficiency}")
    print(f"discharge_efficiency = {curve.discharge_efficiency}")
    print(f"best AC round trip = {curve.best_round_trip():.4f}")


if __name__ == "__main__":
    main()
