# vrfb-ems configuration: the University of Évora microgrid of Foles et al. (the reference site).
# Units are in the key names. Unknown keys are refused. Battery power: + = discharge, - = charge.
version: 1

site:
  name: UÉvora microgrid, Évora, Portugal
  latitude_deg: 38.5701
  longitude_deg: -7.9104
  altitude_m: 290
  timezone: Europe/Lisbon
  pv:
    nameplate_w: 6740          # 3.5 kWp poly + 3.2 kWp mono (rounded to the paper's 6740 W)
    tilt_deg: 35
    azimuth_deg: 180
    inverter_efficiency: 0.96
    temperature_coefficient_per_c: -0.004

battery:                        # redT VRFB 5 kW / 60 kWh, Ingeteam inverters
  capacity_wh: 66500            # measured useful capacity 66.5 +- 4 kWh
  charge_power_max_w: 5000
  discharge_power_max_w: 5000
  soc_min: 0.20                 # control window 20 % .. 70 %
  soc_max: 0.70
  ac_dc_efficiency: 0.88        # measured
  standby_w: 30
  initial_soc: 0.30             # start of an offline simulation
  capacity_soc_span: 0.85       # capacity_wh is delivered over this SOC span (85 % depth of discharge)
  dc_round_trip_efficiency: 0.771   # measured 77.1 +- 3.4 %

setpoints:
  strategy: scm-rr-wf           # scm | scm-rr | scm-rr-wf
  control_period_s: 2.0
  ramp_limit_pct_per_min: 10.0  # of the PV nameplate
  ramp_control:
    method: limiter             # limiter: bound the grid exchange's ramp | paper: the paper's flowchart
    soc_reserve: 0.05           # SOC kept from SCM at each end of the window, for ramp control (SCM 25-65 %)
    limiter_rate_fraction: 0.5  # the limiter ramps the grid at half the limit, and keeps it within half the
                                # limit of what was metered a window before: the rest is for the loop's delay
    window_s: 60                # the limit holds over any 60 s, as a utility's meter reads it
    pv_feedforward: 0.75        # on a PV edge, command for 75 % of its last change going on (0: off)
    scope: grid                 # grid: the grid exchange | pv_output: PV + battery alone (a PV plant's rule)
  moving_average_window_s: 20.0 # the paper method's PV moving average
  cloudy_weather_types: [4, 5, 14, 16, 17, 18]   # IPMA idWeatherType, paper Table 3 (bold)
  night_charge:
    power_w: 2700               # the paper's constant power; auto: what reaches target_soc by end_time
    decision_time: "01:30"
    start_time: "02:00"
    end_time: "08:00"
    target_soc: 0.50
    low_soc_trigger: null       # off; e.g. 0.22 also arms the charge when the SOC is near the lower limit
  grid:
    import_limit_w: null        # the contract's caps [W]: the battery holds them where it has power and
    export_limit_w: null        # energy, the night charge throttles under the import cap; null = none
    margin_w: 100               # aim this far inside a cap
  fallback_power_w: 0
