"""Benchmark: the planner's solve time (build + solve) for 48 h x 15 min (192 steps), the issue-20 goal
p99 < 200 ms.

    python benchmarks/planner_solve.py                   # 300 instances (~10 s)
    python benchmarks/planner_solve.py --instances 1000

Random realistic instances on the reference battery: a winter or summer day's PV (0-6.7 kW peak, a random
cloudiness per day), a household-and-office load (base, morning and evening peaks, noise), the ERSE
bi-horário or tri-horário daily prices or a random price per hour (some below zero; export at a share of
it, or for half of them a fixed feed-in price), a random SOC, caps on half of them. Each solve is timed
with time.perf_counter from `solve` called to the `Plan` returned (the build of the LP's matrices
included), on one thread (HiGHS `threads=1`). Prints one JSON line:

{"bench": "planner_solve", "steps": 192, "instances": 300, "p50_ms": ..., "p99_ms": ..., "max_ms": ...,
 "mean_ms": ..., "goal_p99_ms": 200, "lp_only": {"instances": ..., "p50_ms": ..., "p99_ms": ...},
 "with_binaries": {...}, "with_binaries_at_200ms_deadline": {"plans": ..., "errors": ...,
 "not_proven_optimal": ..., "worst_loss_eur": ...}}

"with_binaries": the instances with a step whose export price is positive and above its import price (here:
a fixed feed-in price above a dynamic import price), where the planner adds a binary per such step
(docs/planner.md); "with_binaries_at_200ms_deadline": the same instances solved again with a 200 ms
deadline (the best plan found in time): plans, PlanErrors, plans not proven optimal, and the worst
objective lost against the optimum [EUR over the 48 h].
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from controller.planner import REFERENCE_SITE_CURVE, PlanError, PlanInputs, solve

STEPS = 192


def instance(rng: np.random.Generator) -> PlanInputs:
    t = 1_798_156_800.0 + 900.0 * np.arange(STEPS) + 86400.0 * float(rng.integers(0, 365))
    hours = (t / 3600.0) % 24
    day = (np.arange(STEPS) // 96).astype(int)
    length = rng.uniform(9.0, 14.5)
    clear = np.clip(np.sin((hours - (12.5 - length / 2)) / length * np.pi), 0, None)
    cloud = rng.uniform(0.1, 1.0, 2)[day] * rng.uniform(0.7, 1.0, STEPS)
    pv = rng.uniform(3000, 6700) * clear * cloud
    morning, evening = (hours >= 7) & (hours < 9), (hours >= 18) & (hours < 22)
    base = rng.uniform(300, 900) + rng.uniform(0, 1500) * morning + rng.uniform(500, 2500) * evening
    load = base * rng.uniform(0.8, 1.2, STEPS)
    kind = rng.integers(0, 3)
    if kind == 0:  # bi-horário daily (vazio 22-08)
        imp = np.where((hours >= 22) | (hours < 8), 0.0958, 0.1815)
    elif kind == 1:  # tri-horário daily, winter
        ponta = ((hours >= 9) & (hours < 10.5)) | ((hours >= 18) & (hours < 20.5))
        imp = np.where((hours >= 22) | (hours < 8), 0.1073, np.where(ponta, 0.2336, 0.1710))
    else:  # dynamic: a random price per hour, some negative
        imp = np.repeat(rng.normal(0.14, 0.06, STEPS // 4), 4)
    capped = rng.random() < 0.5
    if kind == 2 and rng.random() < 0.5:  # a fixed feed-in price: above the dynamic import price at times
        export = np.full(STEPS, rng.uniform(0.03, 0.08))
    else:
        export = np.clip(imp, 0, None) * rng.uniform(0.0, 0.5)
    return PlanInputs(
        t_utc=t, load_w=load, pv_w=pv, import_price=imp,
        export_price=export, soc_now=float(rng.uniform(0.25, 0.65)),
        capacity_wh=66_500.0, capacity_soc_span=0.85, soc_min=0.20, soc_max=0.70, soc_reserve=0.05,
        charge_power_max_w=5000.0, discharge_power_max_w=5000.0, standby_w=30.0, curve=REFERENCE_SITE_CURVE,
        import_cap_w=float(rng.uniform(3000, 8000)) if capped else None,
        export_cap_w=float(rng.uniform(0, 3000)) if capped else None,
        throughput_eur_per_kwh=float(rng.uniform(0.0, 0.02)),
    )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--instances", type=int, default=300)
    parser.add_argument("--seed", type=int, default=20)
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    solve(instance(rng), 10.0)  # warm-up: imports, first allocation
    times, binaries, short = [], [], {"plans": 0, "errors": 0, "not_proven_optimal": 0, "worst_loss_eur": 0.0}
    for _ in range(args.instances):
        q = instance(rng)
        start = time.perf_counter()
        plan = solve(q, 10.0)
        times.append(time.perf_counter() - start)
        binaries.append(plan.binary_steps > 0)
        if plan.binary_steps:  # the same under the goal's 200 ms as a deadline: the best plan found in time
            try:
                quick = solve(q, 0.2)
            except PlanError:
                short["errors"] += 1
                continue
            short["plans"] += 1
            short["not_proven_optimal"] += quick.status.startswith("feasible")
            loss = round(quick.objective_eur - plan.objective_eur, 4)
            short["worst_loss_eur"] = max(short["worst_loss_eur"], loss)
    ms, mip = np.array(times) * 1000.0, np.array(binaries)

    def pct(a: np.ndarray, q: float) -> float | None:
        return round(float(np.percentile(a, q)), 2) if a.size else None

    def group(which: np.ndarray) -> dict[str, float | int | None]:
        return {"instances": int(which.sum()), "p50_ms": pct(ms[which], 50), "p99_ms": pct(ms[which], 99)}

    print(json.dumps({
        "bench": "planner_solve", "steps": STEPS, "instances": args.instances,
        "p50_ms": pct(ms, 50), "p99_ms": pct(ms, 99), "max_ms": round(float(ms.max()), 2),
        "mean_ms": round(float(ms.mean()), 2), "goal_p99_ms": 200,
        "lp_only": group(~mip), "with_binaries": group(mip), "with_binaries_at_200ms_deadline": short,
    }))  # fmt: skip


if __name__ == "__main__":
    main()
