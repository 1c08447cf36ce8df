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


@contextlib.contextmanager
def listening_socket(host: str = "127.0.0.1") -> Iterator[socket.socket]:
    """A TCP socket bound to a free port on `host` and listening, for a child to serve on (`activated`):
    the port is held from the moment it is chosen, so no other process can take it."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        s.listen(16)
        yield s


_ACTIVATE = (
    "import os, sys; os.dup2(int(sys.argv[1]), 3); "
    "os.environ.update(LISTEN_PID=str(os.getpid()), LISTEN_FDS='1'); "
    "os.execv(sys.executable, [sys.executable, *sys.argv[2:]])"
)


def activated(sock: socket.socket, python_args: list[str]) -> tuple[list[str], tuple[int, ...]]:
    """`python ARGS` started as systemd socket activation starts a service: `sock` as fd 3,
    $LISTEN_PID its own PID, $LISTEN_FDS=1. Returns the command and the descriptors to pass."""
    import sys

    fd = sock.fileno()
    return [sys.executable, "-c", _ACTIVATE, str(fd), *python_args], (fd,)
