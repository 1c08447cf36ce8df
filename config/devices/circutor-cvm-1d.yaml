device: circutor-cvm-1d
description: >-
  Circutor CVM-1D power analyser (PV meter and grid meter of the site), Modbus RTU over RS-485 or through
  an RS-485/TCP gateway. Confirmed from the public documentation: function 04 (input registers), every
  value a signed 32-bit integer in two registers, high word first, and the addresses below; at most 20
  values (40 registers) per request. Not confirmed for the 1D: the scaling, taken from the related
  CVM-MINI / CVM-C10 / CVM-C5 maps (V x10, mA, W, var, VA, PF x100, energy in Wh), and whether the
  undocumented registers inside the read block (0x08-0x0B, 0x10-0x11, 0x14-0x21) answer; set
  read_gap_max to 0 if the analyser refuses them. The related analysers report generated power as
  negative: on the PV meter, set invert_power on the endpoint so that generation reads positive.
word_order: big
byte_order: big
read_count_max: 40
read_gap_max: 16
registers:
  - name: voltage
    table: input
    address: 0x00
    type: int32
    unconfirmed: scaling V x10 (from the CVM-MINI / C10 / C5 maps)
    scale: 0.1
    unit: V
    min: 0
    max: 1000
    description: phase voltage (V x10)
  - name: current
    table: input
    address: 0x02
    type: int32
    unconfirmed: scaling mA (from the CVM-MINI / C10 / C5 maps)
    scale: 0.001
    unit: A
    min: 0
    max: 1000
    description: current (mA)
  - name: active_power
    table: input
    address: 0x04
    type: int32
    unconfirmed: scaling W and the sign of generated power (from the related maps)
    unit: W
    min: -200000
    max: 200000
    description: active power; negative when generated (related analysers)
  - name: reactive_power
    table: input
    address: 0x06
    type: int32
    unconfirmed: scaling var (from the CVM-MINI / C10 / C5 maps)
    unit: var
    min: -200000
    max: 200000
  - name: apparent_power
    table: input
    address: 0x0C
    type: int32
    unconfirmed: scaling VA (from the CVM-MINI / C10 / C5 maps)
    unit: VA
    min: 0
    max: 200000
  - name: power_factor
    table: input
    address: 0x0E
    type: int32
    unconfirmed: scaling x100 (from the CVM-MINI / C10 / C5 maps)
    scale: 0.01
    min: -1
    max: 1
    description: power factor (x100)
  - name: active_energy
    table: input
    address: 0x12
    type: int32
    unconfirmed: unit Wh (as on the CVM-C5)
    unit: Wh
    min: 0
    description: consumed active energy counter (Wh on the CVM-C5; unit to confirm on the 1D)
  - name: generated_active_energy
    table: input
    address: 0x22
    type: int32
    unconfirmed: unit Wh (as on the CVM-C5)
    unit: Wh
    min: 0
    description: generated active energy counter (Wh on the CVM-C5; unit to confirm on the 1D)
