"""Live setpoint edits: notice a changed YAML file (or SIGHUP), validate it, hand it to the loop.

An edit cannot hurt the running daemon:
- it is read only once the file has settled: unchanged (modification time, size, inode) for `settle_s`
  (1 s), so a file caught half-written is not applied (a limit of 1000 cut to 10 mid-write); a file that
  changes while it is read is read again later;
- any failure to read, decode, parse or validate it (not UTF-8, empty, truncated, invalid, a rule broken
  together with the running sections) is refused with one log line (`config_refused`: file, line, field,
  reason, and how many errors more) and the running configuration stays; `poll` never raises;
- a value that goes back to its default because its key disappeared from the file is named
  (`config_defaults_restored`), as well as every changed field (`config_applied`).

Setpoints and battery limits apply at the next cycle boundary; sections that the running daemon cannot
change in place (devices, telemetry, the plant, the site) are reported as needing a restart.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog
from pydantic import BaseModel, ValidationError

from config import Config, ConfigError, parse_model
from config.loader import MAX_FILE_BYTES, read_regular_file, short
from config.schema import RuleError

log = structlog.get_logger("vrfb_ems.config")

LIVE_SECTIONS = ("setpoints", "battery")
SETTLE_S = 1.0  # the file must be unchanged this long before it is read [s]

Signature = tuple[int, int, int] | None


def flatten(data: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(data, dict):
        out: dict[str, Any] = {}
        for key, value in data.items():
            out.update(flatten(value, f"{prefix}{key}."))
        return out
    return {prefix.rstrip("."): data}


def changed_fields(old: Config, new: Config) -> dict[str, tuple[Any, Any]]:
    a, b = flatten(old.model_dump(mode="json")), flatten(new.model_dump(mode="json"))
    return {k: (a.get(k), b.get(k)) for k in sorted(a.keys() | b.keys()) if a.get(k) != b.get(k)}


def explicit_fields(model: BaseModel, prefix: str = "") -> set[str]:
    """The dotted paths of the leaf fields that the file set (as opposed to defaults)."""
    out: set[str] = set()
    for name in model.model_fields_set:
        value = getattr(model, name)
        if isinstance(value, BaseModel):
            out |= explicit_fields(value, f"{prefix}{name}.")
        else:
            out.add(f"{prefix}{name}")
    return out


@dataclass
class Outcome:
    applied: dict[str, tuple[Any, Any]]
    needs_restart: dict[str, tuple[Any, Any]]
    error: ConfigError | None = None
    defaults_restored: tuple[str, ...] = ()


class ConfigWatcher:
    """Polled at each cycle boundary: a stat() per cycle, a read only when the file changed and settled.

    `clock` is a monotonic clock in seconds (the wall clock: files are written in wall time).
    """

    def __init__(
        self,
        path: str | Path,
        current: Config,
        *,
        settle_s: float = SETTLE_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.current = current
        self.settle_s = settle_s
        self._clock = clock
        self._explicit = explicit_fields(current)  # what the file in force set
        self._seen = self._signature()
        self._changed_at = -math.inf  # the file in force has settled
        self._pending = False
        self.reload_requested = False
        self.refused = 0
        self.applied = 0

    def _signature(self) -> Signature:
        try:
            st = os.stat(self.path)
        except OSError:
            return None
        return (st.st_mtime_ns, st.st_size, st.st_ino)

    def request_reload(self) -> None:
        """Called from the SIGHUP handler."""
        self.reload_requested = True

    def poll(self) -> Config | None:
        """The new configuration if the file changed into a valid one and settled, else None; never raises."""
        now = self._clock()
        sig = self._signature()
        if sig != self._seen:
            self._seen, self._changed_at, self._pending = sig, now, True
        if self.reload_requested:
            self.reload_requested, self._pending = False, True
        if not self._pending or now - self._changed_at < self.settle_s:
            return None
        self._pending = False
        try:
            outcome = self.reload()
        except Exception as exc:  # a bug here must not stop the control of the battery
            self._refuse(ConfigError(str(self.path), "", f"cannot be applied: {type(exc).__name__}: {exc}"))
            return None
        if outcome.error is not None or not outcome.applied:
            return None
        return self.current

    def reload(self) -> Outcome:
        """Read, validate and take the file now (no settling); refusals are logged, not raised."""
        sig = self._signature()
        name = str(self.path)
        try:  # a named pipe put in the file's place is refused, not waited on by the control loop
            data = read_regular_file(self.path, MAX_FILE_BYTES + 1)
        except OSError as exc:
            return self._refuse(ConfigError(name, "", f"cannot read the file: {exc.strerror or exc}"))
        if self._signature() != sig:  # written to while it was read: read it again once it settled
            self._seen, self._changed_at, self._pending = self._signature(), self._clock(), True
            return Outcome({}, {})
        try:
            new = parse_model(Config, data, name)
            merged = self.current.model_copy(update={"setpoints": new.setpoints, "battery": new.battery})
            _check_rules(merged, name)
        except ConfigError as exc:
            return self._refuse(exc)
        changes = changed_fields(self.current, new)
        live = {k: v for k, v in changes.items() if k.split(".", 1)[0] in LIVE_SECTIONS}
        later = {k: v for k, v in changes.items() if k not in live}
        explicit = explicit_fields(new)
        restored = tuple(k for k in live if k in self._explicit and k not in explicit)
        self._explicit = explicit
        if later:
            log.warning("config_needs_restart", file=name, fields=_fmt(later))
        if not live:
            if not later:
                log.info("config_unchanged", file=name)
            return Outcome({}, later)
        self.current = merged
        self.applied += 1
        log.info("config_applied", file=name, changed=_fmt(live))
        if restored:
            log.warning(
                "config_defaults_restored", file=name, fields=_fmt({k: live[k] for k in restored}),
                detail="these keys are no longer in the file: their defaults apply",
            )  # fmt: skip
        return Outcome(live, later, defaults_restored=restored)

    def _refuse(self, exc: ConfigError) -> Outcome:
        self.refused += 1
        log.error(
            "config_refused", file=exc.file, line=exc.line, field=exc.field, reason=exc.reason,
            more_errors=len(exc.issues) - 1, detail="the running setpoints stay",
        )  # fmt: skip
        return Outcome({}, {}, exc)


def _check_rules(merged: Config, name: str) -> None:
    """The file was valid alone; its live sections must also agree with the running sections that change
    only with a restart (the cross-field rules, e.g. daemon.shutdown_power_w within the battery limits)."""
    try:
        Config.model_validate(merged.model_dump())
    except ValidationError as exc:
        err = exc.errors()[0]
        rule = err.get("ctx", {}).get("error")
        if isinstance(rule, RuleError):
            field, reason = rule.broken[0]
        else:
            field, reason = ".".join(str(p) for p in err["loc"]), str(err["msg"])
        raise ConfigError(name, field, f"{reason} (with the running value, which needs a restart)") from exc


def _fmt(changes: dict[str, tuple[Any, Any]]) -> dict[str, str]:
    return {k: f"{short(repr(a))} -> {short(repr(b))}" for k, (a, b) in changes.items()}
