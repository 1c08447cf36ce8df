"""The IPMA client: one GET of the daily city forecast under one total deadline (I/O).

httpx over asyncio: the deadline is an `asyncio.timeout` around the whole exchange (name lookup, TCP,
TLS, status line, headers, body), however slowly a server sends them, and a stop cancels it at once;
proxies from the environment (HTTPS_PROXY, NO_PROXY) are honoured; no redirects are followed; the body
is read up to `MAX_BODY_BYTES`. Every failure is a `ForecastError` whose kind says what went wrong.
"""

from __future__ import annotations

import asyncio
import ssl

import httpx

from controller.daemon.forecast.errors import ForecastError, ForecastErrorKind, short
from controller.daemon.forecast.ipma import DAILY_PATH, MAX_BODY_BYTES, IpmaDaily, parse_daily

HEADERS = {"Accept": "application/json", "Accept-Encoding": "identity",
           "User-Agent": "vrfb-ems (night-charge forecast)"}  # fmt: skip


def daily_url(base_url: str, location_id: int) -> str:
    return base_url.rstrip("/") + DAILY_PATH.format(location_id=location_id)


async def fetch_daily(base_url: str, location_id: int, timeout_s: float) -> IpmaDaily:
    """GET and validate the daily city forecast of `location_id`, all within `timeout_s` [s].

    `timeout_s` is one deadline for the whole exchange: the connection (name lookup, TCP, TLS), the
    status line and headers, and the body, however slowly a server sends them. Raises ForecastError on
    every failure, raised from the original exception where there is one.
    """
    url = daily_url(base_url, location_id)
    status, phrase, headers, body = await get_within(url, HEADERS, MAX_BODY_BYTES, timeout_s)
    return parse_daily(status, phrase, headers.get("content-type", ""), body, short(url), location_id)


async def get_within(
    url: str, headers: dict[str, str], max_body_bytes: int, timeout_s: float
) -> tuple[int, str, dict[str, str], bytes]:
    """`http_get` under one deadline of `timeout_s` [s] for the whole exchange; ForecastError (timeout)
    when it passes."""
    try:
        async with asyncio.timeout(timeout_s):
            return await http_get(url, headers, max_body_bytes)
    except TimeoutError as exc:
        raise ForecastError(
            ForecastErrorKind.TIMEOUT, f"no complete answer from {short(url)} within {timeout_s:g} s"
        ) from exc


async def http_get(
    url: str, headers: dict[str, str], max_body: int
) -> tuple[int, str, dict[str, str], bytes]:
    """One GET: (status, reason phrase, headers lower-cased, body of at most `max_body` bytes).

    No deadline of its own: the caller's `asyncio.timeout` bounds it. Raises ForecastError (bad-url,
    network, tls; not-json for a body too large).
    """
    shown = short(url)
    try:
        async with (
            httpx.AsyncClient(timeout=None, follow_redirects=False, trust_env=True) as client,
            client.stream("GET", url, headers=headers) as response,
        ):
            body = bytearray()
            async for chunk in response.aiter_raw():
                body += chunk
                if len(body) > max_body:
                    raise ForecastError(
                        ForecastErrorKind.NOT_JSON, f"the body from {shown} exceeds {max_body} bytes"
                    )
            fields = {k.lower(): v for k, v in response.headers.items()}
            return response.status_code, response.reason_phrase, fields, bytes(body)
    except ForecastError:
        raise
    except (httpx.InvalidURL, httpx.UnsupportedProtocol, ValueError, UnicodeError) as exc:
        raise ForecastError(ForecastErrorKind.BAD_URL, f"{shown!r}: {short(str(exc), 99)}") from exc
    except httpx.HTTPError as exc:  # connect, read, write, protocol: TLS when an SSL error is the cause
        if any(isinstance(e, ssl.SSLError) for e in _causes(exc)):
            raise ForecastError(
                ForecastErrorKind.TLS, f"TLS failure with {shown}: {short(str(exc), 99)}"
            ) from exc
        raise ForecastError(ForecastErrorKind.NETWORK, f"cannot get {shown}: {_os_error(exc)}") from exc
    except OSError as exc:
        raise ForecastError(ForecastErrorKind.NETWORK, f"cannot reach {shown}: {_os_error(exc)}") from exc


def _causes(exc: BaseException) -> list[BaseException]:
    out, seen = [], set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        out.append(e)
        e = e.__cause__ or e.__context__
    return out


def _os_error(exc: BaseException) -> str:
    if isinstance(exc, asyncio.IncompleteReadError):
        return f"connection closed after {len(exc.partial)} of {exc.expected} bytes"
    return short(str(exc) or type(exc).__name__, 120)
