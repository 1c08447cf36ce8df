"""The controllable PV inverter (`devices.pv_inverter`): the device the controller curtails.

Optional and off by default: with no PV inverter configured nothing of curtailment runs, in the daemon,
the plant or the offline simulation. With one, the decision core may limit the PV's active power where
the battery cannot absorb an up-ramp (its SOC at the top of the window, its charge power at the limit) or
an export cap (docs/ramp-control.md, "Curtailment"). The PV meters still measure the PV: the inverter is
only written to (SunSpec model 123 `WMaxLimPct`, in % of its `WMax`).
"""

from __future__ import annotations

from config.schema import DEFAULT_TOLERANCE_SHARE, PvInverter

__all__ = ["DEFAULT_TOLERANCE_SHARE", "PvInverter"]
