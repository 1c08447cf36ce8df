"""How the HTTP endpoint takes a request in, so that slow or hostile clients cannot starve it (I/O).

- `read_head`: the request line and headers, whole, within `HEAD_DEADLINE_S` of the connection (the socket's
  timeout shrinks to the time left: a client sending a byte now and then gains nothing), within byte limits;
  with a token configured, the token is checked first: in the request line's ``?token=``, else in the
  ``Authorization`` header the moment that line arrives; nothing else of an unauthenticated request is
  looked at, and it is refused after `UNAUTHENTICATED_BYTES`. A method other than GET or HEAD, or a request
  line that is not one, is answered from the line alone (405, 400, 501: no headers read).
- `Slots`: the connections still sending their request (at most `MAX_PENDING`; a new one drops the oldest,
  which has had the longest to finish) apart from the requests being answered (at most `MAX_CLIENTS`, more
  closed at once). A connection holds an answering slot only once its request is complete, so clients
  that never finish theirs cannot take the slots that complete requests need.
"""

from __future__ import annotations

import contextlib
import enum
import hmac
import socket
import threading
import time
from dataclasses import dataclass
from http import HTTPStatus
from urllib.parse import parse_qs, urlsplit

import structlog

log = structlog.get_logger("vrfb_ems.metrics")

HEAD_DEADLINE_S = 2.0  # the request line and headers complete within this of the connection, or it is closed
MAX_CLIENTS = 16  # requests answered at once; a browser tab polls one at a time
MAX_PENDING = 32  # connections still sending their request; a new one beyond drops the oldest
REQUEST_LINE_BYTES = 8 * 1024  # longer: 414
MAX_HEAD_BYTES = 64 * 1024  # the request line and headers; more: 431
UNAUTHENTICATED_BYTES = 8 * 1024  # read without the token having been seen; more: 401
READ_BYTES = 4096
TOKEN_NEEDED = "a token is needed: Authorization: Bearer <token>\n"
HEADERS_READ_FOR = frozenset({"GET", "HEAD"})  # other methods are answered from the request line alone


class Verdict(enum.Enum):
    COMPLETE = "complete"  # the head is in (or the request line alone decides the answer)
    REFUSED = "refused"  # answered `status` without reading further: no token, too large
    TIMEOUT = "timeout"  # not complete by the deadline
    GONE = "gone"  # the client closed or reset the connection, or it was dropped for a newer one


@dataclass(frozen=True)
class Head:
    """What `read_head` took in. `data` holds the request line and headers (and whatever came after them
    in the same reads) when the verdict is COMPLETE."""

    verdict: Verdict
    data: bytes = b""
    method: str = ""
    target: str = ""
    status: int = 0
    text: str = ""
    error: str = ""


def read_head(sock: socket.socket, deadline: float, token: bytes | None) -> Head:
    """The request head from `sock`, by `deadline` (`time.monotonic`); `token`: the one every request needs,
    or None. Never raises for anything the client does."""
    buf = bytearray()
    start = 0  # where the next line not looked at yet begins
    method = target = ""
    line_seen, authenticated = False, token is None
    while True:
        while (end := buf.find(b"\n", start)) >= 0:
            line = bytes(buf[start:end]).rstrip(b"\r")
            start = end + 1
            if not line_seen:
                if len(line) > REQUEST_LINE_BYTES:
                    return _refused(HTTPStatus.REQUEST_URI_TOO_LONG, "request line too long\n")
                words = line.decode("iso-8859-1").split()
                if not 2 <= len(words) <= 3 or words[0] not in HEADERS_READ_FOR:
                    return Head(Verdict.COMPLETE, bytes(buf[:start]))  # 400, 405 or 501 from the line alone
                method, target, line_seen = words[0], words[1], True
                authenticated = authenticated or target_has_token(target, token)
            elif not line:  # the blank line: the head is complete
                if authenticated:
                    return Head(Verdict.COMPLETE, bytes(buf), method, target)
                return _refused(HTTPStatus.UNAUTHORIZED, TOKEN_NEEDED, method, target)
            elif not authenticated and line[:14].lower() == b"authorization:":
                if not bearer_matches(line[14:].decode("iso-8859-1"), token):
                    return _refused(HTTPStatus.UNAUTHORIZED, TOKEN_NEEDED, method, target)
                authenticated = True
        if not line_seen and len(buf) > REQUEST_LINE_BYTES:
            return _refused(HTTPStatus.REQUEST_URI_TOO_LONG, "request line too long\n")
        if not authenticated and len(buf) > UNAUTHENTICATED_BYTES:
            return _refused(HTTPStatus.UNAUTHORIZED, TOKEN_NEEDED, method, target)
        if len(buf) > MAX_HEAD_BYTES:
            return _refused(HTTPStatus.REQUEST_HEADER_FIELDS_TOO_LARGE, "request headers too large\n", method)
        left = deadline - time.monotonic()
        if left <= 0:
            return Head(Verdict.TIMEOUT)
        try:
            sock.settimeout(left)
            data = sock.recv(READ_BYTES)
        except TimeoutError:
            return Head(Verdict.TIMEOUT)
        except OSError as exc:
            return Head(Verdict.GONE, error=type(exc).__name__)
        if not data:
            return Head(Verdict.GONE, error="closed")
        buf += data


def _refused(status: int, text: str, method: str = "", target: str = "") -> Head:
    return Head(Verdict.REFUSED, method=method, target=target, status=int(status), text=text)


def target_has_token(target: str, token: bytes | None) -> bool:
    """Whether a request target's ``?token=`` is `token`."""
    try:
        query = urlsplit(target).query
    except ValueError:  # not a URL (an unclosed IPv6 bracket): no token in it
        return False
    return query_has_token(query, token)


def query_has_token(query: str, token: bytes | None) -> bool:
    """Whether a query string's ``token`` is `token`."""
    offered = (parse_qs(query).get("token") or [""])[0]
    return token is not None and bool(offered) and hmac.compare_digest(offered.encode(), token)


def bearer_matches(value: str, token: bytes | None) -> bool:
    """Whether an ``Authorization`` header's value is ``Bearer <token>``."""
    value = value.strip()
    offered = value[7:].strip() if value[:7].lower() == "bearer " else ""
    return token is not None and bool(offered) and hmac.compare_digest(offered.encode(), token)


def send_quietly(sock: socket.socket, data: bytes) -> None:
    """`data` to a client as far as its socket takes it at once; nothing if it cannot (a parting word)."""
    try:
        sock.settimeout(0.0)
        sock.send(data)
    except OSError:
        pass


class Slots:
    """Connections reading their request, oldest first, apart from requests being answered.

    `arrive` (the accepting thread) registers a new connection, dropping the oldest still reading when
    `max_pending` are; `serve` (the connection's thread, once its request is in) moves it to the answered
    ones, or says no when `max_serving` are answered already; `leave` before its socket is closed. The
    dropping thread shuts a socket down (its reader wakes up with nothing) under the lock, and the owner
    leaves under it before closing the socket, so a socket is never shut down after its close.
    """

    def __init__(self, max_pending: int = MAX_PENDING, max_serving: int = MAX_CLIENTS) -> None:
        self.max_pending, self.max_serving = max_pending, max_serving
        self._pending: dict[socket.socket, float] = {}  # socket -> accepted at (monotonic), oldest first
        self._serving: set[socket.socket] = set()
        self._lock = threading.Lock()

    def arrive(self, sock: socket.socket) -> float:
        """Register a connection just accepted; its request's deadline runs from the time returned."""
        with self._lock:
            while len(self._pending) >= self.max_pending:
                oldest = next(iter(self._pending))
                del self._pending[oldest]
                _shut(oldest)
                log.debug("http_connection_dropped", reason="a newer connection", pending=self.max_pending)
            accepted = time.monotonic()
            self._pending[sock] = accepted
            return accepted

    def deadline(self, sock: socket.socket) -> float | None:
        """When `sock`'s request head must be in; None for a connection dropped already."""
        with self._lock:
            accepted = self._pending.get(sock)
        return None if accepted is None else accepted + HEAD_DEADLINE_S

    def serve(self, sock: socket.socket) -> bool:
        """Whether `sock`'s complete request may be answered now."""
        with self._lock:
            if self._pending.pop(sock, None) is None or len(self._serving) >= self.max_serving:
                return False
            self._serving.add(sock)
            return True

    def leave(self, sock: socket.socket) -> None:
        with self._lock:
            self._pending.pop(sock, None)
            self._serving.discard(sock)

    def drop_pending(self) -> None:
        """Shut down every connection still reading its request (the server closes)."""
        with self._lock:
            for sock in self._pending:
                _shut(sock)
            self._pending.clear()

    @property
    def counts(self) -> tuple[int, int]:
        """(connections reading their request, requests being answered)."""
        with self._lock:
            return len(self._pending), len(self._serving)


def _shut(sock: socket.socket) -> None:
    with contextlib.suppress(OSError):  # closed by its client already
        sock.shutdown(socket.SHUT_RDWR)
