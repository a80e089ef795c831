"""The build cache of generated code: per user, private, verified before anything is loaded.

Every shared library the compiler package builds (the controller's C step, the
fused C and CUDA loops, the FFI handlers) goes through :func:`cached_build`.
A library is loaded into the process that asked for it (``dlopen``), so a
library someone else could write is code someone else could run there. The
cache therefore:

* lives in a folder of the user's own: ``$FCCBF_CACHE_DIR``, else
  ``$XDG_CACHE_HOME/fccbf-jax``, else ``~/.cache/fccbf-jax``; it is created
  ``0700`` and refused (:class:`CacheError`, with the path and what to do)
  where it is a symbolic link, is owned by another user, or can be written by
  the group or others, or where its parent can be written by others and is
  not sticky (someone could swap the folder);
* keys each entry by the SHA-256 of the source, the compiler's identity
  (path and ``--version``) and the full command line;
* writes a manifest beside each library with that key and the SHA-256 of the
  library's bytes, and before returning a cached library checks both (and that
  the file is a regular file of this user's, not writable by others): an
  entry that does not verify (truncated by a full disk or a killed build,
  changed, planted) is rebuilt, with a message, and never loaded;
* builds into a temporary file in the folder and ``os.replace``-s it into
  place, under an exclusive lock per entry (``fcntl.flock``), so two processes
  building the same source at once build it once and neither sees a part.

The cache survives reboots and is shared by the user's processes; delete the
folder to empty it. A first build logs its time on the ``fccbf_jax`` logger
(the commands print it).
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import json
import logging
import os
import stat
import subprocess
import tempfile
import time
from pathlib import Path

__all__ = ["CacheError", "cache_dir", "cached_build", "verified_library"]

log = logging.getLogger("fccbf_jax")

MANIFEST_FORMAT = "fccbf-jax-build/1"


class CacheError(RuntimeError):
    """The build cache cannot be used safely (its folder's owner or permissions), or a build failed."""


def cache_dir(create: bool = True) -> Path:
    """The user's cache folder (module docstring), created ``0700`` and checked."""
    env = os.environ.get("FCCBF_CACHE_DIR")
    if env:
        root = Path(env).expanduser()
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = (Path(xdg).expanduser() if xdg else Path.home() / ".cache") / "fccbf-jax"
    if create:
        _private_dir(root)
    return root


def _private_dir(path: Path) -> Path:
    """``path`` as a folder only this user can write: created ``0700``, refused otherwise."""
    hint = "set FCCBF_CACHE_DIR to a folder of your own"
    if path.is_symlink():
        raise CacheError(f"build cache {path}: is a symbolic link; refusing to load code from it ({hint})")
    if path.exists() and not path.is_dir():
        raise CacheError(f"build cache {path}: exists and is not a folder ({hint})")
    parent = path.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        path.mkdir(mode=0o700, exist_ok=True)
    except OSError as exc:
        raise CacheError(f"build cache {path}: cannot create it ({exc.strerror}; {hint})") from None
    st = os.lstat(path)
    if st.st_uid != os.getuid():
        raise CacheError(f"build cache {path}: owned by uid {st.st_uid}, not by you (uid {os.getuid()}); "
                         f"refusing to load code from it ({hint})")
    if st.st_mode & 0o022:
        raise CacheError(f"build cache {path}: writable by the group or others (mode {st.st_mode & 0o777:o}); "
                         f"refusing to load code from it (chmod 700 {path}, or {hint})")
    pst = os.stat(parent)
    if pst.st_mode & 0o002 and not pst.st_mode & stat.S_ISVTX:
        raise CacheError(f"build cache {path}: its folder {parent} is writable by everyone and not sticky, so "
                         f"the cache could be replaced ({hint})")
    return path


@functools.lru_cache(maxsize=None)
def _compiler_identity(exe: str) -> str:
    """The compiler's path and the first line of its ``--version`` (part of every key)."""
    try:
        res = subprocess.run([exe, "--version"], capture_output=True, text=True, timeout=60)
        first = (res.stdout or res.stderr).strip().splitlines()
        return f"{exe}: {first[0] if first else 'no version'}"
    except (OSError, subprocess.SubprocessError) as exc:
        return f"{exe}: {type(exc).__name__}"


@functools.lru_cache(maxsize=None)
def _host_identity() -> str:
    """The machine and its CPU's model and feature flags: part of every key, so a cache shared across
    machines (a home folder on NFS) never hands one CPU a library built with ``-march=native`` for another."""
    import platform

    cpu = ""
    with contextlib.suppress(OSError):
        with open("/proc/cpuinfo") as fh:
            lines = [ln for ln in fh if ln.startswith(("model name", "flags", "Features", "CPU part"))]
        cpu = hashlib.sha256("".join(sorted(set(lines))).encode()).hexdigest()[:16]
    return f"{platform.system()} {platform.machine()} cpu {cpu}"


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _own_regular_file(path: Path) -> bool:
    try:
        st = os.lstat(path)
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_uid == os.getuid() and not st.st_mode & 0o022


def verified_library(lib: Path, key: str) -> bool:
    """Whether ``lib`` is the intact output of the build keyed ``key``: its manifest names that key and
    the SHA-256 of exactly its bytes, and both files are this user's regular files."""
    manifest = lib.with_suffix(".json")
    if not (_own_regular_file(lib) and _own_regular_file(manifest)):
        return False
    try:
        doc = json.loads(manifest.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return False
    return (isinstance(doc, dict) and doc.get("format") == MANIFEST_FORMAT and doc.get("key") == key
            and doc.get("sha256") == _sha256_file(lib))


@contextlib.contextmanager
def _locked(path: Path):
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)
        os.close(fd)


def _write_private(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def cached_build(source: str, command, *, key: str, compiler: str, build_dir=None, folder: str = "c",
                 prefix: str = "generated", suffix: str = ".c", what: str = "generated code", error=None) -> Path:
    """``source`` built to a shared library once, or the verified cached library (module docstring).

    ``command(src, out)``: the compiler's argument list (``compiler`` is its executable, part of the key
    with ``key``, the flags); ``build_dir``: a folder to use instead of the cache's ``folder`` (checked
    the same way); ``what`` names the build in messages. A failed build raises ``error`` (default
    :class:`CacheError`) with the compiler's message; nothing half-written is left behind."""
    error = error or CacheError
    full_key = "\n".join((hashlib.sha256(source.encode()).hexdigest(), _compiler_identity(compiler),
                          _host_identity(), key))
    digest = hashlib.sha256(full_key.encode()).hexdigest()[:20]
    where = _private_dir(Path(build_dir)) if build_dir else _private_dir(cache_dir() / folder)
    lib = where / f"{prefix}_{digest}.so"
    if verified_library(lib, full_key):
        return lib
    with _locked(where / f".{prefix}_{digest}.lock"):
        if verified_library(lib, full_key):        # another process built it while this one waited
            return lib
        if lib.exists() or lib.with_suffix(".json").exists():
            log.warning("fccbf-jax: cache entry %s did not verify (truncated, changed or not ours); rebuilding", lib)
        src = where / f"{prefix}_{digest}{suffix}"
        _write_private(src, source.encode())
        fd, tmp = tempfile.mkstemp(dir=where, prefix=f".{prefix}_{digest}.", suffix=".so.tmp")
        os.close(fd)
        try:
            cmd = command(src, Path(tmp))
            log.info("fccbf-jax: building %s (%s, first time; cached in %s) ...", what, Path(cmd[0]).name, where)
            t0 = time.perf_counter()
            try:
                res = subprocess.run(cmd, capture_output=True, text=True)
            except OSError as exc:
                raise error(f"building {what}: cannot run the compiler {cmd[0]!r} ({exc.strerror}); set CC "
                            "(C), CXX (C++) or NVCC (CUDA) to a working compiler") from None
            if res.returncode != 0:
                raise error(f"building {what} failed ({' '.join(map(str, cmd))}):\n{res.stderr[-3000:]}")
            os.chmod(tmp, 0o700)
            manifest = {"format": MANIFEST_FORMAT, "key": full_key, "sha256": _sha256_file(Path(tmp)),
                        "command": [str(c) for c in cmd], "built": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
            os.replace(tmp, lib)
            _write_private(lib.with_suffix(".json"), json.dumps(manifest, indent=1).encode())
            log.info("fccbf-jax: built %s in %.1f s", what, time.perf_counter() - t0)
        finally:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
    if not verified_library(lib, full_key):
        raise error(f"building {what}: {lib} does not verify after its build (is the disk full?)")
    return lib
