"""Output folders and atomic writes: nothing a user saved is lost or half-written.

* :func:`prepare_output_dir` refuses an existing non-empty folder unless
  ``force``, a path that is a file or lies under one, and a folder that cannot
  be written -- all before any computing starts.
* :func:`write_text_atomic` and :func:`save_figure_atomic` write to a
  temporary file in the same folder and ``os.replace`` it over the target:
  a reader (or a writer killed midway) sees the old file or the new one,
  never a part.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

__all__ = ["prepare_output_dir", "check_output_dir", "write_text_atomic", "write_bytes_atomic", "save_figure_atomic"]


def check_output_dir(out, force: bool) -> Path:
    """Raise ``FileExistsError`` / ``OSError`` with a clear message if ``out``
    cannot be used; create nothing."""
    out = Path(out)
    for parent in (out, *out.parents):
        if parent.exists():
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


def save_figure_atomic(fig, path, **kwargs) -> None:
    """``fig.savefig`` through a temporary file (the format from ``path``'s suffix)."""
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format=Path(path).suffix.lstrip(".") or "png", **kwargs)
    write_bytes_atomic(path, buf.getvalue())
