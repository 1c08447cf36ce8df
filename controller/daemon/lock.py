"""One controller per data folder and per device: exclusive locks held for the daemon's whole life.

Two `vrfb-ems run` on one data folder would both command the battery and write the same telemetry
slots; two on one inverter, whatever their folders, would fight over its setpoint. So the daemon (and
`commission`, anything that writes a device) takes

- `DataDirLock`: an exclusive `flock` on `vrfb-ems.lock` in its data folder;
- `DeviceLock`: an exclusive `flock` per device it writes, keyed by the device's address (host, port and
  unit; a serial line's real path and unit), in every lock folder of the machine it can reach
  (`lock_folders`): the service's runtime folder (``$RUNTIME_DIRECTORY``, ``/run/vrfb-ems``), the
  user's (``$XDG_RUNTIME_DIR/vrfb-ems``) and a folder shared by every user under the temporary folder.
  A lock file another user made is locked through a read-only descriptor, so a run by hand beside the
  service is refused too.

Each lock file holds the holder's PID and data folder; a second process is refused naming them. The
kernel releases a lock when its process ends, however it ends (SIGKILL and power cuts included), so a
stale file never blocks a restart: a dead holder's lock is simply taken over.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import re
import stat
import tempfile
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from config.schema import Config, DeviceEndpoint

LOCK_FILE = "vrfb-ems.lock"
LOCK_DIRS_ENV = "VRFB_EMS_LOCK_DIRS"  # the lock folders, ':'-separated, instead of `lock_folders()`
SHARED_DIR = "vrfb-ems-devices"  # under the temporary folder, sticky and writable by all


class DataDirInUse(OSError):
    """The data folder is locked by another running daemon."""


class DeviceInUse(OSError):
    """A device is commanded by another running vrfb-ems."""


class DataDirLock:
    """Holds the lock until `release()` (or the end of the process)."""

    def __init__(self, data_dir: Path) -> None:
        self.path = data_dir / LOCK_FILE
        self.pid_written = True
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
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()}\n".encode())
        except OSError as exc:  # a full or read-only disk: the lock holds all the same, without the PID
            if exc.errno not in (errno.ENOSPC, errno.EROFS, errno.EDQUOT):
                os.close(fd)
                raise
            self.pid_written = False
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


@dataclass(frozen=True)
class DeviceKey:
    """A device a controller writes, by its address: who else commands it is found by this."""

    role: str  # the unit's name (inverter, inverter-2)
    where: str  # host:port or the serial line's real path
    unit: int  # the Modbus device id

    @property
    def file_name(self) -> str:
        return "device-" + re.sub(r"[^A-Za-z0-9.-]+", "_", f"{self.where}-unit{self.unit}") + ".lock"

    def describe(self) -> str:
        return f"the {self.role} at {self.where} unit {self.unit}"


def device_key(role: str, endpoint: DeviceEndpoint) -> DeviceKey:
    """The key of an endpoint: ``localhost`` is 127.0.0.1; a serial line by its real path."""
    if endpoint.transport == "rtu":
        return DeviceKey(role, os.path.realpath(endpoint.serial_port or ""), endpoint.device_id)
    name = endpoint.host.strip().lower().strip("[]")
    if name in ("localhost", "localhost.localdomain", "::1", "0:0:0:0:0:0:0:1"):
        name = "127.0.0.1"
    return DeviceKey(role, f"{name}:{endpoint.port}", endpoint.device_id)


def written_devices(config: Config) -> list[DeviceKey]:
    """The devices a controller of `config` writes: its battery inverters."""
    return [device_key(str(unit.name), unit) for unit in config.devices.inverters()]


def lock_folders() -> list[Path]:
    """The machine's lock folders, in order: ``$VRFB_EMS_LOCK_DIRS`` when set, else the service's runtime
    folder, the user's runtime folder and the shared one under the temporary folder (those that are or
    can be made)."""
    given = os.environ.get(LOCK_DIRS_ENV)
    if given:
        return [Path(p) for p in given.split(":") if p]
    out: list[Path] = []
    runtime = os.environ.get("RUNTIME_DIRECTORY")  # systemd's RuntimeDirectory= (the first, if several)
    if runtime:
        out.append(Path(runtime.split(":")[0]))
    out.append(Path("/run/vrfb-ems"))
    user = os.environ.get("XDG_RUNTIME_DIR")
    if user:
        out.append(Path(user) / "vrfb-ems")
    out.append(Path(tempfile.gettempdir()) / SHARED_DIR)
    seen: list[Path] = []
    for p in out:
        if p not in seen:
            seen.append(p)
    return seen


class DeviceLock:
    """Exclusive locks on the devices a controller writes, in every lock folder it can reach; held until
    `release()` (or the end of the process). `DeviceInUse` naming the device and the holder otherwise."""

    def __init__(self, keys: Iterable[DeviceKey], *, data_dir: Path | None = None,
                 folders: Sequence[Path] | None = None) -> None:  # fmt: skip
        self._fds: list[int] = []
        self.paths: list[Path] = []
        holder = f"{os.getpid()} {'' if data_dir is None else os.path.abspath(data_dir)}\n".encode()
        try:
            for folder in lock_folders() if folders is None else folders:
                usable = _usable_folder(folder)
                for key in keys:
                    if usable:
                        self._take(folder / key.file_name, key, holder, create=True)
                    elif (folder / key.file_name).is_file():  # another user's folder: lock what is there
                        self._take(folder / key.file_name, key, holder, create=False)
        except BaseException:
            self.release()
            raise

    def _take(self, path: Path, key: DeviceKey, holder: bytes, *, create: bool) -> None:
        try:
            fd = os.open(path, (os.O_RDWR | os.O_CREAT) if create else os.O_RDONLY, 0o644)
        except PermissionError:
            if not create:
                return
            fd = os.open(path, os.O_RDONLY)  # another user's file in a shared folder
        except OSError:
            return  # a folder this process cannot use: the others still hold
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            who = _holder(fd)
            os.close(fd)
            raise DeviceInUse(
                f"{key.describe()} is commanded by another vrfb-ems ({who}; lock {path}): one controller "
                "per device; stop it first"
            ) from None
        except OSError:
            os.close(fd)
            return
        with contextlib.suppress(OSError):  # read-only descriptor or a full disk: the lock holds anyway
            os.ftruncate(fd, 0)
            os.write(fd, holder)
        self._fds.append(fd)
        self.paths.append(path)

    def release(self) -> None:
        """Give the locks up (idempotent); the files stay (removing them would race with a new holder)."""
        fds, self._fds = self._fds, []
        for fd in fds:
            with contextlib.suppress(OSError):
                os.close(fd)


def _usable_folder(folder: Path) -> bool:
    """The folder exists (made when it can be: the shared one sticky and open to all), and is writable."""
    try:
        if not folder.is_dir():
            if not (folder.parent.is_dir() and os.access(folder.parent, os.W_OK | os.X_OK)):
                return False
            folder.mkdir(exist_ok=True)
            # the shared folder open to every user (sticky), the service's readable by all (a run by hand
            # must see its locks), a user's own private
            mode = 0o1777 if folder.name == SHARED_DIR else 0o755 if folder.parent == Path("/run") else 0o700
            os.chmod(folder, mode)
        mode = folder.stat().st_mode
        return stat.S_ISDIR(mode) and os.access(folder, os.W_OK | os.X_OK)
    except OSError:
        return False


def _holder(fd: int) -> str:
    try:
        text = os.pread(fd, 512, 0).decode("utf-8", errors="replace").strip()
    except OSError:
        text = ""
    pid, _, data_dir = text.partition(" ")
    if not pid.isdigit():
        return "PID unknown"
    return f"PID {pid}" + (f", data folder {data_dir}" if data_dir else "")
