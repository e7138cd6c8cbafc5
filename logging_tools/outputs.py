"""Every file fleetsim writes goes through here, so that a full disk, an unwritable directory or a
name already taken is one clear `OutputError` (a line naming the path and the cause), never a
traceback, and never an earlier file overwritten or a half-written one left under the final name.

Two kinds of output:
- a derived file (a recovered MCAP, an .rrd, an SVG, summary.json) is written whole or not at all:
  into a temporary file beside it, renamed to its name once complete (`atomic_path`,
  `write_atomic`);
- a recording (`Recording`) is appended as the run goes: when the disk fills it stops at the first
  failed write and closes, so the file keeps every complete chunk written before (what a killed
  recorder leaves, which `read_run` and `fleet recover` read).
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path


class OutputError(Exception):
    """An output that could not be written; the message is one line naming the path and the cause."""


def cause(exc: OSError) -> str:
    """The OS's reason in words, without the errno number and repeated path."""
    if exc.errno == errno.ENOSPC:
        return "no space left on the device"
    if exc.errno == errno.EDQUOT:
        return "disk quota exceeded"
    return exc.strerror or str(exc)


Replace = Callable[[Path], bool]  # whether an existing file at the path may be replaced


def never(_: Path) -> bool:
    return False


def always(_: Path) -> bool:
    return True


def same_kind(*magics: bytes) -> Replace:
    """Replace an existing file only if it starts with one of `magics` (a picture or an .rrd made
    again), never a file of another kind (a recorded run, a scenario) given by mistake as the output."""

    def check(path: Path) -> bool:
        try:
            if not path.is_file():
                return False
            with open(path, "rb") as f:
                head = f.read(max(map(len, magics)))
        except OSError:
            return False
        return any(head.startswith(m) for m in magics)

    return check


@contextmanager
def atomic_path(path: str | Path, replace: Replace = never) -> Iterator[Path]:
    """A temporary path beside `path` to write the whole output to; on leaving the block without an
    exception it becomes `path`. Raises OutputError if `path` exists and may not be replaced, if its
    directory is not writable, or if the writing or the renaming fails (the temporary file is then
    removed, and nothing is left under `path`)."""
    path = Path(path)
    try:
        if path.is_dir():
            raise OutputError(f"{path}: is a directory; give a file name")
        if path.exists() and not replace(path):
            raise OutputError(f"{path}: already exists; not overwritten (remove it or give another name)")
    except OSError as exc:  # a directory on the way that may not be searched
        raise OutputError(f"{path}: cannot write there: {cause(exc)}") from None
    try:
        fd, name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".part")
    except OSError as exc:
        raise OutputError(f"{path}: cannot write there: {cause(exc)}") from None
    os.close(fd)
    tmp = Path(name)
    try:
        yield tmp
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # what open() would have given it, not mkstemp's 0600
        if replace is never:
            os.link(tmp, path)  # fails if the name was taken meanwhile: never overwrites
        else:
            os.replace(tmp, path)
    except FileExistsError:
        raise OutputError(f"{path}: already exists; not overwritten (remove it or give another name)") from None
    except OSError as exc:
        raise OutputError(f"{path}: cannot write: {cause(exc)}") from None
    finally:
        tmp.unlink(missing_ok=True)


def write_atomic(path: str | Path, data: bytes | str, replace: Replace = never) -> Path:
    """Write `data` to `path` whole or not at all (see atomic_path)."""
    raw = data.encode() if isinstance(data, str) else data
    with atomic_path(path, replace) as tmp:
        try:
            with open(tmp, "wb") as f:
                f.write(raw)
        except OSError as exc:
            raise OutputError(f"{path}: cannot write: {cause(exc)}") from None
    return Path(path)


class Recording:
    """A new file written sequentially (the stream a chunked MCAP writer writes to). The name must
    not exist yet (a recording never replaces an earlier one). The first failed write (a full disk)
    raises OutputError and closes the file: what was written before stays, and no later write can
    append bytes after a partly written record."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
        except FileExistsError:
            raise OutputError(f"{self.path}: already exists; a recording never overwrites one") from None
        except OSError as exc:
            raise OutputError(f"{self.path}: cannot write: {cause(exc)}") from None
        self._pos = 0
        self.failure: OutputError | None = None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        if self.failure is not None:
            raise self.failure
        view = memoryview(data)
        done = 0
        try:
            while done < len(view):
                done += os.write(self._fd, view[done:])
        except OSError as exc:
            self._pos += done
            raise self.fail(cause(exc)) from None
        self._pos += done
        return done

    def fail(self, reason: str) -> OutputError:
        """The file ends here (a failed write, or a reason of the writer's own: a chunk it could not
        compress): closed, and every later write raises the failure, which is returned."""
        if self.failure is None:
            self.failure = OutputError(f"{self.path}: {reason} after {self._pos / 1e6:.1f} MB; the file is kept, "
                                       "readable up to its last complete chunk (fleet recover makes it whole)")
        self.close()
        return self.failure

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass  # every write goes straight to the OS

    @property
    def closed(self) -> bool:
        return self._fd < 0

    def close(self) -> None:
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                os.close(fd)
            except OSError as exc:  # a deferred write error (NFS, a full disk)
                if self.failure is None:
                    self.failure = OutputError(f"{self.path}: {cause(exc)} while closing")
                    raise self.failure from None
