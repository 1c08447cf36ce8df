"""Commissioning: the tools that confirm a site's devices before the controller drives them.

`vrfb-ems probe` (drivers/probe.py) reads every register of a device's map once; `vrfb-ems run --shadow`
(controller/daemon/shadow.py) runs the whole loop without a write to the inverter; `vrfb-ems commission`
steps the inverter with the daemon stopped and judges its answer: `procedure.py` runs the steps (I/O),
`analysis.py` measures them (pure), `cli.py` holds the command handlers. How to use them on a site:
deploy/README.md, "Commissioning".
"""
