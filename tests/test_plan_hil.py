"""HIL of scm-rr-plan: the daemon and the software plant as processes on the stepped clock, over the
night's IPMA forecast update, with a tariff that prices nothing before 3 January: the plan fails and the
paper's rule holds (plan.fallback), then plans are made and followed, and the run matches the simulation."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # real processes: left out by `tasks.py test --fast`

ROOT = Path(__file__).resolve().parents[1]
BI_DAILY = ROOT / "config" / "examples" / "tariff-pt-bi-daily.yaml"


def test_a_stepped_run_falls_back_without_a_plan_then_follows_the_plans(tmp_path: Path) -> None:
    text = BI_DAILY.read_text(encoding="utf-8")
    text = text.replace("tariff:", "setpoints:\n  plan:\n    forecast: ipma-class\ntariff:", 1)
    text = text.replace("    - type: bi-horario", "    - from: 2018-01-03\n      type: bi-horario")
    assert "from: 2018-01-03" in text and "forecast: ipma-class" in text
    config = tmp_path / "late-tariff.yaml"
    config.write_text(text, encoding="utf-8")
    out = tmp_path / "hil"
    done = subprocess.run(
        [sys.executable, "-m", "controller.cli", "hil", "--config", str(config), "--strategy", "scm-rr-plan",
         "--start", "2018-01-02T18:00:00+00:00", "--hours", "9", "--out", str(out)],
        capture_output=True, text=True, timeout=900, check=False, cwd=ROOT,
    )  # fmt: skip
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    events = [
        json.loads(line) for line in (out / "daemon.log").read_text().splitlines() if line.startswith("{")
    ]
    plans = [e for e in events if e.get("event") in ("plan.updated", "plan.fallback")]
    midnight = "2018-01-03T00:00"
    fallbacks = [e for e in plans if e["event"] == "plan.fallback"]
    assert fallbacks and all("does not price the step" in e["reason"] for e in fallbacks)
    assert plans[0]["event"] == "plan.fallback" and plans[-1]["event"] == "plan.updated"
    assert sum(e["event"] == "plan.updated" for e in plans) >= 12  # every 15 min from midnight to 03:00
    with sqlite3.connect(out / "telemetry.sqlite") as db:
        modes = dict(db.execute("select mode, count(*) from cycles group by mode").fetchall())
        first_planned = db.execute("select min(t_utc) from cycles where mode = 'plan-charge'").fetchone()[0]
    assert modes.get("plan-charge", 0) > 0 and first_planned >= 1514937600.0, midnight  # only once planned
    verdict = json.loads((out / "hil_vs_sim.json").read_text())["verdict"]
    assert verdict["pass"], verdict
    report = subprocess.run(
        [sys.executable, "-m", "controller.cli", "report", "--db", str(out / "telemetry.sqlite"),
         "--out", str(tmp_path / "report"), "--daily-after", "0.1", "--no-plots", "--export", "none"],
        capture_output=True, text=True, timeout=300, check=False, cwd=ROOT,
    )  # fmt: skip
    assert report.returncode == 0, report.stderr
    days = (tmp_path / "report" / "daily.csv").read_text().splitlines()
    header, rows = days[0].split(","), [d.split(",") for d in days[1:]]
    charged = sum(float(r[header.index("plan_charge_min")]) for r in rows)
    assert charged == pytest.approx(modes["plan-charge"] * 2.0 / 60.0, abs=0.2)  # the report shows the plan
