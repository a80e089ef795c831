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

__all__ = ["CacheError", "cache_dir", "cached_build", "verified_library", "enable_compilation_cache", "XLA_CACHE_MAX_BYTES",
           "cached_executable", "source_digest", "caching_on", "EXECUTABLE_CACHE_MAX_BYTES"]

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
    sha = _recorded_sha256(lib, lib.with_suffix(".json"), MANIFEST_FORMAT, key)
    return sha is not None and sha == _sha256_file(lib)


def _recorded_sha256(path: Path, manifest: Path, fmt: str, key: str) -> str | None:
    """The SHA-256 that ``manifest`` records for ``path``, where both are this user's regular files and the
    manifest is of format ``fmt`` and names ``key``; else ``None``."""
    if not (_own_regular_file(path) and _own_regular_file(manifest)):
        return None
    try:
        doc = json.loads(manifest.read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    if not (isinstance(doc, dict) and doc.get("format") == fmt and doc.get("key") == key):
        return None
    return doc.get("sha256")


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


def caching_on() -> bool:
    """Whether the commands keep compiled programs between runs: ``$FCCBF_XLA_CACHE`` is not ``0``/``off``."""
    return os.environ.get("FCCBF_XLA_CACHE", "1").strip().lower() not in ("0", "off", "false", "no")


#: the persistent XLA cache's default bound (bytes): the least recently used programs go first past it
XLA_CACHE_MAX_BYTES = 1 << 30


def enable_compilation_cache(max_bytes: int | None = None) -> Path | None:
    """Switch on JAX's persistent compilation cache in the ``xla`` folder of the user's cache
    (:func:`cache_dir`, checked as the build cache is: a compiled program is code this process runs), bounded
    to ``max_bytes`` (default :data:`XLA_CACHE_MAX_BYTES`, or ``$FCCBF_XLA_CACHE_MAX_BYTES``; least recently
    used evicted first), for every program, the small ones of eager operations too (loading one takes a
    fraction of the tens of milliseconds its compile does). The commands call it at start, so
    that a second run on the same machine loads what the first compiled. ``$FCCBF_XLA_CACHE=0`` leaves it
    off; so does a folder JAX was already told (``jax_compilation_cache_dir`` set by the user), and so does
    a missing ``filelock`` (a dependency: JAX bounds the cache's size only with it). Returns the folder, or
    ``None`` where it stays off."""
    import jax

    if not caching_on():
        return None
    try:
        import filelock  # noqa: F401  (JAX's size bound needs it; unbounded is not offered)
    except ImportError:
        return None
    if jax.config.jax_compilation_cache_dir:                 # the user's own choice stands
        return Path(jax.config.jax_compilation_cache_dir)
    if max_bytes is None:
        env = os.environ.get("FCCBF_XLA_CACHE_MAX_BYTES")
        try:
            max_bytes = XLA_CACHE_MAX_BYTES if env is None else int(env)
        except ValueError:
            raise CacheError(f"FCCBF_XLA_CACHE_MAX_BYTES: an integer number of bytes, got {env!r}") from None
    if int(max_bytes) < 1:
        raise CacheError(f"the XLA cache's size bound (bytes): accepted is >= 1, got {max_bytes}")
    where = _private_dir(cache_dir() / "xla")
    jax.config.update("jax_compilation_cache_dir", str(where))
    jax.config.update("jax_compilation_cache_max_size", int(max_bytes))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    return where


EXECUTABLE_FORMAT = "fccbf-jax-executable/1"
#: the stored executables' bound (bytes, ``$FCCBF_EXECUTABLE_CACHE_MAX_BYTES``): the least recently used
#: go first past it
EXECUTABLE_CACHE_MAX_BYTES = 256 << 20


def source_digest(root) -> str:
    """The SHA-256 of every ``.py`` file under ``root`` (names and bytes): a stored program's key holds it, so
    that a changed line of the code it was traced from makes a new one."""
    root = Path(root)
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        h.update(str(path.relative_to(root)).encode() + b"\0")
        h.update(path.read_bytes() + b"\0")
    return h.hexdigest()


def _runtime_identity() -> list:
    """What a compiled program depends on besides its own code and inputs: JAX, jaxlib and XLA's flags, the
    backend and its devices, this machine's CPU (XLA compiles for the host's features), float64 on or off."""
    import jax
    import jaxlib

    dev = jax.devices()[0]
    return [jax.__version__, jaxlib.__version__, dev.platform, dev.client.platform_version, dev.device_kind,
            _host_identity(), bool(jax.config.jax_enable_x64), os.environ.get("XLA_FLAGS", "")]


def cached_executable(jitted, args: tuple, *, name: str, key_parts):
    """``jitted`` (a ``jax.jit``-ed function) compiled for ``args``, stored in the user's cache and loaded
    from it the next time: a second process skips the tracing, lowering and compiling alike.

    The key: ``key_parts`` (JSON; the caller names what its program closes over: the code's
    :func:`source_digest`, the constants, the static choices), the arguments' tree and every leaf's shape
    and dtype, and :func:`_runtime_identity`. An executable is code this process runs, so it is stored as
    the libraries are: in the user's private folder (:func:`cache_dir`), with a manifest of its key and
    the SHA-256 of its bytes, which are read once and checked before anything is loaded; an entry that
    does not verify is replaced, never loaded. Where JAX cannot serialise the executable, it is only
    compiled. A loaded program is not traced, so whatever checks run while tracing (the library's input
    checks) do not run: the caller checks its inputs first, or stores only programs of its own inputs
    (``fccbf-jax reproduce``'s scenario). Neither the compile nor the load holds Python's lock: a caller
    can do other work in a thread meanwhile (``reproduce`` loads Matplotlib). Returns a
    ``jax.stages.Compiled``, called with ``args``' structure."""
    import pickle

    import jax
    import numpy as np
    from jax.experimental import serialize_executable

    leaves, in_tree = jax.tree_util.tree_flatten(args)
    avals = [[list(np.shape(x)), str(jax.numpy.result_type(x))] for x in leaves]
    key = json.dumps([EXECUTABLE_FORMAT, name, key_parts, str(in_tree), avals, _runtime_identity()], default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:32]
    where = _private_dir(cache_dir() / "executables")
    path, manifest = where / f"{name}_{digest}.bin", where / f"{name}_{digest}.json"
    data = _verified_bytes(path, manifest, key)
    if data is not None:
        try:
            payload, trees = pickle.loads(data)
            compiled = serialize_executable.deserialize_and_load(payload, *pickle.loads(trees))
            os.utime(path)                                  # recently used: pruned last
            return compiled
        except Exception as exc:                           # noqa: BLE001  (a JAX that cannot load it: compile)
            log.warning("fccbf-jax: stored program %s does not load (%s); compiling it", path.name, exc)
    import threading

    lowered = jitted.trace(*args).lower()
    # Not written to JAX's persistent cache (it is stored here); and where JAX reads it back from there
    # all the same (a program someone compiled without this function), not stored: an executable loaded
    # from JAX's cache serialises without its code ("Function ... not found" when loaded again). JAX says
    # which through its monitoring events (its switch of the cache is read once per process).
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    here, hits = threading.get_ident(), []

    def on_event(event, **_):
        if event == "/jax/compilation_cache/cache_hits" and threading.get_ident() == here:
            hits.append(event)

    jax.monitoring.register_event_listener(on_event)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", float("inf"))
    try:
        compiled = lowered.compile()
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
        jax.monitoring.unregister_event_listener(on_event)
    if hits:
        log.info("fccbf-jax: program %s came from JAX's persistent cache; not stored", name)
        return compiled
    try:
        payload, in_t, out_t = serialize_executable.serialize(compiled)
        data = pickle.dumps((payload, pickle.dumps((in_t, out_t))))
    except Exception as exc:                               # noqa: BLE001  (not serialisable here: not stored)
        log.info("fccbf-jax: program %s not stored (%s)", name, exc)
        return compiled
    with _locked(where / f".{name}_{digest}.lock"):
        _write_private(path, data)
        _write_private(manifest, json.dumps({"format": EXECUTABLE_FORMAT, "key": key,
                                             "sha256": hashlib.sha256(data).hexdigest()}).encode())
    _prune(where, _executable_bound())
    return compiled


def _verified_bytes(path: Path, manifest: Path, key: str) -> bytes | None:
    """``path``'s bytes where they are what ``manifest`` records under ``key`` (read once, then hashed), else
    ``None``."""
    if not (_own_regular_file(path) and _own_regular_file(manifest)):
        return None                                          # nothing stored (or not a file of ours)
    sha = _recorded_sha256(path, manifest, EXECUTABLE_FORMAT, key)
    try:
        data = path.read_bytes()
    except OSError:
        data = None
    ok = sha is not None and data is not None and sha == hashlib.sha256(data).hexdigest()
    if not ok:
        log.warning("fccbf-jax: stored program %s did not verify (changed, truncated or another key); "
                    "replacing it", path.name)
    return data if ok else None


def _executable_bound() -> int:
    env = os.environ.get("FCCBF_EXECUTABLE_CACHE_MAX_BYTES")
    try:
        return EXECUTABLE_CACHE_MAX_BYTES if env is None else max(int(env), 0)
    except ValueError:
        raise CacheError(f"FCCBF_EXECUTABLE_CACHE_MAX_BYTES: an integer number of bytes, got {env!r}") from None


def _prune(where: Path, max_bytes: int) -> None:
    """Delete the least recently used stored programs (and their manifests) past ``max_bytes`` in all."""
    entries = sorted(where.glob("*.bin"), key=lambda p: p.stat().st_mtime, reverse=True)
    total = 0
    for p in entries:
        total += p.stat().st_size
        if total > max_bytes:
            for q in (p, p.with_suffix(".json")):
                with contextlib.suppress(OSError):
                    q.unlink()
