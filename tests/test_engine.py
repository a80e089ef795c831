"""The engine switch (fccbf_jax.sim.engine) behind fj.rollout, fj.batch_rollout and the tuning problem, and
the compiled programs the commands keep between runs (fccbf_jax.jaxc.cache)."""

import functools
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fccbf_jax as fj
from fccbf_jax.jaxc import cache as jcache
from fccbf_jax.sim.engine import choose_engine, fused_unavailable
from fccbf_jax.sim.loop import loop_preset

STEPS = 150
#: the state, the forces and the barrier: the fused loop's C and XLA's loop agree to rounding
TRAJECTORY_FIELDS = ("q", "qd", "pose", "force_normal", "force_used_normal", "h")

needs_cc = pytest.mark.skipif(fused_unavailable() is not None, reason=f"no fused C loop here: {fused_unavailable()}")


def test_the_switch_names_its_choice_and_refuses_what_cannot_run():
    assert choose_engine("vmap") == ("vmap", "asked for (engine=vmap)")
    with pytest.raises(fj.ValidationError, match=r"engine: accepted values are \('auto', 'fused', 'vmap'\)"):
        choose_engine("xla")
    franka = loop_preset("franka", 6)
    name, why = choose_engine("auto", loop=franka)
    assert name == "vmap" and "ideal loop only" in why and "franka" in why
    with pytest.raises(fj.ValidationError, match="engine=fused cannot run here: .*ideal loop only.*use engine=vmap"):
        choose_engine("fused", loop=franka)
    name, why = choose_engine("auto", schedule=object())
    assert name == "vmap" and "no schedule" in why
    told = fj.CONTROLLERS["fcscc"].replace(torque_limit=(50.0,) * 6)
    name, why = choose_engine("auto", config=told)
    assert name == "vmap" and "no filter QP" in why
    with pytest.raises(fj.ValidationError, match="--engine=fused cannot run here"):
        choose_engine("fused", config=told, what="--engine")


def test_without_a_compiler_auto_runs_xla_and_says_why(monkeypatch):
    """No C compiler (or, on a GPU, JAX's backend, which the switch reads first): auto runs XLA's loop and
    says why; fused asked for is refused with the same reason."""
    monkeypatch.setenv("CC", "/nonexistent/cc")
    name, why = choose_engine("auto")
    expected = "CC=" if jax.default_backend() == "cpu" else f"JAX's backend here is {jax.default_backend()}"
    assert name == "vmap" and expected in why
    with pytest.raises(fj.ValidationError, match=f"fused cannot run here: {expected}"):
        choose_engine("fused")


@functools.lru_cache(maxsize=None)
def _sec5(steps=STEPS):
    sc = fj.paper_scenario("simulation")
    return sc, sc.params["fcscc"], fj.CONTROLLERS["fcscc"]


@needs_cc
def test_rollout_defaults_to_the_fused_loop_with_xlas_trajectory_and_jit_over_the_arm(caplog):
    """fj.rollout_jit (the arm, the gains and dt traced): auto is the C loop, and it follows XLA's loop to
    1e-9 over the sec. V start (the wrist singularity included; the torque there to 1e-6 of its size)."""
    sc, p, cfg = _sec5()
    args = (sc.robot, p, sc.belief, sc.plant, sc.reference, sc.q0, sc.qd0)
    with caplog.at_level(logging.INFO, logger="fccbf_jax"):
        auto = fj.rollout_jit(*args, config=cfg, steps=STEPS, dt=sc.dt)
    assert "rollout runs on the fused engine" in caplog.text
    xla = fj.rollout_jit(*args, config=cfg, steps=STEPS, dt=sc.dt, engine="vmap")
    for f in TRAJECTORY_FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(auto, f)), np.asarray(getattr(xla, f)), rtol=0, atol=1e-9,
                                   err_msg=f)
    g, g_ref = np.asarray(auto.gamma), np.asarray(xla.gamma)
    assert np.max(np.abs(g - g_ref)) <= 1e-6 * np.max(np.abs(g_ref))
    np.testing.assert_array_equal(np.asarray(auto.status), np.asarray(xla.status))
    assert np.asarray(xla.force_normal).max() > 1.0         # the horizon reaches the surface


@needs_cc
def test_jit_over_a_batch_and_vmap_and_grad_of_the_default_rollout():
    """The call issue 30 found failing (jax.jit of batch_rollout over the arm and the batch: equal to XLA's
    loop), jax.vmap of fj.rollout on the default engine (equal to that batch), and jax.grad through it (the
    fused reverse loops against XLA's reverse mode)."""
    sc, p, cfg = _sec5()
    ks = jnp.asarray([250.0, 600.0])                 # the paper's surface and a stiffer one
    batch = fj.contact_batch(sc, ks, reference="fixed")
    run = jax.jit(fj.batch_rollout, static_argnames=fj.BATCH_STATIC_ARGNAMES)
    fused = run(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=STEPS, fields=("force_normal",))
    ref = run(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=STEPS, fields=("force_normal",), engine="vmap")
    np.testing.assert_allclose(np.asarray(fused.force_normal), np.asarray(ref.force_normal), rtol=0, atol=1e-9)
    assert np.asarray(ref.force_normal).max(axis=1).min() > 1.0        # both runs reach their surface

    def cost(scale, i, engine="auto"):
        one = jax.tree_util.tree_map(lambda x: x[i], batch)
        q = p.replace(impedance=p.impedance.replace(stiffness=p.impedance.stiffness * scale))
        tr = fj.rollout_jit(sc.robot, q, one.belief, one.plant, one.reference, sc.q0, sc.qd0, config=cfg,
                            steps=STEPS, dt=sc.dt, engine=engine)
        return jnp.mean(tr.force_normal ** 2)

    v = jax.jit(jax.vmap(lambda i: cost(1.0, i)))(jnp.arange(2))
    np.testing.assert_allclose(np.asarray(v), np.mean(np.asarray(ref.force_normal) ** 2, axis=1), rtol=1e-9)
    g = float(jax.jit(jax.grad(lambda s: cost(s, 1)))(1.0))
    g_ref = float(jax.jit(jax.grad(lambda s: cost(s, 1, "vmap")))(1.0))
    assert abs(g_ref) > 1e-6                               # the cost depends on the gain
    np.testing.assert_allclose(g, g_ref, rtol=1e-8)


def test_the_tuning_problem_takes_the_engine_and_keeps_the_choice():
    from fccbf_tuning.problem import TuningProblem

    pb = TuningProblem(scenario="simulation", horizon=50, batch_size=2, knots=4)
    assert pb.engine == "auto" and pb.fused is False          # a schedule: the vmap loop
    assert TuningProblem(scenario="simulation", horizon=50, batch_size=2, engine="vmap").fused is False
    with pytest.raises(fj.ValidationError, match="engine: accepted values"):
        TuningProblem(engine="xla")
    if fused_unavailable() is None:
        pb = TuningProblem(scenario="simulation", horizon=50, batch_size=2)
        assert pb.fused is True
        import dataclasses

        assert dataclasses.replace(pb, seed=3).fused is True


# -- the programs the commands keep (fccbf_jax.jaxc.cache) ---------------------------------------------------

class _Untraceable:
    """A jitted function that must not be traced again (its executable is to come from the cache)."""

    def __init__(self, fn):
        self.fn = fn

    def trace(self, *args):
        raise AssertionError("traced: the stored executable was not used")


def test_a_stored_program_is_loaded_verified_and_replaced_when_changed(tmp_path, monkeypatch, caplog):
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(tmp_path / "cache"))
    f = jax.jit(lambda x, y: {"s": jnp.sin(x) * y, "n": jnp.sum(x)})
    args = (jnp.arange(4.0), jnp.asarray(2.0))
    first = jcache.cached_executable(f, args, name="t", key_parts=["v1"])
    stored = sorted((tmp_path / "cache" / "executables").glob("t_*.bin"))
    assert len(stored) == 1 and (stored[0].stat().st_mode & 0o077) == 0
    again = jcache.cached_executable(_Untraceable(f), args, name="t", key_parts=["v1"])   # loaded, not traced
    for a, b in zip(jax.tree_util.tree_leaves(first(*args)), jax.tree_util.tree_leaves(again(*args))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(AssertionError, match="traced"):          # another key (a code change): compiled anew
        jcache.cached_executable(_Untraceable(f), args, name="t", key_parts=["v2"])
    data = bytearray(stored[0].read_bytes())
    data[len(data) // 2] ^= 0xFF                                    # a changed byte: never loaded
    stored[0].write_bytes(bytes(data))
    with caplog.at_level(logging.WARNING, logger="fccbf_jax"):
        with pytest.raises(AssertionError, match="traced"):
            jcache.cached_executable(_Untraceable(f), args, name="t", key_parts=["v1"])
    assert "did not verify" in caplog.text
    out = jcache.cached_executable(f, args, name="t", key_parts=["v1"])            # rebuilt and stored again
    np.testing.assert_allclose(np.asarray(out(*args)["s"]), 2 * np.sin(np.arange(4.0)))
    jcache.cached_executable(_Untraceable(f), args, name="t", key_parts=["v1"])
    monkeypatch.setenv("FCCBF_EXECUTABLE_CACHE_MAX_BYTES", "1")    # the bound: the oldest go first
    jcache.cached_executable(f, args, name="t", key_parts=["v3"])
    assert len(list((tmp_path / "cache" / "executables").glob("t_*.bin"))) <= 1


def test_the_commands_compilation_cache_is_bounded_private_and_can_be_turned_off(tmp_path, monkeypatch):
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setenv("FCCBF_XLA_CACHE", "0")
    assert jcache.enable_compilation_cache() is None
    monkeypatch.setenv("FCCBF_XLA_CACHE", "1")
    names = ("jax_compilation_cache_dir", "jax_compilation_cache_max_size", "jax_persistent_cache_min_compile_time_secs")
    before = {n: getattr(jax.config, n) for n in names}
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        where = jcache.enable_compilation_cache(max_bytes=1 << 20)
        assert where == tmp_path / "cache" / "xla" and (where.stat().st_mode & 0o077) == 0
        assert jax.config.jax_compilation_cache_dir == str(where)
        assert jax.config.jax_compilation_cache_max_size == 1 << 20
        with pytest.raises(jcache.CacheError, match="size bound"):
            jax.config.update("jax_compilation_cache_dir", None)
            jcache.enable_compilation_cache(max_bytes=0)
        jax.config.update("jax_compilation_cache_dir", str(tmp_path / "mine"))
        assert jcache.enable_compilation_cache() == tmp_path / "mine"        # the user's own choice stands
    finally:
        for n, v in before.items():
            jax.config.update(n, v)


def test_a_program_read_back_from_jaxs_own_cache_is_not_stored(tmp_path, monkeypatch):
    """An executable JAX read back from its persistent cache serialises without its code (loaded again, it
    fails with "Function ... not found"): cached_executable stores only what it compiled itself."""
    if not jax.config.jax_compilation_cache_dir:
        pytest.skip("JAX's persistent compilation cache is off in this session (FCCBF_TEST_COMPILE_CACHE=0)")
    monkeypatch.setenv("FCCBF_CACHE_DIR", str(tmp_path / "cache"))
    f = jax.jit(lambda x: jnp.cumsum(jnp.cos(x) * x) + jnp.flip(x))
    x = jnp.linspace(0.0, 1.0, 37)
    want = np.cumsum(np.cos(np.asarray(x)) * np.asarray(x)) + np.asarray(x)[::-1]
    before = jax.config.jax_persistent_cache_min_compile_time_secs
    try:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)   # f lands in JAX's cache
        f.trace(x).lower().compile()
        jax.clear_caches()
        out = jcache.cached_executable(f, (x,), name="own", key_parts=["1"])
    finally:
        jax.config.update("jax_persistent_cache_min_compile_time_secs", before)
    np.testing.assert_allclose(np.asarray(out(x)), want, rtol=1e-12)
    assert not list((tmp_path / "cache" / "executables").glob("own_*.bin"))     # read back: not stored
    g = jax.jit(lambda x: jnp.cumsum(jnp.sin(x) * x) - jnp.flip(x))             # never in JAX's cache
    jcache.cached_executable(g, (x,), name="own", key_parts=["2"])
    loaded = jcache.cached_executable(_Untraceable(g), (x,), name="own", key_parts=["2"])
    np.testing.assert_allclose(np.asarray(loaded(x)), np.cumsum(np.sin(np.asarray(x)) * np.asarray(x))
                               - np.asarray(x)[::-1], rtol=1e-12)
