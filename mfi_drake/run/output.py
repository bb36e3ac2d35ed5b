"""Output that never loses or clobbers a result: a checked output path
(:func:`check_output_path`), an exclusively held run folder (:class:`RunFolder`), atomic writes
(:func:`write_atomic`) and SIGINT / SIGTERM as a request to stop (:class:`StopRequest`). The
rules: docs/design/runs.md.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import signal
import threading
from collections.abc import Callable
from pathlib import Path

from mfi_drake.errors import ConfigError, require

#: The files a run writes into its folder (``--force`` removes these and nothing else).
RUN_FILES = ("run.npz", "run.json", "summary.png", "replay.html")
LOCK_NAME = ".mfi-drake.lock"
#: Statuses of a run that did not finish: its folder may be retried with ``--force``.
RETRYABLE = ("interrupted", "failed", "running")
#: Kernel file systems: nothing written there is a result.
KERNEL_ROOTS = ("/proc", "/sys", "/dev")


def _limits(existing: Path) -> tuple[int, int]:
    try:
        return os.pathconf(existing, "PC_NAME_MAX"), os.pathconf(existing, "PC_PATH_MAX")
    except (OSError, ValueError):
        return 255, 4096


def _nearest_existing(path: Path) -> Path:
    for candidate in (path, *path.parents):
        if os.path.lexists(candidate):
            return candidate
    return Path("/")


def check_output_path(text: str, option: str = "--out", kind: str = "dir") -> Path:
    """``text`` as a Path where a new result (a folder, or a file with ``kind="file"``) can be
    written; raises ConfigError naming ``option`` and the rule otherwise. Nothing is created."""
    require(isinstance(text, str) and text.strip() != "", option,
            "must name a path (got an empty string)")
    require("\x00" not in text, option, "must not contain a NUL character")
    path = Path(text)
    absolute = Path(os.path.abspath(path))
    existing = _nearest_existing(absolute)
    name_max, path_max = _limits(existing if existing.is_dir() else existing.parent)
    require(len(os.fsencode(str(absolute))) < path_max, option,
            f"path is too long ({len(os.fsencode(str(absolute)))} bytes; the limit is "
            f"{path_max - 1})")
    for part in absolute.parts:
        require(len(os.fsencode(part)) <= name_max, option,
                f"a name in the path is too long ({len(os.fsencode(part))} bytes; the limit "
                f"is {name_max}): {part[:40]}...")
    resolved = Path(os.path.realpath(absolute))
    for root in KERNEL_ROOTS:
        require(not (resolved == Path(root) or Path(root) in resolved.parents), option,
                f"{path} is under {root}, a kernel file system, not a place for results")
    if path.is_symlink() and not path.exists():
        raise ConfigError(option, f"{path} is a dangling symbolic link (to {os.readlink(path)})")
    if existing != absolute or not absolute.exists():
        require(existing.is_dir(), option,
                f"{path} is under {existing}, which is a file, not a folder")
        require(os.access(existing, os.W_OK | os.X_OK), option,
                f"cannot create {path}: {existing} is not writable")
    elif kind == "dir":
        require(absolute.is_dir(), option, f"{path} exists and is a file, not a folder")
        require(os.access(absolute, os.W_OK | os.X_OK), option, f"{path} is not writable")
    else:
        require(not absolute.is_dir(), option, f"{path} is a folder, not a file")
        require(os.access(absolute.parent, os.W_OK | os.X_OK), option,
                f"{absolute.parent} is not writable")
    return path


def check_output_file(text: str, suffix: str, force: bool, option: str = "--out") -> Path:
    """A file to write (``check_output_path``'s rules) whose name ends in ``suffix`` and that
    does not exist yet unless ``force``: an earlier result is never overwritten silently."""
    out = check_output_path(text, option, kind="file")
    if out.suffix.lower() != suffix:
        raise ConfigError(option, f"must name a {suffix} file (got {out})")
    if out.exists() and not force:
        raise ConfigError(option, f"{out} exists; it is never overwritten (use --force to "
                                  "replace it)")
    return out


def write_atomic(path: Path, write: Callable, *, exclusive: bool = False,
                 option: str = "--out") -> Path:
    """Writes ``path`` whole or not at all: ``write(binary_file)`` fills a temporary file in
    the same folder, which is flushed to disk and renamed into place. With ``exclusive`` an
    existing ``path`` is never replaced (ConfigError naming ``option``)."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        with open(partial, "xb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        if not exclusive:
            os.replace(partial, path)
            return path
        try:
            os.link(partial, path)  # atomic, and fails if path exists
        except FileExistsError:
            raise ConfigError(option, f"{path} exists; it is never overwritten (use --force "
                                      "to replace it)") from None
        except OSError as error:  # a file system without hard links
            if error.errno not in (errno.EPERM, errno.ENOTSUP, errno.EXDEV):
                raise
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            os.close(fd)
            os.replace(partial, path)
        return path
    finally:
        if partial.exists():
            partial.unlink()


def write_text_atomic(path: Path, text: str, **kwargs) -> Path:
    return write_atomic(path, lambda handle: handle.write(text.encode("utf-8")), **kwargs)


def read_status(folder: Path) -> str | None:
    """The ``status`` in ``folder/run.json``, or None if there is none readable."""
    try:
        status = json.loads((Path(folder) / "run.json").read_text()).get("status")
    except (OSError, ValueError, AttributeError):
        return None
    return status if isinstance(status, str) else None


class RunFolder:
    """An output folder held exclusively by this process for one run (see the module doc)."""

    def __init__(self, path: Path, lock_fd: int, replaced: str | None):
        self.path = Path(path)
        self.replaced = replaced    # status of the unfinished run that --force replaced
        self._lock_fd = lock_fd
        self.finished = False

    @classmethod
    def claim(cls, path: Path | str, option: str = "--out", force: bool = False) -> RunFolder:
        path = Path(path)
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            os.mkdir(path)
        except FileExistsError:
            require(path.is_dir(), option, f"{path} exists and is not a folder")
        except OSError as error:
            raise ConfigError(option, f"cannot create {path} ({error.strerror})") from None
        lock = path / LOCK_NAME
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as error:
            raise ConfigError(option, f"cannot write into {path} ({error.strerror})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            same = os.path.exists(lock) and os.stat(lock).st_ino == os.fstat(fd).st_ino
        except BlockingIOError:
            same = False
        if not same:
            owner = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise ConfigError(option, f"{path} is being written by another run (pid {owner}); "
                                      "results are never overwritten: choose a new directory")
        try:
            replaced = cls._make_room(path, option, force)
        except BaseException:
            os.close(fd)
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, str(os.getpid()).encode(), 0)
        return cls(path, fd, replaced)

    @staticmethod
    def _make_room(path: Path, option: str, force: bool) -> str | None:
        """Empty folder: nothing to do. Otherwise refuse, or with ``force`` remove the files
        of an unfinished run; returns that run's status."""
        contents = [p for p in path.iterdir() if p.name != LOCK_NAME]
        if not contents:
            return None
        status = read_status(path)
        ours = [p for p in contents if p.name in RUN_FILES
                or (p.name.startswith(".") and p.name.endswith(".tmp"))]
        unfinished = status in RETRYABLE or (status is None and ours)
        if not force:
            hint = (f"; it holds a run that did not finish (status {status or 'unknown'}): "
                    "retry it with --force" if unfinished else "")
            raise ConfigError(option, f"{path} exists and is not empty{hint}; results are "
                                      "never overwritten: choose a new directory")
        require(unfinished, option,
                f"{path} holds a {status or 'foreign'} result; --force only retries a run that "
                "did not finish (interrupted, failed, or killed): choose a new directory")
        for item in ours:
            item.unlink()
        return status or "unknown"

    def file(self, name: str) -> Path:
        return self.path / name

    def write(self, name: str, write: Callable) -> Path:
        return write_atomic(self.file(name), write)

    def write_json(self, name: str, value) -> Path:
        return write_text_atomic(self.file(name), json.dumps(value, indent=2) + "\n")

    def release(self) -> None:
        """Gives the folder up (the lock file is removed, then unlocked)."""
        if self._lock_fd is None:
            return
        try:
            os.unlink(self.path / LOCK_NAME)
        except OSError:
            pass
        os.close(self._lock_fd)
        self._lock_fd = None

    def __enter__(self) -> RunFolder:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


class StopRequest:
    """SIGINT and SIGTERM as a request to stop (see the module doc). A context manager; it
    installs its handlers only in the main thread (elsewhere it never fires)."""

    def __init__(self):
        self.signum: int | None = None
        self._previous: dict = {}

    def _handle(self, signum, frame) -> None:
        del frame
        if self.signum is not None:
            raise KeyboardInterrupt
        self.signum = signum

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous = {}

    def __call__(self) -> str | None:
        """The reason to stop, or None."""
        if self.signum is None:
            return None
        return f"interrupted by {signal.Signals(self.signum).name}"

    @property
    def exit_code(self) -> int:
        return 128 + (self.signum or signal.SIGINT)
