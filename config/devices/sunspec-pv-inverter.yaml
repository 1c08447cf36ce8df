device: sunspec-pv-inverter
description: >-
  A SunSpec PV inverter whose active power the controller limits (curtailment): the common model 1, the
  three-phase inverter model 103 (a single-phase 101 or split-phase 102 has the same layout: list it in
  place of 103 in a copy of this map), the basic settings model 121 (WMax, the reference of the limit) and
  the immediate controls model 123 (WMaxLimPct in % of WMax, WMaxLimPct_RvrtTms, WMaxLim_Ena). All
  SunSpec registers are holding registers (function 03), 16-bit words, high word first; values with a
  scale factor are raw * 10**sf (sunssf, an int16 exponent read from the device). The addresses below are
  the default layout (marker "SunS" at 40000, then models 1, 103, 121 and 123, then the end marker); the
  driver walks the model chain of the real device and moves each register to where its model really is.
  Only model 123 is needed (with WMax from model 121 or devices.pv_inverter.rated_power_w); model 103's
  power is read for the record, not for control (the PV meters measure the PV).
word_order: big
byte_order: big
read_count_max: 40
read_gap_max: 8
sunspec:
  base: 40000
  models:
    - {id: 1, length: 66}
    - {id: 103, length: 50}
    - {id: 121, length: 30}
    - {id: 123, length: 24}
registers:
  # model 1: common
  - {name: common_device_address, model: 1, offset: 66, table: holding, type: uint16,
     description: 'Modbus device address (DA)'}
  # model 103: three-phase inverter
  - {name: pv_inverter_power, model: 103, offset: 14, table: holding, type: int16, unit: W,
     min: -1000000, max: 1000000, scale_register: pv_inverter_power_sf,
     description: 'W, AC power, positive = generation'}
  - {name: pv_inverter_power_sf, model: 103, offset: 15, table: holding, type: int16, description: 'W_SF'}
  - {name: pv_inverter_energy, model: 103, offset: 24, table: holding, type: uint32, unit: Wh, min: 0,
     scale_register: pv_inverter_energy_sf, description: 'WH, AC energy (acc32)'}
  - {name: pv_inverter_energy_sf, model: 103, offset: 26, table: holding, type: int16, description: 'WH_SF'}
  - {name: pv_inverter_state, model: 103, offset: 38, table: holding, type: uint16,
     description: 'St (1 off, 2 sleeping, 3 starting, 4 MPPT, 5 throttled, 6 shutting down, 7 fault, 8 standby)'}
  # model 121: basic settings
  - {name: pv_inverter_w_max, model: 121, offset: 2, table: holding, type: uint16, unit: W,
     scale_register: pv_inverter_w_max_sf, description: 'WMax, the maximum power output: 100 % of WMaxLimPct'}
  - {name: pv_inverter_w_max_sf, model: 121, offset: 22, table: holding, type: int16, description: 'WMax_SF'}
  # model 123: immediate controls
  - {name: pv_limit_pct, model: 123, offset: 5, table: holding, type: uint16, unit: '%', access: rw,
     min: 0, max: 100, scale_register: pv_limit_sf,
     description: 'WMaxLimPct, the power output limit in % of WMax (applies while WMaxLim_Ena = 1)'}
  - {name: pv_limit_revert_s, model: 123, offset: 7, table: holding, type: uint16, unit: s, access: rw,
     description: 'WMaxLimPct_RvrtTms, the limit is dropped after this many seconds without a write (0 = never)'}
  - {name: pv_limit_enable, model: 123, offset: 9, table: holding, type: uint16, access: rw, min: 0, max: 1,
     description: 'WMaxLim_Ena (0 disabled, 1 enabled)'}
  - {name: pv_limit_sf, model: 123, offset: 23, table: holding, type: int16, description: 'WMaxLimPct_SF'}
