"""Ports for tests that need one where nothing answers.

A port picked as "free" and closed again is a race: by the time the test connects, another process may
have bound it. `refused_port()` holds the socket instead, bound and never listening, for the whole block:
a connection to it is refused at once, and no other process can take the port meanwhile.
"""

from __future__ import annotations

import contextlib
import socket
from collections.abc import Iterator


@contextlib.contextmanager
def refused_port(host: str = "127.0.0.1") -> Iterator[int]:
    """A TCP port on `host` that refuses connections while the block runs."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))  # no listen(): the kernel answers a connection with a reset
        yield int(s.getsockname()[1])
