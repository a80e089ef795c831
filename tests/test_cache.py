"""The build cache (fccbf_jax.jaxc.cache): per user, private, every library verified before it is loaded;
planted, truncated or foreign entries are rebuilt or refused, never loaded; two processes building at once
build once."""

import ctypes
import json
import os
import shutil
import subprocess
import sys
import textwrap

import pytest

from fccbf_jax.jaxc.codegen import CodegenError, build_library, load_library
from fccbf_jax.jaxc import cache

pytestmark = pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                                reason="no C compiler")

SOURCE = "int answer(void) { return 42; }\n"
PLANTED = "int answer(void) { return -999; }\n"


@pytest.fixture
def cache_root(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(root))
    return root


def _answer(path):
    return ctypes.CDLL(str(path)).answer()


def _compile(src, out, tmp_path):
    f = tmp_path / "planted.c"
    f.write_text(src)
    subprocess.run([shutil.which("cc") or shutil.which("gcc"), "-shared", "-fPIC", "-o", str(out), str(f)],
                   check=True)


def test_the_cache_is_private_and_keyed(cache_root):
    lib = build_library(SOURCE)
    assert lib.parent.parent == cache_root and _answer(lib) == 42
    assert os.stat(cache_root).st_mode & 0o777 == 0o700
    manifest = json.loads(lib.with_suffix(".json").read_text())
    assert manifest["format"] == cache.MANIFEST_FORMAT and len(manifest["sha256"]) == 64
    assert build_library(SOURCE) == lib                     # a hit
    assert build_library(SOURCE, ("-O1",)) != lib           # other flags, another entry


@pytest.mark.parametrize("how", ["planted library", "planted library and manifest", "truncated", "empty"])
def test_a_bad_entry_is_rebuilt_never_loaded(cache_root, tmp_path, how, caplog):
    lib = build_library(SOURCE)
    if how.startswith("planted"):
        _compile(PLANTED, lib, tmp_path)                       # the expected name, another library
        if how == "planted library and manifest":              # a manifest of the planted bytes, the old key
            doc = json.loads(lib.with_suffix(".json").read_text())
            doc["sha256"] = cache._sha256_file(lib)
            doc["key"] = doc["key"] + " "
            lib.with_suffix(".json").write_text(json.dumps(doc))
        else:
            lib.with_suffix(".json").unlink()
    elif how == "truncated":
        data = lib.read_bytes()
        lib.write_bytes(data[: len(data) // 3])
    else:
        lib.write_bytes(b"")
    with caplog.at_level("WARNING", logger="fccbf_jax"):
        again = build_library(SOURCE)
    assert again == lib and _answer(again) == 42
    assert "did not verify" in caplog.text


@pytest.mark.parametrize("fault", ["group-writable", "symlink", "file"])
def test_an_unsafe_cache_folder_is_refused(tmp_path, monkeypatch, fault):
    root = tmp_path / "shared"
    if fault == "group-writable":
        root.mkdir()
        os.chmod(root, 0o777)
    elif fault == "symlink":
        (tmp_path / "elsewhere").mkdir(mode=0o700)
        root.symlink_to(tmp_path / "elsewhere")
    else:
        root.write_text("not a folder")
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(root))
    with pytest.raises(cache.CacheError, match=str(root)):
        build_library(SOURCE)


@pytest.mark.skipif(os.getuid() != 0, reason="needs root to make a folder of another user")
def test_a_cache_folder_of_another_user_is_refused(tmp_path, monkeypatch):
    root = tmp_path / "theirs"
    root.mkdir(mode=0o700)
    os.chown(root, 12345, 12345)
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(root))
    with pytest.raises(cache.CacheError, match="owned by uid 12345"):
        build_library(SOURCE)


def test_two_processes_building_at_once_build_once(cache_root, tmp_path):
    script = textwrap.dedent(f"""
        import sys
        from fccbf_jax.jaxc.codegen import build_library
        lib = build_library({SOURCE!r} + "/* " + sys.argv[1] + " */\\n")
        print(lib)
    """)
    procs = [subprocess.Popen([sys.executable, "-c", script, "same"], stdout=subprocess.PIPE, text=True,
                              env={**os.environ, "FCCBF_CACHE_DIR": str(cache_root)}) for _ in range(3)]
    paths = {p.communicate(timeout=120)[0].strip() for p in procs}
    assert all(p.returncode == 0 for p in procs) and len(paths) == 1
    lib = paths.pop()
    assert _answer(lib) == 42 and cache.verified_library(type(cache_root)(lib), json.loads(
        type(cache_root)(lib).with_suffix(".json").read_text())["key"])
    assert not [f for f in os.listdir(cache_root / "c") if f.endswith(".tmp")]   # no half-written leftovers


@pytest.mark.parametrize("cc, match", [("/nonexistent/cc", "is not an executable"), ("gcc -m32", "cannot|failed")])
def test_a_broken_compiler_is_a_clear_error(cache_root, monkeypatch, cc, match):
    if cc.startswith("gcc") and shutil.which("gcc") is None:
        pytest.skip("no gcc")
    monkeypatch.setenv("CC", cc)
    with pytest.raises(CodegenError, match=match):
        load_library(build_library(SOURCE + "/* " + cc + " */\n"))
