"""Strict numerics for the tests only (never at import of the library)."""

import functools
import os
import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_rank_promotion", "raise")

# JAX's persistent compilation cache, shared by the two test workers and kept between runs: the
# same closed loop is compiled by many test files (and again after each file's cache clearing
# below); from the second time on it is read from disk. The key is the compiled program itself,
# so a code change never reuses a stale executable (old entries stay: delete the folder when it
# grows). FCCBF_TEST_COMPILE_CACHE=0 turns it off;
# another path moves it.
_CACHE = os.environ.get("FCCBF_TEST_COMPILE_CACHE", str(pathlib.Path(__file__).parents[1] / ".pytest_cache" / "jax"))
if _CACHE != "0":
    jax.config.update("jax_compilation_cache_dir", _CACHE)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)

import fccbf_jax as fj  # noqa: E402


def installed(dist: str) -> bool:
    """Whether the distribution ``dist`` is installed (an optional extra's package)."""
    from importlib import metadata

    try:
        metadata.distribution(dist)
        return True
    except metadata.PackageNotFoundError:
        return False


#: the URDF arms (the Panda, the UR5, ...) come from example-robot-data (the [robots] extra; the test extras
#: install it)
needs_erd = pytest.mark.skipif(not installed("example-robot-data"),
                               reason="example-robot-data (the [robots] extra) is not installed")

#: One jitted rollout shared by every test (and by fccbf_jax.apps.reproduce), so each
#: static configuration compiles once per session.
from fccbf_jax.apps.reproduce import _run  # noqa: E402

#: the XLA loop (engine="vmap"): what these tests were written against; the engine switch and the fused
#: loop behind the default have their own tests (test_engine.py)
RUN = functools.partial(_run, engine="vmap")


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Free each test module's compiled executables when it ends.

    XLA's CPU JIT maps about 1300-1500 memory regions per compiled rollout; the
    kernel's default limit is 65530 maps per process, and the whole suite in one
    process compiles more than that allows: past it, a later compile segfaults
    inside XLA. Clearing JAX's caches between modules unmaps them (measured: 4264
    maps after three compiles, 635 after ``jax.clear_caches()``); shared results
    (``paper_runs``) are NumPy and survive.
    """
    yield
    import gc

    jax.clear_caches()
    gc.collect()


@functools.lru_cache(maxsize=None)
def paper_runs(scenario: str):
    """Trajectories, summaries and scenario of the reproduce job (cached)."""
    from fccbf_jax.apps.reproduce import run_scenario

    sc, trajs, summ, _ = run_scenario(scenario, progress=lambda *_: None)
    return sc, trajs, summ


@pytest.fixture(scope="session")
def sim():
    return paper_runs("simulation")


@pytest.fixture(scope="session")
def experiment():
    return paper_runs("experiment")


@pytest.fixture(scope="session")
def puma():
    return fj.puma560()
