device: ingeteam-sun-storage
description: >-
  Ingeteam INGECON SUN STORAGE 1Play battery inverter. Public: the input registers 15..78 and the holding
  registers 86 and 125 below (16-bit registers, function 04 and 03). Site-specific, NOT in any public
  document, to confirm on the real inverter before use: active_power_setpoint (holding 200) and
  available_charge_power / available_discharge_power (input 90 and 91); these addresses are free in the
  public map and are what the software plant serves. The device accepts very few TCP connections and
  answers stale frames to parallel requests: the driver serialises access per device. Some writes only
  update a stored value: every write is read back.
word_order: big
byte_order: big
read_count_max: 40
read_gap_max: 8
registers:
  - {name: inverter_status, table: input, address: 15, type: uint16, description: 'inverter status code'}
  - {name: battery_voltage, table: input, address: 17, type: uint16, scale: 0.1, unit: V, min: 0, max: 1000,
     description: 'battery voltage (V x10)'}
  - {name: battery_power, table: input, address: 19, type: int16, unit: W, min: -10000, max: 10000,
     description: 'battery power, positive = discharging'}
  - {name: soc, table: input, address: 20, type: uint16, unit: '%', min: 0, max: 100,
     description: 'battery state of charge'}
  - {name: soh, table: input, address: 21, type: uint16, unit: '%', min: 0, max: 100,
     description: 'battery state of health'}
  - {name: battery_status, table: input, address: 26, type: uint16, description: 'battery status code'}
  - {name: battery_temperature, table: input, address: 27, type: int16, scale: 0.1, unit: degC, min: -40,
     max: 100, description: 'battery temperature (degC x10)'}
  - {name: pv_power_1, table: input, address: 33, type: uint16, unit: W, min: 0, max: 20000,
     description: 'PV power (first reading)'}
  - {name: pv_power_2, table: input, address: 36, type: uint16, unit: W, min: 0, max: 20000,
     description: 'PV power (second reading)'}
  - {name: external_meter_power, table: input, address: 71, type: int16, unit: W, min: -30000, max: 30000,
     description: 'power at the inverter''s external meter, positive = import'}
  - {name: total_load_power, table: input, address: 78, type: uint16, unit: W, min: 0, max: 60000,
     description: 'total load power'}
  - name: available_charge_power
    table: input
    address: 90
    type: uint16
    unit: W
    min: 0
    max: 10000
    site_specific: true
    description: >-
      charge power the inverter can take now (shrinks near the SOC limits). Site-specific: no public
      document names this register; confirm address and meaning on the real inverter.
  - name: available_discharge_power
    table: input
    address: 91
    type: uint16
    unit: W
    min: 0
    max: 10000
    site_specific: true
    description: >-
      discharge power the inverter can give now (shrinks near the SOC limits). Site-specific: no public
      document names this register; confirm address and meaning on the real inverter.
  - {name: max_charge_current, table: holding, address: 86, type: uint16, unit: A, access: rw,
     unconfirmed: scaling, description: 'maximum battery charge current (scaling to confirm)'}
  - {name: minimum_soc, table: holding, address: 125, type: uint16, unit: '%', access: rw, min: 0, max: 100,
     description: 'minimum SOC the inverter discharges to'}
  - name: active_power_setpoint
    table: holding
    address: 200
    type: int16
    unit: W
    access: rw
    min: -6000
    max: 6000
    site_specific: true
    description: >-
      battery active-power command, positive = discharge. Site-specific: no public document names a
      setpoint register; this is the site's EMS interface, to confirm on the real inverter (address,
      sign, scaling, and the revert timeout after which the inverter falls back to 0 W).
