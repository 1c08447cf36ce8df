# The reference site as it is wired: three-phase, the two PV arrays metered apart (3.5 kWp poly, 3.2 kWp
# mono), one Circutor CVM-1D per phase at the grid connection (single-phase analysers), and the VRFB behind
# three single-phase Ingeteam INGECON SUN STORAGE 1Play units, one per phase, on the battery's one BMS.
#
# The units are rated 3 kW each: two of them carry the battery's 5 kW either way (N+1), so the site keeps
# its full power with one unit out, and the offline simulation of the site (the battery's limits) is the
# same whichever unit is out.
#   vrfb-ems check-config config/examples/three-inverters.yaml
#   vrfb-ems hil --config config/examples/three-inverters.yaml --hours 1 --fault-at 0.5:inverter-2:silent \
#     --out out/three-inverters
# Host and ports point at the software plant (`vrfb-ems plant --config` this file): the meters behind its
# RS-485 gateway, each with its own device id; each unit on its own port, as each 1Play has its own
# Ethernet interface (units behind one gateway would share its link: a silent one would hold the others
# up for its request timeout whenever the driver tries it again).
devices:
  pv_meters:
    - {name: pv-poly, map: circutor-cvm-1d, port: 5020, device_id: 1, nameplate_w: 3500, phase: L1}
    - {name: pv-mono, map: circutor-cvm-1d, port: 5020, device_id: 5, nameplate_w: 3200, phase: L2}
  grid_meters:
    - {name: grid-l1, map: circutor-cvm-1d, port: 5020, device_id: 2, phase: L1}
    - {name: grid-l2, map: circutor-cvm-1d, port: 5020, device_id: 3, phase: L2}
    - {name: grid-l3, map: circutor-cvm-1d, port: 5020, device_id: 4, phase: L3}
  battery_inverters:
    - {name: inverter-1, map: ingeteam-sun-storage, port: 5021, device_id: 1, phase: L1, rated_power_w: 3000}
    - {name: inverter-2, map: ingeteam-sun-storage, port: 5022, device_id: 1, phase: L2, rated_power_w: 3000}
    - {name: inverter-3, map: ingeteam-sun-storage, port: 5023, device_id: 1, phase: L3, rated_power_w: 3000}
  soc_source: shared          # one battery, one BMS: the SOC is the median of the units' readings
  on_unit_fault: redistribute # a unit out: the other two carry the command within their 3 kW
  split: per-phase            # the command shared so that the phases' grid exchanges come out even
