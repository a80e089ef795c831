"""The CUDA backend of the fused loop, on a machine without a GPU: the generated kernel run on the host
(CUDA's qualifiers defined away, a loop over the threads) against the vmap loop, the full source through
nvcc where there is one, and the errors. The GPU run itself is ``benchmarks/fused_smoke.py``."""

import ctypes
import shutil
import subprocess

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fccbf_jax.jaxc import codegen
from fccbf_jax.jaxc import cuda as fused_cuda
from fccbf_jax.jaxc.fused import _dce, dtype_groups, _scalar_body, fused_scan
from fccbf_jax.validation import ValidationError

from test_lanes import _close, _pendulum

# what a CUDA compiler provides, for the host: one thread at a time
_HOST_PRELUDE = """
#include <stdint.h>
#define __global__
#define __device__
#define __forceinline__ inline
#define __launch_bounds__(n)
#define __restrict__ __restrict
struct fccbf_dim { int64_t x; };
static fccbf_dim blockIdx, blockDim, threadIdx;
"""


def _pendulum_carry(n):
    q0 = jnp.stack([jnp.linspace(-2.0, 2.0, n), jnp.linspace(0.5, -0.5, n)])
    return (q0, jnp.zeros_like(q0), jnp.zeros(n, bool), jnp.zeros(n, jnp.int32))


def _program(body, carry):
    leaves, tree = jax.tree_util.tree_flatten(carry)
    shapes, dtypes = [x.shape[:-1] for x in leaves], [x.dtype for x in leaves]
    flat = lambda *f: jax.tree_util.tree_leaves(body(jax.tree_util.tree_unflatten(tree, f)))  # noqa: E731
    closed = _dce(jax.make_jaxpr(flat)(*[jax.ShapeDtypeStruct(s, d) for s, d in zip(shapes, dtypes)]))
    jaxpr, row_dts = _scalar_body(closed, shapes, dtypes)
    return jaxpr, row_dts, leaves, tree


def test_generated_kernel_run_on_the_host_matches_the_vmap_loop(tmp_path):
    cxx = shutil.which("g++") or shutil.which("c++")
    if cxx is None:
        pytest.skip("no C++ compiler")
    n, steps, threads = 13, 300, 4           # 13 examples in CUDA blocks of 4: the last block is partly idle
    carry = _pendulum_carry(n)
    jaxpr, row_dts, leaves, tree = _program(_pendulum, carry)
    groups = dtype_groups(row_dts)
    src = fused_cuda.kernel_source(jaxpr, row_dts, "k", threads)
    ctypes_of = {np.dtype(np.float64): "double", np.dtype(np.int32): "int32_t"}
    params = ", ".join(f"{ctypes_of[d]} *g{g}" for g, (d, _) in enumerate(groups))
    args = ", ".join(f"g{g}" for g in range(len(groups)))
    harness = (f'extern "C" void run(int64_t n, int64_t length, {params}) {{\n'
               f"    blockDim.x = {threads};\n"
               f"    for (int64_t b = 0; b < (n + {threads - 1}) / {threads} + 1; b++)   // one block too many\n"
               f"        for (int64_t t = 0; t < {threads}; t++) {{\n"
               f"            blockIdx.x = b; threadIdx.x = t; k_kernel(n, length, {args});\n"
               "        }\n}\n")
    (tmp_path / "k.cpp").write_text(_HOST_PRELUDE + src + harness)
    res = subprocess.run([cxx, "-O1", "-std=c++17", "-shared", "-fPIC", "-o", str(tmp_path / "k.so"),
                          str(tmp_path / "k.cpp")], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]
    lib = ctypes.CDLL(str(tmp_path / "k.so"))
    rows = [np.asarray(r) for x in leaves for r in np.asarray(x).reshape(-1, n).astype(
        np.int32 if x.dtype == np.bool_ else x.dtype)]
    arrays = [np.ascontiguousarray(np.stack([rows[i] for i in idx])) for _, idx in groups]
    lib.run(ctypes.c_int64(n), ctypes.c_int64(steps), *[a.ctypes.data_as(ctypes.c_void_p) for a in arrays])
    out_rows = [None] * len(rows)
    for a, (_, idx) in zip(arrays, groups):
        for p, i in enumerate(idx):
            out_rows[i] = a[p]
    got, pos = [], 0
    for x in leaves:
        c = int(np.prod(x.shape[:-1]))
        got.append(np.stack(out_rows[pos:pos + c]).reshape(x.shape).astype(x.dtype))
        pos += c
    got = jax.tree_util.tree_unflatten(tree, got)
    want = jax.vmap(lambda c: jax.lax.fori_loop(0, steps, lambda _, x: _pendulum(x), c),
                    in_axes=-1, out_axes=-1)(carry)
    assert np.any(np.asarray(got[2])) and not np.all(np.asarray(got[2]))
    _close(got, want, tol=1e-12)


def test_full_source_compiles_with_nvcc(tmp_path):
    nvcc = fused_cuda.nvcc_path()
    if nvcc is None:
        pytest.skip("no nvcc")
    jaxpr, row_dts, _, _ = _program(_pendulum, _pendulum_carry(4))
    src = fused_cuda.kernel_source(jaxpr, row_dts, "k") + fused_cuda.handler_source(row_dts, "k")
    (tmp_path / "k.cu").write_text(src)
    res = subprocess.run([nvcc, "-c", "-arch=sm_80", "-std=c++17", "-Xcompiler", "-fPIC",
                          f"-I{jax.ffi.include_dir()}", "-o", str(tmp_path / "k.o"), str(tmp_path / "k.cu")],
                         capture_output=True, text=True)
    assert res.returncode == 0, res.stderr[-3000:]


def test_device_code_and_errors():
    jaxpr = jax.make_jaxpr(lambda x: (jnp.sin(x) * 2.0,))(jax.ShapeDtypeStruct((3,), jnp.float64))
    src = codegen.c_module([(jaxpr, "f", ["x"], ["y"])], device=True)
    assert "static __device__ __forceinline__ int f(const double *__restrict__ x" in src
    assert " restrict " not in src and "*restrict " not in src
    with pytest.raises(codegen.CodegenError, match="split"):
        codegen.c_module([(jaxpr, "f", ["x"], ["y"])], device=True, split=100)
    if jax.default_backend() != "gpu":
        assert not fused_cuda.available()
        with pytest.raises(ValidationError, match="backend='cuda' needs a CUDA GPU"):
            fused_scan(_pendulum, _pendulum_carry(4), 3, backend="cuda")
    with pytest.raises(ValidationError, match="backend must be"):
        fused_scan(_pendulum, _pendulum_carry(4), 3, backend="metal")


@pytest.mark.skipif(not fused_cuda.available(), reason="needs a CUDA GPU and nvcc")
@pytest.mark.parametrize("dtype", [jnp.float64, jnp.float32])
def test_kernel_on_the_gpu_matches_the_vmap_loop(dtype):
    """On a GPU: the generated kernel run through XLA's FFI equals the vmap loop (pendulum, 300 examples,
    not a multiple of the block), and the closed loop's peak forces and status bits equal the vmap loop's."""
    import fccbf_jax as fj
    from fccbf_jax.jaxc.fused import monte_carlo_summary
    from fccbf_jax.sim.plant import AnalyticPlant
    from fccbf_jax.sim.rollout import loop_init, loop_step

    n, steps = 300, 200
    carry = jax.tree_util.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x,
                                   _pendulum_carry(n))
    got = jax.jit(lambda c: fused_scan(_pendulum, c, steps, backend="cuda"))(carry)
    want = jax.vmap(lambda c: jax.lax.fori_loop(0, steps, lambda _, x: _pendulum(x), c),
                    in_axes=-1, out_axes=-1)(carry)
    _close(got, want, tol=1e-9 if dtype == jnp.float64 else 2e-3)   # nvcc contracts to FMAs

    sc = fj.paper_scenario("simulation", dtype=dtype)
    cfg, params = fj.CONTROLLERS["fcscc_ndob"], sc.params["fcscc_ndob"]

    def make_loop(k):
        contact = sc.plant.replace(stiffness=jnp.stack([0 * k, 0 * k, k]))
        plant = AnalyticPlant(robot=sc.robot, contact=contact, dt=jnp.asarray(sc.dt, k.dtype))
        c0 = loop_init(plant, params, cfg, sc.reference, sc.q0, sc.qd0)
        return c0, lambda c, i: loop_step(plant, params, fj.exact_belief(contact), cfg, sc.reference, c, i)

    ks = jnp.linspace(100.0, 2000.0, 300).astype(dtype)
    a = jax.jit(lambda k: monte_carlo_summary(make_loop, k, 600, fused=True, backend="cuda"))(ks)
    b = jax.jit(lambda k: monte_carlo_summary(make_loop, k, 600, fused=False))(ks)
    ok = (np.asarray(b.status) & fj.NONFINITE) == 0
    assert ok.sum() > 250
    same = np.asarray(a.status)[ok] == np.asarray(b.status)[ok]
    if dtype == jnp.float64:
        assert same.all(), int((~same).sum())
    else:   # float32: nvcc's FMAs can flip a flag decided at its threshold in a sample (FILTER_ACTIVE, say)
        print(f"float32: status bits differ in {int((~same).sum())} of {int(ok.sum())} runs")
        assert same.mean() >= 0.9, int((~same).sum())
    pa, pb = np.asarray(a.peak_force)[ok], np.asarray(b.peak_force)[ok]
    if dtype == jnp.float64:
        np.testing.assert_allclose(pa, pb, rtol=1e-6, atol=0)
    else:   # float32: a run near its threshold can take another path (H200, 2026-12-21: 2 of 298 runs, 3.2 %)
        rel = np.abs(pa - pb) / np.abs(pb)
        print(f"float32: peak force within 5e-3 in {int((rel <= 5e-3).sum())} of {rel.size} runs, worst {rel.max():.2e}")
        assert np.mean(rel <= 5e-3) >= 0.98 and rel.max() <= 0.05


@pytest.mark.skipif(not fused_cuda.available(), reason="needs a CUDA GPU and nvcc")
def test_the_monte_carlos_measures_summed_in_the_kernel_match_the_vmap_loop():
    """The Monte Carlo's CUDA engine (``fccbf-jax montecarlo`` on a GPU with nvcc): every run's measures
    summed on the fly in one generated kernel equal those of the ``jax.vmap`` reference (float64; nvcc's
    FMAs differ from XLA's in the last bits, so 1e-6 relative), with the same flags."""
    import fccbf_jax as fj
    from fccbf_jax.sim.batch import batch_measures_on_the_fly

    sc = fj.paper_scenario("experiment", dtype=jnp.float64)
    cfg = fj.CONTROLLERS["fcscc"].replace(barrier="robust", singular_damping=0.05)
    params = sc.params["fcscc"]
    batch = fj.contact_batch(sc, jnp.linspace(100.0, 2000.0, 300), model_stiffness=jnp.full((300,), 450.0),
                             belief_interval=(100.0, 2000.0))

    def run(fused):
        return jax.jit(lambda p: batch_measures_on_the_fly(sc.robot, p, batch, sc.q0, sc.qd0, config=cfg, steps=1500,
                                                           dt=sc.dt, fused=fused))(params)

    got, want = run(True), run(False)
    for name, g, w in zip(got._fields, got, want):
        g, w = np.asarray(g), np.asarray(w)
        if g.dtype == bool:
            np.testing.assert_array_equal(g, w, err_msg=name)
        else:
            np.testing.assert_allclose(g, w, rtol=1e-6, atol=1e-9, err_msg=name)
    assert np.asarray(want.peak_force).max() > 5.0
