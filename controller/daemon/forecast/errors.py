"""Why no forecast could be had: `ForecastError` and its kinds; messages bounded to one short line."""

from __future__ import annotations

import enum


class ForecastErrorKind(enum.StrEnum):
    TIMEOUT = "timeout"
    TLS = "tls"
    NETWORK = "network"
    BAD_URL = "bad-url"
    HTTP_STATUS = "http-status"
    RATE_LIMITED = "rate-limited"  # HTTP 429 (Open-Meteo's free tier: per-IP limits a minute, hour, day)
    NOT_JSON = "not-json"
    SCHEMA = "schema"
    EMPTY = "empty"
    STALE = "stale"  # issued too long before the night, or no readable issue time (`freshness`)
    INTERNAL = "internal"


class ForecastError(Exception):
    """No usable forecast could be fetched; `kind` says why, `detail` says what exactly."""

    def __init__(self, kind: ForecastErrorKind, detail: str) -> None:
        self.kind, self.detail = kind, detail
        super().__init__(self.reason)

    @property
    def reason(self) -> str:
        return f"{self.kind.value}: {self.detail}"


def short(text: str, limit: int = 80) -> str:
    """`text` on one line and cut to `limit` characters: a message never repeats a huge input."""
    one = " ".join(str(text).split())
    return one if len(one) <= limit else one[: limit - 5] + "[...]"
