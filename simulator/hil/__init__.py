"""Hardware-in-the-loop runs: the software plant and the daemon as separate processes over Modbus TCP on
loopback, compared with the offline simulation of the same window and strategy.

`vrfb-ems hil` and `vrfb-ems demo` both go through `run_hil` (`run`):

1. a run folder with a configuration derived from the site's: the daemon's data in the folder and the
   IPMA base URL pointed at a loopback stand-in (`simulator.ipma_standin`) that serves the demo week's
   weather types as IPMA daily forecasts, each request getting the issue IPMA would have published last
   at the plant's time (so every night's forecast is fresh, as the daemon requires);
2. the plant process (`vrfb-ems plant`) on ports it binds itself and reports in a file, writing its true
   state every step (`plant-truth.csv`), then the daemon process (`vrfb-ems run`) on those ports, on the
   plant's stepped clock (deterministic: one control period per cycle) or a real-time or accelerated one
   (`processes`);
3. the offline simulation of the same window, strategy, initial SOC and forecast, and the comparison
   (`compare`, pure): `kpis.json` (from telemetry), `kpis-sim.json` and `hil_vs_sim.json`: SOC mean
   absolute error in percentage points, grid ramp violations and CRR of both, cycles, rows and overruns.
"""

from simulator.hil.compare import (
    HIL_RAMP_DEFINITIONS,
    OUTCOME_DEFINITION,
    RunRecord,
    Simulated,
    counts_agree,
    format_result,
    format_verdict,
    hil_vs_sim,
    verdict,
)
from simulator.hil.processes import (
    START_TIMEOUT_S,
    HilError,
    cli_command,
    free_port,
    plant_process,
    run_process,
    wait_for_plant,
    wait_for_ports,
)
from simulator.hil.run import DEFAULT_START, HilSpec, evaluate_run, run_config, run_hil
from simulator.ipma_standin import IpmaServer, ipma_daily_document

__all__ = [
    "DEFAULT_START",
    "HIL_RAMP_DEFINITIONS",
    "OUTCOME_DEFINITION",
    "START_TIMEOUT_S",
    "HilError",
    "HilSpec",
    "IpmaServer",
    "RunRecord",
    "Simulated",
    "cli_command",
    "counts_agree",
    "evaluate_run",
    "format_result",
    "format_verdict",
    "free_port",
    "hil_vs_sim",
    "ipma_daily_document",
    "plant_process",
    "run_config",
    "run_hil",
    "run_process",
    "verdict",
    "wait_for_plant",
    "wait_for_ports",
]
