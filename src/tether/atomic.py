"""Writing files so that a crash leaves the old file or the new one, never half of either, and
clearing away the temporary files that killed writers leave behind."""

from __future__ import annotations

import contextlib
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

TMP_MARK = ".tmp-"  # a temporary of NAME is .NAME.tmp-PID (a file, or a folder being built)


def temporary_of(path: Path) -> Path:
    """The temporary that this process builds `path` in before renaming it into place."""
    return path.with_name(f".{path.name}{TMP_MARK}{os.getpid()}")


def check_writable(path: str | os.PathLike, name: str) -> Path:
    """`path` as a Path if a file can be written there, else a ConfigError naming the option (or
    argument) `name` and the path: what the command line says before any work. An output file's
    folder must exist already (it is never created on a guess); a file there is replaced."""
    from tether.errors import ConfigError

    path = Path(path)
    label = f"{name} {path}" if name else str(path)
    if path.is_dir():
        raise ConfigError(f"{label} is a folder; give a file name")
    folder = path.parent
    if not folder.is_dir():
        what = "is not a folder" if folder.exists() else "does not exist"
        raise ConfigError(f"{label}: folder {folder} {what}")
    if not os.access(folder, os.W_OK | os.X_OK):  # the rename into place needs the folder, not the file
        raise ConfigError(f"{label}: folder {folder} is not writable")
    return path


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike) -> Iterator[BinaryIO]:
    """A binary file that replaces `path` only when the block finishes without an exception. An
    error opening it names `path`, not the temporary."""
    path = Path(path)
    remove_stale_temporaries(path.parent, path.name)
    tmp = temporary_of(path)
    try:
        try:
            f = open(tmp, "wb")
        except OSError as e:  # OSError(errno, ...) is the matching subclass (FileNotFoundError, ...)
            raise OSError(e.errno, e.strerror, str(path)) from None
        with f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    if os.name == "posix":  # make the rename itself durable, not only the file's contents
        fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path) as f:
        f.write(data)


def remove_stale_temporaries(folder: str | os.PathLike, name: str | None = None) -> list[Path]:
    """Remove the temporaries in `folder` (of destination `name`, or of every destination) whose
    writer is gone: its PID is no live process, or that process started after the temporary was
    last written (the PID was reused). A live writer's temporary is kept, so two processes
    writing one destination never delete each other's work. Returns what was removed."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:  # no folder yet: nothing left behind in it
        return removed
    prefix = None if name is None else f".{name}{TMP_MARK}"
    for entry in entries:
        if not entry.name.startswith(".") or TMP_MARK not in entry.name:
            continue
        if prefix is not None and not entry.name.startswith(prefix):
            continue
        pid = entry.name.rsplit(TMP_MARK, 1)[1]
        if not pid.isdigit() or int(pid) == os.getpid():
            continue  # not one of ours; or this process's own, which its writer replaces
        try:
            written = entry.stat(follow_symlinks=False).st_mtime
        except OSError:
            continue  # gone already: its writer finished
        if _writer_alive(int(pid), written):
            continue
        try:
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path)
            else:
                os.unlink(entry.path)
        except FileNotFoundError:
            continue
        removed.append(Path(entry.path))
    return removed


def _writer_alive(pid: int, written: float) -> bool:
    """Whether process `pid` may still be writing a temporary last modified at `written`."""
    if os.name != "posix":
        return True  # no safe liveness probe (os.kill there terminates): keep everything
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # another user's process: alive
    except OSError:
        return True
    started = _process_start(pid)
    # the boot time /proc gives is whole seconds, so allow 2 s of slack either way
    return started is None or started <= written + 2.0


def _process_start(pid: int) -> float | None:
    """When process `pid` started (seconds since the epoch), where /proc says (Linux); else None."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
        boot = next(float(line.split()[1]) for line in Path("/proc/stat").read_text().splitlines()
                    if line.startswith("btime "))
        ticks = float(stat.rsplit(")", 1)[1].split()[19])  # field 22, starttime, after comm
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return None
