"""Output folders and atomic writes: nothing a user saved is lost or half-written.

* :func:`prepare_output_dir` refuses an existing non-empty folder unless
  ``force``, a path that is a file or lies under one, and a folder that cannot
  be written -- all before any computing starts.
* :class:`OutputFolder` is the output folder of one run of a command: checked as
  above and for free space, created, held under an exclusive lock for the
  length of the run (a second run into the same folder is refused at once),
  and, if the run fails, a folder the run created is removed again with what
  it wrote (a folder that existed keeps its files).
* :func:`write_text_atomic` and :func:`save_figure_atomic` write to a
  temporary file in the same folder and ``os.replace`` it over the target:
  a reader (or a writer killed midway) sees the old file or the new one,
  never a part.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import tempfile
from pathlib import Path

__all__ = ["prepare_output_dir", "check_output_dir", "OutputFolder", "write_text_atomic", "write_bytes_atomic",
           "write_npz_atomic",
           "save_figure_atomic"]

#: the free space a run needs on the output folder's disk unless it says otherwise (figures and JSON)
DEFAULT_NEED_BYTES = 64 << 20


def check_output_dir(out, force: bool) -> Path:
    """Raise ``FileExistsError`` / ``OSError`` with a clear message if ``out``
    cannot be used; create nothing."""
    if str(out).strip() == "":
        raise FileExistsError("--out: empty path; name a folder")
    out = Path(out)
    for parent in (out, *out.parents):
        try:
            exists = parent.exists()
            dangling = not exists and parent.is_symlink()
        except OSError as exc:            # a name too long, no permission to look
            raise FileExistsError(f"--out {out}: {parent} cannot be used ({exc.strerror}); nothing was written") from None
        if dangling:                      # to a missing target, or a loop of links
            what = "a symbolic link to nothing" if parent == out else f"{parent} is a symbolic link that cannot be used"
            raise FileExistsError(f"--out {out}: {what} (it points to {os.readlink(parent)}, which does not resolve); "
                                  "nothing was written")
        if exists:
            if not parent.is_dir():
                what = "exists and is not a folder" if parent == out else f"lies under {parent}, which is a file"
                raise FileExistsError(f"--out {out}: {what}; nothing was written")
            if parent == out and any(out.iterdir()) and not force:
                raise FileExistsError(
                    f"--out {out}: folder exists and is not empty; nothing was written. "
                    "Pass --force to overwrite its files, or choose another --out."
                )
            if not os.access(parent, os.W_OK | os.X_OK):
                raise PermissionError(f"--out {out}: {parent} is not writable; nothing was written")
            break
    return out


def _free_bytes(out: Path) -> int:
    for parent in (out, *out.parents):
        if parent.exists():
            return shutil.disk_usage(parent).free
    return shutil.disk_usage(".").free


class OutputFolder:
    """The output folder of one run (module docstring), claimed when made::

        try:
            claim = OutputFolder(args.out, args.force)   # checked, created and locked, or refused here
        except OSError as exc:                            # FileExistsError, PermissionError, no space
            ...                                           # nothing was created
        with claim as out:                                # out: the Path
            ...                                           # a failure here removes what this run created

    Refused: a folder that :func:`check_output_dir` refuses, a disk with less than ``need_bytes``
    free, a folder another run holds. If the ``with`` body raises, a folder this claim created is
    removed with everything in it except the files named in ``keep`` (a tuning checkpoint to resume
    from); the exception propagates. The lock is released when the ``with`` ends (or :meth:`release`)."""

    def __init__(self, out, force: bool, *, need_bytes: int = DEFAULT_NEED_BYTES, keep=()):
        self.path = check_output_dir(out, force)
        self.keep = tuple(keep)
        free = _free_bytes(self.path)
        if free < need_bytes:
            raise OSError(errno.ENOSPC, f"--out {self.path}: {free / 2**20:.0f} MiB free on its disk, the run "
                                        f"needs about {need_bytes / 2**20:.0f} MiB; free some space or choose "
                                        "another --out")
        self.created = not self.path.exists()
        self.path.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDONLY)
        try:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise FileExistsError(f"--out {self.path}: another run is writing into this folder now; wait "
                                      "for it to finish or choose another --out") from None
            if not self.created:     # another run may have filled it between the check and the lock
                check_output_dir(self.path, force)
        except BaseException:
            self.release(failed=True)
            raise

    def __enter__(self) -> Path:
        return self.path

    def __exit__(self, kind, exc, tb):
        self.release(failed=kind is not None)
        return False

    def release(self, failed: bool = False) -> None:
        """Unlock; after a failure, remove what a folder this claim created holds (but ``keep``)."""
        if self._fd is None:
            return
        try:
            if failed and self.created:
                for entry in self.path.iterdir():
                    if entry.name not in self.keep:
                        shutil.rmtree(entry) if entry.is_dir() and not entry.is_symlink() else entry.unlink()
                with contextlib.suppress(OSError):
                    self.path.rmdir()        # stays where a kept file is left
        finally:
            os.close(self._fd)       # closing the folder releases the lock
            self._fd = None


def prepare_output_dir(out, force: bool) -> Path:
    """Check ``out`` (see :func:`check_output_dir`), then create it."""
    out = check_output_dir(out, force)
    out.mkdir(parents=True, exist_ok=True)
    return out


def write_bytes_atomic(path, data: bytes) -> None:
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp's 0600 would hide the file from other users
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_text_atomic(path, text: str) -> None:
    write_bytes_atomic(path, text.encode())


def write_npz_atomic(path, arrays: dict) -> None:
    """``numpy.savez_compressed`` of ``arrays`` (name -> array) through a temporary file."""
    import io

    import numpy as np

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    write_bytes_atomic(path, buf.getvalue())


def save_figure_atomic(fig, path, **kwargs) -> None:
    """``fig.savefig`` through a temporary file (the format from ``path``'s suffix)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    write_bytes_atomic(path, buf.getvalue())
