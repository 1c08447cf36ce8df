"""The decisions file in the data folder: the decisions of the last nights and the good forecasts the
last-good fallback may use, written atomically (I/O)."""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

from pydantic import ValidationError

from controller.daemon.forecast.decision import ForecastDecision, GoodForecast, iso_or_none, parse_utc
from controller.daemon.forecast.errors import short
from controller.daemon.forecast.ipma import IpmaDaily

DECISIONS_FILE = "forecast-decisions.json"
KEEP_DECISIONS = 30  # decisions kept in the file, newest nights
KEEP_FORECASTS = 5  # good raw forecasts kept for the last-good fallback (IPMA covers 5 days)
STATE_VERSION = 1


@dataclass(frozen=True, slots=True)
class PersistedState:
    decisions: dict[dt.date, ForecastDecision]
    recent: tuple[GoodForecast, ...]  # newest first


def load_state(path: Path) -> PersistedState:
    """Read the decisions file; a missing file is an empty state, an unreadable one raises ValueError."""
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return PersistedState({}, ())
    except OSError as exc:
        raise ValueError(f"cannot read {path}: {exc.strerror or exc}") from exc
    try:
        obj = json.loads(data.decode("utf-8"))
        if not isinstance(obj, dict) or obj.get("version") != STATE_VERSION:
            raise ValueError(f"not a version {STATE_VERSION} decisions file")
        decisions = {d.date: d for d in (ForecastDecision.from_json(o) for o in obj.get("decisions", []))}
        recent = tuple(
            GoodForecast(
                parse_utc(o["fetched_at"]) or dt.datetime.now(dt.UTC), IpmaDaily.model_validate(o["forecast"])
            )
            for o in obj.get("recent_forecasts", [])
        )
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError, ValidationError) as exc:
        # any shape of damage (truncated, not UTF-8, nested 100000 deep, wrong types): start afresh
        raise ValueError(f"{path} is damaged: {type(exc).__name__}: {short(str(exc))}") from exc
    return PersistedState(decisions, recent)


def dump_state(state: PersistedState) -> str:
    decisions = sorted(state.decisions.values(), key=lambda d: d.date)[-KEEP_DECISIONS:]
    return json.dumps(
        {
            "version": STATE_VERSION,
            "decisions": [d.to_json() for d in decisions],
            "recent_forecasts": [
                {"fetched_at": iso_or_none(g.fetched_at), "forecast": g.daily.raw()}
                for g in state.recent[:KEEP_FORECASTS]
            ],
        },
        ensure_ascii=False,
        indent=1,
    )


def write_atomic(path: Path, text: str) -> None:
    """Replace `path` by `text` so that a reader (or a power cut) sees the old file or the new, never half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
