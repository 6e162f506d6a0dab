"""Outputs that never destroy data.

- `check_paths` refuses, before anything is opened, an output that collides with an input
  or with another output (the same file through a symlink or a hard link included), an
  output that is a folder, or one whose folder cannot be written.
- `atomic_output` writes a whole file (JSON, PNG, MP4, NPZ) to a temporary name beside the
  target and renames it over the target only once it is complete: an existing file is
  replaced by a whole one or left untouched.
- `staged_folder` has a run write a whole output folder into a temporary one, moved into
  place only when the run succeeded: a failed run leaves an existing folder as it was and
  creates none.
- `JsonLinesSink` opens its file only when the first line is written, flushes every line
  and keeps each complete line whatever happens next.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO

from rcmctl.errors import InvalidValue


def _identity(path: Path) -> tuple[str, object]:
    """A key equal for two paths that name the same file (symlinks, hard links)."""
    try:
        st = path.stat()
    except OSError:
        return ("path", os.path.realpath(path))
    return ("inode", (st.st_dev, st.st_ino))


def check_paths(
    outputs: Sequence[tuple[str, Path | None]], inputs: Sequence[tuple[str, Path | None]] = ()
) -> None:
    """Refuse outputs that would overwrite an input or each other, or cannot be written.

    An output that is a symlink is replaced by a regular file (the rename replaces the link,
    not its target), so the link's target is never overwritten.

    `outputs` and `inputs` are (flag, path) pairs; a None path is skipped. Raises
    `InvalidValue` naming the flags and the path.
    """
    seen: dict[tuple[str, object], str] = {}
    for flag, path in inputs:
        if path is not None:
            seen[_identity(Path(path))] = flag
    for flag, path in outputs:
        if path is None:
            continue
        path = Path(path)
        key = _identity(path)
        if key in seen:
            raise InvalidValue(
                f"{flag} {str(path)!r} is the same file as {seen[key]}: refusing to overwrite it"
            )
        seen[key] = flag
        check_writable(flag, path)


def check_writable(flag: str, path: Path) -> None:
    """Refuse an output path that is a folder or lies in a folder that cannot be written."""
    if path.is_dir():
        raise InvalidValue(f"{flag} {str(path)!r} is a folder; expected a file name")
    parent = path.parent
    while not parent.exists():  # the nearest existing ancestor is the one to write into
        parent = parent.parent
    if not parent.is_dir():
        raise InvalidValue(f"{flag} {str(path)!r}: {str(parent)!r} is not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise InvalidValue(f"{flag} {str(path)!r}: folder {str(parent)!r} is not writable")
    if path.exists() and not os.access(path, os.W_OK):
        raise InvalidValue(f"{flag} {str(path)!r} exists and is not writable")


def _mkdir(flag: str, folder: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InvalidValue(f"{flag}: cannot create folder {str(folder)!r}: {exc.strerror}") from exc


@contextlib.contextmanager
def atomic_output(path: str | Path, flag: str = "output") -> Iterator[Path]:
    """Yield a temporary path beside `path` (same suffix); on success rename it to `path`.

    On any exception (a full disk, Ctrl-C, a failing writer) the temporary file is removed
    and `path` keeps what it held. An OSError is re-raised as `InvalidValue` naming `flag`.
    """
    path = Path(path)
    check_writable(flag, path)
    _mkdir(flag, path.parent)
    fd, tmp_name = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=f".tmp{path.suffix}", dir=path.parent
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        if not tmp.is_file() or tmp.stat().st_size == 0:
            raise InvalidValue(f"{flag} {str(path)!r}: nothing was written")
        os.chmod(tmp, _mode_for(path))  # mkstemp makes 0600; give what open() would
        os.replace(tmp, path)
    except OSError as exc:
        raise InvalidValue(f"{flag} {str(path)!r}: cannot write: {exc.strerror or exc}") from exc
    finally:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()


@contextlib.contextmanager
def staged_folder(path: str | Path, flag: str = "--out") -> Iterator[Path]:
    """Yield an empty temporary folder in which a run writes its whole output folder `path`;
    move the result into place only when the run succeeds.

    - `path` does not exist: the temporary folder is a hidden sibling, renamed to `path`
      (one rename); on failure it is removed, and so are the parent folders made for it,
      so a failed run leaves nothing behind.
    - `path` is an existing folder: the temporary folder is hidden inside it; on success
      each file is moved to its place (`os.replace`: every file whole), the files the run
      did not write are kept, and the temporary folder is removed; on failure only the
      temporary folder is removed, so `path` holds exactly what it held.

    A failure is any exception, Ctrl-C included. An OSError of writing the output (a file
    under the folder, or a full disk, a quota, a read-only file system) is re-raised as
    `InvalidValue` naming `flag`, and so is a file of the run whose place is a folder; any
    other exception of the run (an input it could not read) propagates as it is.
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise InvalidValue(f"{flag} {str(path)!r} is an existing file; expected a folder")
    existed = path.is_dir()
    made = [] if existed else _make_parents(flag, path.parent)
    try:
        tmp = Path(
            tempfile.mkdtemp(
                prefix=".rcmctl-partial-" if existed else f".{path.name[:200]}.",
                suffix="" if existed else ".partial",
                dir=path if existed else path.parent,
            )
        )
    except OSError as exc:
        _remove_made(made)
        raise InvalidValue(f"{flag} {str(path)!r}: cannot write: {exc.strerror or exc}") from exc
    done = False
    try:
        try:
            yield tmp
        except OSError as exc:
            if not _writing(exc, (tmp, path)):  # the run's own error (an input it read)
                raise
            raise InvalidValue(
                f"{flag} {str(path)!r}: cannot write: {exc.strerror or exc}"
            ) from exc
        try:
            if existed:
                _move_into(tmp, path, flag)
            else:
                os.chmod(tmp, _mode_for_folder())  # mkdtemp makes 0700; give what mkdir would
                os.rename(tmp, path)
        except OSError as exc:
            raise InvalidValue(
                f"{flag} {str(path)!r}: cannot write: {exc.strerror or exc}"
            ) from exc
        done = True
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # all of it on failure, the empty folders else
        if not done:
            _remove_made(made)


_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}


def _writing(exc: OSError, places: tuple[Path, ...]) -> bool:
    """Whether `exc` came from writing the output: its file lies under one of `places`, or
    it names no file and is an errno only writing gives (a full disk, a quota, a
    read-only file system, a file too large)."""
    names = [n for n in (exc.filename, exc.filename2) if n is not None]
    if not names:
        return exc.errno in _WRITE_ERRNOS
    for name in names:
        try:
            p = Path(os.fsdecode(name)).absolute()
        except (TypeError, ValueError):
            continue
        if any(p.is_relative_to(place.absolute()) for place in places):
            return True
    return False


def _make_parents(flag: str, folder: Path) -> list[Path]:
    """Create `folder` and its missing ancestors; return the ones created, outermost first."""
    missing = []
    while not folder.exists():
        missing.append(folder)
        folder = folder.parent
    if missing:
        _mkdir(flag, missing[0])
    return missing[::-1]


def _remove_made(made: list[Path]) -> None:
    """Remove the (empty) folders `_make_parents` created, innermost first."""
    for folder in reversed(made):
        with contextlib.suppress(OSError):
            folder.rmdir()


def _move_into(src: Path, dst: Path, flag: str) -> None:
    """Move every file under `src` to the same relative place under `dst` (folders made as
    needed); checked first, so that a file whose place is a folder moves nothing."""
    files = sorted(p for p in src.rglob("*") if not p.is_dir())
    for f in files:
        target = dst / f.relative_to(src)
        if target.is_dir() and not target.is_symlink():
            raise InvalidValue(f"{flag}: {str(target)!r} is a folder; the run writes a file there")
        for parent in target.relative_to(dst).parents:
            if (dst / parent).exists() and not (dst / parent).is_dir():
                raise InvalidValue(
                    f"{flag}: {str(dst / parent)!r} is a file; the run writes a folder there"
                )
    for f in files:
        target = dst / f.relative_to(src)
        target.parent.mkdir(parents=True, exist_ok=True)
        if target.is_file():  # a file replaced keeps its permissions, as in atomic_output
            os.chmod(f, _mode_for(target))
        os.replace(f, target)


def _umask() -> int:
    """The process's umask, read without changing it where the system tells it (Linux's
    /proc/self/status): `os.umask(0)` sets it for every thread until it is put back, so a
    file another thread creates meanwhile would get mode 0666."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    umask = os.umask(0)
    os.umask(umask)
    return umask


def _mode_for_folder() -> int:
    """The permissions `mkdir` gives a new folder under the umask."""
    return 0o777 & ~_umask()


def _mode_for(path: Path) -> int:
    """The existing file's permissions, or those a new file gets under the umask."""
    try:
        return path.stat().st_mode & 0o7777
    except OSError:
        return 0o666 & ~_umask()


def write_text_atomic(path: str | Path, text: str, flag: str = "output") -> None:
    """Write a whole text file atomically (see `atomic_output`)."""
    with atomic_output(path, flag) as tmp:
        with tmp.open("w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())


class JsonLinesSink:
    """A JSON-lines output opened at its first line, flushed per line.

    Until `write` is first called the target is untouched (an existing file keeps its
    content if the run fails before producing a line). Every complete line is on disk once
    `write` returns, so a failure or Ctrl-C later keeps them all; `count` says how many.
    """

    def __init__(self, path: str | Path, flag: str = "--out"):
        self.path = Path(path)
        self.flag = flag
        self.count = 0
        self._file: IO[str] | None = None
        self._good = 0  # [bytes] end of the last complete line

    def write(self, line: str) -> None:
        try:
            if self._file is None:
                _mkdir(self.flag, self.path.parent)
                self._file = self.path.open("w")
            self._file.write(line.rstrip("\n") + "\n")
            self._file.flush()
        except OSError as exc:
            self._drop_partial_line()
            raise InvalidValue(
                f"{self.flag} {str(self.path)!r}: cannot write line {self.count + 1} "
                f"({exc.strerror or exc}); {self.count} complete lines kept"
            ) from exc
        self.count += 1
        self._good = self._file.tell()

    def _drop_partial_line(self) -> None:
        """Cut a line the disk took only in part, so the file ends with a complete line."""
        f, self._file = self._file, None
        if f is None:
            return
        with contextlib.suppress(OSError):  # on the descriptor: the buffer may not flush
            os.ftruncate(f.fileno(), self._good)
        with contextlib.suppress(OSError):
            f.close()  # re-flushes what is buffered, which the next truncate removes again
        with contextlib.suppress(OSError):
            os.truncate(self.path, self._good)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> JsonLinesSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
