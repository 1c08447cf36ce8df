# A parameter sweep over the embedded demo week: battery size x SOC reserve x strategy, 12 cases.
#   vrfb-ems sweep config/examples/sweep-demo.yaml --out out/sweep              # local processes
#   vrfb-ems sweep config/examples/sweep-demo.yaml --out out/sweep --scheduler tcp://host:8786
# base: what every case shares; grid: the cartesian product of these values; cases: an explicit list
# (added after the grid's). A parameter is an input of `vrfb-ems simulate` (strategy, config, pv,
# pv_column, pv_kind, pv_nameplate_w, load, load_column, annual_load_kwh, weather, start, end, response,
# ramp_definition) or any configuration field by its dotted path. Files are relative to this file.
# Rerun the same command to resume an interrupted sweep: only the cases without a result run.
base:
  response: lagged
  ramp_definition: paper
grid:
  battery.capacity_wh: [20000, 40000, 66500]
  setpoints.ramp_control.soc_reserve: [0.05, 0.15]
  strategy: [scm-rr, scm-rr-wf]
cases:
  - {strategy: scm, battery.capacity_wh: 66500}
