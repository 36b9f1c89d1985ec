"""Small shared helpers, one owner each: atomic writes, folder locks, fault injection, JSON, devices,
threads and denormals."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import math
import os
import secrets
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Literal

try:  # POSIX (Linux, macOS): the run and dataset locks; elsewhere they say so when taken
    import fcntl
except ImportError:  # pragma: no cover (Windows)
    fcntl = None

import numpy as np
import torch

# ---------------------------------------------------------------- fault injection
FAULT_ENV = "SOFTNERF_FAULT"
_fault_hits: dict[str, int] = {}


# SOFTNERF_FAULT is inert unless this names the test run that arms the hook
FAULT_ARMED_ENV = "SOFTNERF_FAULT_ARMED"


def fault_point(name: str) -> None:
    """A named point where a test can kill the process. Armed only while SOFTNERF_FAULT_ARMED names a
    test run (a variable a user would not leave exported by accident): then SOFTNERF_FAULT=NAME makes the
    process SIGKILL itself the first time it gets here, NAME@N the N-th time, NAME@N:TERM (or :INT) sends
    that signal once instead; a line on stderr says so first. No-op otherwise."""
    want = os.environ.get(FAULT_ENV)
    if not want or not os.environ.get(FAULT_ARMED_ENV):
        return
    target, _, nth = want.partition("@")
    if target != name:
        return
    nth, _, sig = nth.partition(":")  # NAME@N:TERM / :INT sends that signal instead (graceful stops)
    if (nth and not nth.isdigit()) or (sig and sig not in ("TERM", "INT")):
        raise ValueError(f"{FAULT_ENV}: expected NAME, NAME@N or NAME@N:TERM / :INT, got {want!r}")
    hits = _fault_hits[name] = _fault_hits.get(name, 0) + 1
    n = int(nth) if nth else 1
    if (sig and hits == n) or (not sig and hits >= n):
        print(f"softnerf: fault injection ({FAULT_ARMED_ENV}={os.environ[FAULT_ARMED_ENV]}): "
              f"SIG{sig or 'KILL'} at {name} #{hits}", file=sys.stderr, flush=True)  # fmt: skip
        os.kill(os.getpid(), getattr(signal, f"SIG{sig}") if sig else signal.SIGKILL)


class Interrupted(KeyboardInterrupt):
    """A long command stopped by SIGINT or SIGTERM after saving what it had: `exit_code` 130 or 143, and
    `message`, the one line to print."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.exit_code = 128 + int(signum)
        self.message = message


class StopRequest:
    """While active (a `with` block in the main thread), SIGINT and SIGTERM set `signum` instead of
    stopping the process, so that a loop can finish its step and save; a second signal stops at once."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: Any) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()


# ---------------------------------------------------------------- durable, umask-respecting writes
def current_umask() -> int:
    """The process's umask (read from /proc where it can be, so that no other thread sees it change)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_file_mode(path: Path) -> int:
    """The mode `open(path, "w")` would leave: an existing file keeps its mode, a new one gets
    0o666 less the umask."""
    try:
        return stat.S_IMODE(os.stat(path).st_mode)
    except FileNotFoundError:
        return 0o666 & ~current_umask()


def fsync_file(path: Path) -> None:
    """Flush a file's contents to the disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def fsync_dir(path: Path) -> None:
    """Flush a folder's entries (renames, new files) to the disk; a no-op where folders cannot be opened."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def temp_name(path: Path, suffix: str = ".tmp") -> Path:
    """A fresh hidden name next to `path`: .NAME.XXXXXXXX.tmp (see `leftover_temps`)."""
    path = Path(path)
    return path.parent / f".{path.name}.{secrets.token_hex(4)}{suffix}"


def make_temp_dir(path: Path, suffix: str = ".tmp") -> Path:
    """A new hidden folder next to `path` (.NAME.XXXXXXXX.tmp), with the mode `mkdir` gives (0o777 less
    the umask), unlike `tempfile.mkdtemp`'s 0o700."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        tmp = temp_name(path, suffix)
        try:
            tmp.mkdir(0o777)
            return tmp
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "cannot create a temporary folder", str(path.parent))


def leftover_temps(path: Path, suffixes: tuple[str, ...] = (".tmp",)) -> list[Path]:
    """The hidden temporaries `temp_name` makes for `path` (.NAME.XXXXXXXX.tmp), e.g. left by a killed
    run. Only call this while holding the lock of `path`: a live writer's are indistinguishable."""
    path = Path(path)
    if not path.parent.is_dir():
        return []
    prefix = f".{path.name}."
    found = []
    for entry in path.parent.iterdir():
        name = entry.name
        if not name.startswith(prefix):
            continue
        middle, dot, suffix = name[len(prefix) :].rpartition(".")
        random_part = len(middle) == 8 and all(c.isalnum() or c == "_" for c in middle)
        if dot and f".{suffix}" in suffixes and random_part:
            found.append(entry)
    return sorted(found)


def atomic_write(path: Path, write: Callable[[Path], None]) -> None:
    """Call `write(tmp)` on a temporary file next to `path`, then rename it onto `path`.

    A crash leaves either the old file or the new one, never half of one: the temporary is flushed to
    the disk before the rename, and the folder after it. The file gets the mode `open()` would give it
    (an existing file keeps its mode, a new one 0o666 less the umask). The fault point
    `write.NAME` (see `fault_point`) sits between the write and the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.is_dir() and not path.is_symlink():
        raise IsADirectoryError(errno.EISDIR, "is a folder, not a file", str(path))
    check_not_special(path)
    mode = default_file_mode(path)
    for _ in range(100):
        tmp = temp_name(path)
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            break
        except FileExistsError:
            continue
        except OSError as exc:  # name the file asked for, not the hidden temporary
            raise type(exc)(
                exc.errno, f"cannot write {path.name} here ({exc.strerror})", str(path.parent)
            ) from None
    else:
        raise FileExistsError(errno.EEXIST, "cannot create a temporary file", str(path.parent))
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, mode)
        fault_point(f"write.{path.name}")
        fsync_file(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda p: p.write_text(text))


_SPECIAL_FILES = (
    (stat.S_ISLNK, "is a symbolic link"),
    (stat.S_ISFIFO, "is a FIFO (named pipe)"),
    (stat.S_ISCHR, "is a character device"),
    (stat.S_ISBLK, "is a block device"),
    (stat.S_ISSOCK, "is a socket"),
)


class NotRegularFileError(FileExistsError):
    """An output path that exists as a symlink, FIFO, device or socket: never written through or
    replaced."""


def check_not_special(path: Path) -> None:
    """Refuse an output file `path` that exists as anything but a regular file or a folder: a symbolic
    link (dangling or not: writing would replace the link, or go wherever it points), a FIFO (a write
    would block), a character or block device (as root, `--json /dev/full` would replace the device
    node) or a socket. One `NotRegularFileError` naming the path."""
    try:
        mode = os.lstat(path).st_mode
    except FileNotFoundError:
        return
    except NotADirectoryError:
        return  # a parent is a file: said by the callers, which name that parent
    for test, what in _SPECIAL_FILES:
        if test(mode):
            raise NotRegularFileError(
                errno.EEXIST, f"{what}, not a regular file; refusing to write to it (give a new file name)",
                str(path),
            )  # fmt: skip


def check_output_file(path: Path, overwrite: bool = False, flag: str = "--out") -> None:
    """Before any long work: `path`, a file a command will write, is not a folder, symlink, FIFO or
    device (`check_not_special`), does not exist unless `overwrite` (the refusal names the option `flag`
    and `--overwrite`, the way out) and can be written (`check_writable`)."""
    path = Path(path)
    check_not_special(path)
    if path.is_dir():
        raise IsADirectoryError(errno.EISDIR, "is a folder; give a file name", str(path))
    if path.exists() and not overwrite:
        raise FileExistsError(errno.EEXIST, f"{flag} exists; pass --overwrite to replace it", str(path))
    check_writable(path, "file")


def check_writable(path: Path, kind: Literal["file", "folder"] = "file") -> None:
    """Fail now, naming the path, if `path` (a file to write, or a folder to write into) cannot be
    written: before any long work. A file that exists as a symlink, FIFO, device or socket is refused
    (`check_not_special`). Creates missing parent folders (a folder `path` itself too)."""
    path = Path(path)
    if kind == "file":
        check_not_special(path)
        if path.is_dir():
            raise IsADirectoryError(errno.EISDIR, "is a folder; give a file name", str(path))
        folder = path.parent
    else:
        if path.exists() and not path.is_dir():
            raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", str(path))
        folder = path
    for parent in [folder, *folder.parents]:
        if parent.exists():
            if not parent.is_dir():
                raise NotADirectoryError(errno.ENOTDIR, "is a file, not a folder", str(parent))
            break
    folder.mkdir(parents=True, exist_ok=True)
    probe = temp_name(folder / "write-test")
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise type(exc)(exc.errno, f"cannot write here ({exc.strerror})", str(folder)) from None
    os.close(fd)
    probe.unlink()
    if kind == "file" and path.exists() and not os.access(path, os.W_OK):
        raise PermissionError(errno.EACCES, "file is read-only", str(path))


# ---------------------------------------------------------------- folder locks
class LockedError(BlockingIOError):
    """Another process holds the lock of a folder; the message names the folder and its PID."""


_held_locks: dict[str, list[Any]] = {}  # lock file -> [fd, depth]
_held_guard = threading.Lock()


@contextmanager
def hold_lock(lock_path: Path, what: str) -> Iterator[None]:
    """An exclusive lock (flock) on `lock_path` for the block, the holder's PID written into it.

    Another process gets a `LockedError` naming `what` and the holder's PID at once (no waiting). The
    kernel releases the lock when its holder dies, even by SIGKILL, so a stale lock file is simply
    taken over. Re-entrant within one process. The lock file is removed on release; a taker checks
    that the file it locked is still the one at `lock_path`, so removing it opens no race."""
    lock_path = Path(lock_path)
    key = str(lock_path.resolve())
    with _held_guard:
        if key in _held_locks:
            _held_locks[key][1] += 1
            nested = True
        else:
            nested = False
    if nested:
        try:
            yield
        finally:
            with _held_guard:
                _held_locks[key][1] -= 1
        return
    fd = _take_lock(lock_path, what)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        with _held_guard:
            _held_locks[key] = [fd, 1]
        yield
    finally:
        with _held_guard:
            _held_locks.pop(key, None)
        with contextlib.suppress(OSError):
            lock_path.unlink()  # still ours: we hold it
        os.close(fd)  # releases the flock


def _take_lock(lock_path: Path, what: str) -> int:
    if fcntl is None:
        raise OSError(
            f"{what}: the run and dataset locks need a POSIX system (Linux, macOS); this platform "
            f"({sys.platform}) is not supported for training or writing datasets"
        )
    lock_path.parent.mkdir(parents=True, exist_ok=True)
    for _ in range(100):
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise LockedError(
                f"{what}: in use by another process (PID {holder}, lock {lock_path}); wait for it to "
                "finish, or use another folder"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        try:
            same = os.stat(lock_path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # its holder removed it between our open and our lock: take the new one
    raise LockedError(f"{what}: cannot take the lock {lock_path} (it keeps changing)")


# ---------------------------------------------------------------- worker processes
def die_with_parent(parent_pid: int | None = None) -> None:
    """For a worker process's initializer: end the worker when its parent dies, even by SIGKILL
    (Linux: PR_SET_PDEATHSIG; elsewhere a thread polls the parent's PID every second)."""
    parent = os.getppid() if parent_pid is None else parent_pid
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.prctl(1, int(signal.SIGKILL), 0, 0, 0) == 0:  # PR_SET_PDEATHSIG = 1
                if os.getppid() != parent:  # the parent died before the prctl
                    os._exit(1)
                return
        except (OSError, AttributeError):
            pass

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="die-with-parent").start()


def json_ready(value: Any, nonfinite: Literal["null", "raise"] = "null") -> Any:
    """`value` with numpy arrays and scalars turned into Python ones, paths into strings and dict keys
    into strings, recursively. Non-finite floats become None (strict JSON) or raise a ValueError."""
    if isinstance(value, dict):
        return {str(k): json_ready(v, nonfinite) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_ready(v, nonfinite) for v in value]
    if isinstance(value, np.ndarray):
        return json_ready(value.tolist(), nonfinite)
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        if math.isfinite(value):
            return float(value)
        if nonfinite == "raise":
            raise ValueError(f"cannot write a non-finite number ({value}) to JSON")
        return None
    if isinstance(value, Path):
        return str(value)
    return value


def write_json(path: Path, data: Any, nonfinite: Literal["null", "raise"] = "null") -> None:
    """Write `data` as indented strict JSON, atomically (see `json_ready` for the conversions)."""
    atomic_write_text(Path(path), json.dumps(json_ready(data, nonfinite), indent=2) + "\n")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """`auto` picks CUDA when it is available, else the CPU."""
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"device {device!r} asked for, but CUDA is not available here")
    return torch.device(device)


def _cpu_times(path: str = "/proc/stat", cpus: set[int] | None = None) -> tuple[int, int, int] | None:
    """(busy, total) jiffies since boot summed over the CPUs `cpus` (None: all), and their number, from
    /proc/stat's per-CPU lines; None where it cannot be read (not Linux)."""
    busy = total = n = 0
    try:
        with open(path) as fh:
            for line in fh:
                name = line.split(maxsplit=1)[0] if line.strip() else ""
                if not (name.startswith("cpu") and name[3:].isdigit()):
                    continue
                if cpus is not None and int(name[3:]) not in cpus:
                    continue
                fields = [int(v) for v in line.split()[1:9]]  # user nice system idle iowait irq softirq steal
                busy, total, n = busy + sum(fields) - fields[3] - fields[4], total + sum(fields), n + 1
    except (OSError, ValueError, IndexError):
        return None
    return (busy, total, n) if n else None


def _affinity() -> set[int] | None:
    try:
        return set(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return None


def busy_cores(interval: float = 0.25) -> float:
    """How many of this process's cores (its CPU affinity) other processes keep busy now: their non-idle
    time over `interval` seconds (/proc/stat; this process sleeps meanwhile). Where /proc/stat cannot be
    read, the 1-minute load average, which lags: it still counts a job that has just ended, such as an
    install."""
    cpus = _affinity()
    before = _cpu_times(cpus=cpus)
    if before is not None:
        time.sleep(interval)
        after = _cpu_times(cpus=cpus)
        if after is not None and after[1] > before[1]:
            return (after[0] - before[0]) / (after[1] - before[1]) * after[2]
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0


def idle_cores() -> int:
    """The cores this process may run on (its CPU affinity) less those other processes keep busy
    (`busy_cores`, rounded), at least 1: on a busy machine more threads than idle cores only contend with
    the other jobs for the same cores."""
    cpus = _affinity()
    cores = len(cpus) if cpus else (os.cpu_count() or 1)
    return max(1, cores - round(busy_cores()))


def setup_cpu(threads: int = 0) -> None:
    """Flush denormals (measured: up to 2.5x faster steps on this CPU) and set torch's thread count:
    `threads`, or with 0 the idle cores (`idle_cores`)."""
    torch.set_flush_denormal(True)
    torch.set_num_threads(threads if threads > 0 else idle_cores())


def denormals_flushed() -> bool:
    """Whether the CPU flushes denormals (torch.set_flush_denormal(True), which training sets)."""
    return float(np.array([5e-324])[0] * np.float64(1.0)) == 0.0


@contextmanager
def denormal_mode(flush: bool) -> Iterator[None]:
    """Denormals flushed to zero (`flush`) or kept as IEEE numbers inside the block, the previous mode
    after."""
    before = denormals_flushed()
    if before != flush:
        torch.set_flush_denormal(flush)
    try:
        yield
    finally:
        if before != flush:
            torch.set_flush_denormal(before)


def keep_denormals() -> contextlib.AbstractContextManager[None]:
    """IEEE denormals inside the block: scipy's cKDTree (the 3D metrics) segfaults on the meshes'
    point samples while denormals are flushed."""
    return denormal_mode(False)


def flush_denormals() -> contextlib.AbstractContextManager[None]:
    """Denormals flushed inside the block: a field's forward pass on the CPU is up to 2.5x faster."""
    return denormal_mode(True)


def pick_evenly(items: Iterable[int], n: int) -> list[int]:
    """`n` items evenly spaced over the sorted `items` (all of them if there are fewer)."""
    items = sorted(int(i) for i in items)
    if n >= len(items):
        return items
    idx = np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))
    return [items[i] for i in idx]
