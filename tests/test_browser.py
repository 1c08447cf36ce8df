"""The live page in a real browser: Debian's headless Chromium against the software plant and the daemon on
loopback. The page's live SOC and PV are checked against the plant's truth at the same instant, the page
must update by itself, show today's curves and the night-charge decision, and a screenshot is saved.

Skipped, saying why, where no Chromium can be had (`.ci/run` installs ``chromium-headless-shell``).

The README's screenshot comes from the same harness over a longer window::

    .venv/bin/python -m tests.test_browser --start 2018-01-02T00:00:00Z --hours 15 --out docs/live-page.png
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import datetime as dt
import shutil
import sys
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from config import Config
from simulator.plant import Plant
from tests.browser import Browser, BrowserError, browser_unusable, find_chromium
from tests.ipma_server import IpmaServer
from tests.ports import listening_socket
from tests.test_daemon import config_doc, daemon, ipma_document, wait_for, write_yaml

pytestmark = pytest.mark.slow  # real processes or long runs: left out by `tasks.py test --fast`

WAIT_S = 120.0
START = dt.datetime(
    2018, 1, 2, 1, 20, tzinfo=dt.UTC
)  # the cloudy 2 January: decided at 01:30, charge at 02:00
HOURS = 0.75

CHROMIUM = find_chromium()


@pytest.fixture(scope="module")
def chromium() -> str:
    """The browser, once it has started and answered (else the test is skipped, saying why)."""
    why = browser_unusable(CHROMIUM)
    if why is not None or CHROMIUM is None:
        pytest.skip(why or "no browser")
    return CHROMIUM


@dataclass
class Seen:
    """What the page showed at one moment."""

    t_utc: float
    soc: float
    pv_w: float | None
    mode: str
    soc_points: int
    power_points: int
    forecast: dict[str, Any]


SEEN_JS = """(() => {
  const d = (id) => document.getElementById(id).dataset;
  return {t: d('soc').tUtc, soc: d('soc').value, pv: d('pv').value, mode: d('mode').value,
          socPoints: d('chart-soc').points, powerPoints: d('chart-power').points, forecast: {...d('forecast')},
          text: document.getElementById('soc').textContent};
})()"""


def seen(browser: Browser) -> Seen:
    raw = browser.evaluate(SEEN_JS)
    return Seen(float(raw["t"]), float(raw["soc"]), float(raw["pv"]) if raw["pv"] else None, raw["mode"],
                int(raw["socPoints"] or 0), int(raw["powerPoints"] or 0), raw["forecast"])  # fmt: skip


def healthy(port: int) -> bool:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=2) as reply:
            return bool(reply.status == 200)
    except OSError:
        return False


async def check_page(out: Path, start: dt.datetime, hours: float, screenshot: Path) -> tuple[Seen, Seen]:
    """Plant (stepped, in this process) + daemon (a process) serving the page on a socket this test
    holds (passed as systemd socket activation passes it); the page in
    Chromium once `hours` of plant time have run. Returns two views of the page, a poll apart."""
    assert CHROMIUM is not None
    truth: dict[float, tuple[float, float]] = {}  # t_utc -> (true SOC, PV [W]) at each tick
    with IpmaServer() as ipma, contextlib.ExitStack() as stack:
        ipma.daily(ipma_document(issued=dt.datetime(start.year, start.month, start.day, 0, 31, 2)))
        async with Plant(
            Config(), "stepped", start=start, meters_port=0, inverter_port=0, control_port=0
        ) as plant:
            tick = plant.tick

            def ticking(n: int = 1) -> Any:
                state = tick(n)
                truth[state.t_utc] = (state.soc, state.pv_w)
                return state

            plant.tick = ticking  # type: ignore[method-assign]
            first = plant.state
            truth[first.t_utc] = (first.soc, first.pv_w)
            listen = stack.enter_context(listening_socket())  # held: no other process can take the port
            port = listen.getsockname()[1]
            doc = config_doc(plant, out / "data", ipma.base_url, "scm-rr-wf")
            doc["observability"]["metrics_port"] = port
            cfg = write_yaml(out / "site.yaml", doc)
            ticks = round(hours * 3600.0 / 2.0)
            async with daemon(cfg, out / "daemon.log", listen=listen) as d:
                async with asyncio.timeout(WAIT_S + ticks / 20.0):  # 20 cycles a second at least
                    while plant.state.tick < ticks:
                        assert d.proc.returncode is None, d.log_text()
                        await asyncio.sleep(0.1)
                await wait_for("the page's endpoint", lambda: healthy(port), d)
                views = await asyncio.to_thread(_browse, port, screenshot)
                assert await d.stop() == 0, d.log_text()
    for view in views:  # the SOC and PV the page showed, against the plant at that very instant
        true_soc, true_pv = truth[view.t_utc]
        assert abs(view.soc - true_soc) <= 0.01, (view, true_soc)  # the register reads whole percent
        assert view.pv_w is not None and abs(view.pv_w - true_pv) <= max(0.02 * true_pv, 20.0), (
            view,
            true_pv,
        )
    return views[0], views[1]


def _browse(port: int, screenshot: Path) -> tuple[Seen, Seen]:
    assert CHROMIUM is not None
    with Browser(CHROMIUM, width=1280, height=1500) as browser:
        try:
            browser.open(f"http://127.0.0.1:{port}/")
            browser.wait_for("document.getElementById('soc').dataset.tUtc", timeout_s=WAIT_S)
            browser.wait_for("+document.getElementById('chart-soc').dataset.points > 10", timeout_s=WAIT_S)
            first = seen(browser)
            browser.wait_for(
                f"+document.getElementById('soc').dataset.tUtc > {first.t_utc}", timeout_s=WAIT_S
            )
            second = seen(browser)  # it updated by itself
            browser.screenshot(screenshot)
        except BrowserError as exc:
            raise AssertionError(f"{exc}\n{browser.stderr_tail()}") from exc
    return first, second


async def test_the_live_page_in_chromium_shows_the_plants_state_and_todays_curves(
    tmp_path: Path, chromium: str
) -> None:
    shot = tmp_path / "live-page.png"
    first, second = await check_page(tmp_path, START, HOURS, shot)
    assert second.t_utc > first.t_utc, "the page updates by itself"
    assert first.soc_points >= 10 and first.power_points == first.soc_points, "today's curves are drawn"
    assert first.forecast["decided"] == "yes" and first.forecast["charge"] == "true", "2 January is cloudy"
    assert second.mode in ("night-charge", "ramp"), "the night charge runs from 02:00"
    assert shot.stat().st_size > 20_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="A screenshot of the live page over a demo-week window.")
    parser.add_argument(
        "--start", default=START.isoformat(), help=f"plant start, ISO 8601 (default: {START})"
    )
    parser.add_argument("--hours", type=float, default=HOURS, help=f"plant hours before the shot ({HOURS})")
    parser.add_argument("--out", default="live-page.png", help="the PNG to write (default: live-page.png)")
    args = parser.parse_args(argv)
    if CHROMIUM is None:
        print("no headless Chromium: apt-get install chromium-headless-shell", file=sys.stderr)
        return 1
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        shot = Path(tmp) / "shot.png"
        first, _ = asyncio.run(check_page(Path(tmp), dt.datetime.fromisoformat(args.start), args.hours, shot))
        shutil.copyfile(shot, args.out)
    print(
        f"{args.out}: page at {dt.datetime.fromtimestamp(first.t_utc, dt.UTC).isoformat()}, SOC {first.soc}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
