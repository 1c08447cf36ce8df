"""One controller per data folder: an exclusive lock held for the daemon's whole life.

Two `vrfb-ems run` on one data folder would both command the battery and write the same telemetry
slots. The daemon takes an exclusive `flock` on `vrfb-ems.lock` in its data folder before it opens
anything else and writes its PID into the file; a second one is refused with that PID. The kernel
releases the lock when the process ends, however it ends (SIGKILL and power cuts included), so a stale
lock file never blocks a restart. The lock covers the data folder, not the devices: two daemons with
different data folders pointed at one inverter are not detected.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path

LOCK_FILE = "vrfb-ems.lock"


class DataDirInUse(OSError):
    """The data folder is locked by another running daemon."""


class DataDirLock:
    """Holds the lock until `release()` (or the end of the process)."""

    def __init__(self, data_dir: Path) -> None:
        self.path = data_dir / LOCK_FILE
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)  # close-on-exec: children do not inherit it
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _read_pid(fd)
            os.close(fd)
            who = f"PID {holder}" if holder is not None else "another process"
            raise DataDirInUse(
                f"the data folder {data_dir} is in use by another vrfb-ems run ({who}): "
                "one controller per battery; stop it first"
            ) from None
        except OSError:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd: int | None = fd

    def release(self) -> None:
        """Give the lock up (idempotent). The file stays: removing it would race with a new holder."""
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None


def _read_pid(fd: int) -> int | None:
    try:
        text = os.pread(fd, 32, 0).decode("ascii", errors="replace").strip()
        return int(text) if text.isdigit() else None
    except OSError:
        return None
