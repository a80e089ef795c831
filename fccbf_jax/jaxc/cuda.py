"""The fused loop as one CUDA kernel: one thread per example, the whole loop in registers.

Run on a GPU once so far: an H200 with jax 0.11.2 (2026-12-21, ``docs/performance.md``), where
``tests/test_fused_cuda.py`` passes; the tests skip without a GPU, so CI does not run them.

:func:`~fccbf_jax.jaxc.fused.fused_scan` with ``backend="cuda"`` lands here.
The body's jaxpr is evaluated lane-wise at a block of one (every scalar of
the model one scalar: the 6x6 products, the recursions over the joints and
the QP all unrolled) and translated to C by :mod:`fccbf_jax.jaxc.codegen`
as an inlined ``__device__`` function. A generated kernel loads its
example's carry, runs ``length`` iterations without touching memory, and
stores the carry back; XLA calls it through a generated XLA FFI handler
(``jax.ffi``), on XLA's stream, inside ``jit``.

Why not Pallas: Triton took 129.5 s to compile the closed loop's kernel on an
H200 (``benchmarks/results/gpu_h200_fused_smoke.log``); the body is about
seven thousand scalar operations, which Triton handles as tensor operations
on blocks. ``nvcc`` sees scalar C.

Build: ``nvcc`` (``$NVCC``, ``$CUDA_HOME/bin/nvcc``, the ``PATH``, or
``/usr/local/cuda/bin/nvcc``), for the GPU's own architecture, with the FFI
headers of the installed ``jaxlib``; once per source, in the user's verified
build cache (:mod:`fccbf_jax.jaxc.cache`, folder ``cuda``).
Floating point stays IEEE (no ``--use_fast_math``: the NaN and singularity
checks need it); ``nvcc`` contracts ``a * b + c`` to fused multiply-adds, so
results differ from the XLA loop in the last bits.
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import shutil
from pathlib import Path

import jax
import numpy as np

from ..validation import ValidationError

#: threads per CUDA block (examples per block)
THREADS = 128

_REGISTERED: dict[str, ctypes.CDLL] = {}    # FFI target name -> its library (kept loaded)


def nvcc_path() -> str | None:
    """The ``nvcc`` the CUDA backend builds with, or None."""
    for cand in (os.environ.get("NVCC"),
                 os.environ.get("CUDA_HOME") and os.path.join(os.environ["CUDA_HOME"], "bin", "nvcc"),
                 shutil.which("nvcc"), "/usr/local/cuda/bin/nvcc", *sorted(glob.glob("/usr/local/cuda-*/bin/nvcc"))[::-1]):
        if cand and os.path.isfile(cand) and os.access(cand, os.X_OK):
            return cand
    return None


def available() -> bool:
    """Whether ``backend="cuda"`` can run here: JAX's default device is a CUDA GPU and ``nvcc`` is found."""
    return (jax.default_backend() == "gpu" and getattr(jax.devices()[0], "compute_capability", None) is not None
            and nvcc_path() is not None)


def _arch() -> str:
    cc = getattr(jax.devices()[0], "compute_capability", None)
    if not cc:
        raise ValidationError("backend='cuda': JAX's default device reports no CUDA compute capability")
    major, minor = str(cc).split(".")[:2]
    return f"sm_{major}{minor}"


def kernel_source(body_closed, row_dtypes, name: str, threads: int = THREADS) -> str:
    """CUDA C++ of the loop's kernel ``{name}_kernel(n, length, g0, g1, ...)``: ``body_closed`` (one
    iteration, one scalar per row in and out, as ``(1,)`` arrays) through ``codegen.c_module(...,
    device=True)``, inlined into a loop over ``length`` iterations per thread. ``g`` are the rows' dtype
    groups (``fused.dtype_groups``), each ``(rows, n)``, read at the start and written at the end."""
    from . import codegen
    from .fused import dtype_groups

    nr = len(row_dtypes)
    body = codegen.c_module([(body_closed, "fccbf_fused_body", [f"in_{i}" for i in range(nr)],
                              [f"out_{i}" for i in range(nr)])],
                            header_comment="one iteration of a fused loop, one example", device=True)
    groups = dtype_groups(row_dtypes)
    ct = [codegen.c_type(d) for d in row_dtypes]
    where = {r: (g, p) for g, (_, idx) in enumerate(groups) for p, r in enumerate(idx)}
    params = ", ".join(f"{codegen.c_type(d)} *__restrict__ g{g}" for g, (d, _) in enumerate(groups))
    k = [f"extern \"C\" __global__ void __launch_bounds__({threads}) {name}_kernel(int64_t n, int64_t length, "
         f"{params}) {{",
         "    const int64_t i = (int64_t)blockIdx.x * blockDim.x + threadIdx.x;",
         "    if (i >= n) return;"]
    k += [f"    {ct[r]} c{r} = g{where[r][0]}[{where[r][1]} * n + i], d{r};" for r in range(nr)]
    args = ", ".join([f"&c{r}" for r in range(nr)] + [f"&d{r}" for r in range(nr)])
    k += ["    for (int64_t s = 0; s < length; s++) {",
          f"        fccbf_fused_body({args});",
          "        " + " ".join(f"c{r} = d{r};" for r in range(nr)),
          "    }"]
    k += [f"    g{where[r][0]}[{where[r][1]} * n + i] = c{r};" for r in range(nr)]
    return body + "\n" + "\n".join(k + ["}", ""])


def handler_source(row_dtypes, name: str, threads: int = THREADS) -> str:
    """The XLA FFI handler ``name`` that launches ``{name}_kernel`` on XLA's stream: one ``(rows, n)``
    array per dtype group in and out (aliased; copied first where XLA did not alias them), attribute
    ``length``."""
    from . import codegen
    from .fused import dtype_groups

    groups = dtype_groups(row_dtypes)
    ng = len(groups)
    gtypes = [codegen.c_type(d) for d, _ in groups]
    rows_per = ", ".join(str(len(idx)) for _, idx in groups)
    h = ["#include <cuda_runtime.h>",
         "#include <string>",
         '#include "xla/ffi/api/ffi.h"',
         "namespace ffi = xla::ffi;",
         "",
         f"static ffi::Error {name}_launch(cudaStream_t stream, ffi::RemainingArgs args, ffi::RemainingRets rets,",
         "                                 int64_t length) {",
         f"    const int64_t rows[{ng}] = {{{rows_per}}};",
         f"    if (args.size() != {ng} || rets.size() != {ng})",
         f'        return ffi::Error::InvalidArgument("fused CUDA loop: expected {ng} arrays in and out");',
         f"    void *ptr[{ng}];",
         "    int64_t n = -1;",
         f"    for (int g = 0; g < {ng}; g++) {{",
         "        auto a = args.get<ffi::AnyBuffer>(g);",
         "        auto r = rets.get<ffi::AnyBuffer>(g);",
         "        if (a.has_error()) return a.error();",
         "        if (r.has_error()) return r.error();",
         "        ptr[g] = (*r)->untyped_data();",
         "        const int64_t count = (int64_t)(*r)->element_count();",
         "        if (count % rows[g] != 0 || (n >= 0 && count / rows[g] != n))",
         '            return ffi::Error::InvalidArgument("fused CUDA loop: the arrays disagree on the batch");',
         "        n = count / rows[g];",
         "        if (a->untyped_data() != ptr[g]) {   // not aliased: start from a copy of the input",
         "            cudaError_t e = cudaMemcpyAsync(ptr[g], a->untyped_data(), (*r)->size_bytes(),",
         "                                            cudaMemcpyDeviceToDevice, stream);",
         "            if (e != cudaSuccess) return ffi::Error::Internal(std::string(\"fused CUDA loop: copy: \") +",
         "                                                              cudaGetErrorString(e));",
         "        }",
         "    }",
         "    if (n <= 0 || length <= 0) return ffi::Error::Success();",
         f"    const int64_t blocks = (n + {threads - 1}) / {threads};",
         f"    {name}_kernel<<<(unsigned)blocks, {threads}, 0, stream>>>(n, length, "
         + ", ".join(f"({t} *)ptr[{g}]" for g, t in enumerate(gtypes)) + ");",
         "    cudaError_t e = cudaGetLastError();",
         "    if (e != cudaSuccess)",
         '        return ffi::Error::Internal(std::string("fused CUDA loop: launch: ") + cudaGetErrorString(e));',
         "    return ffi::Error::Success();",
         "}",
         "",
         f"XLA_FFI_DEFINE_HANDLER_SYMBOL({name}, {name}_launch,",
         "                              ffi::Ffi::Bind().Ctx<ffi::PlatformStream<cudaStream_t>>()",
         "                                  .RemainingArgs().RemainingRets().Attr<int64_t>(\"length\"));",
         ""]
    return "\n".join(h)


def build(source: str, *, arch: str, flags=("-O3",), build_dir=None) -> Path:
    """``source`` (CUDA C++) compiled by ``nvcc`` to a shared library, once (cached by hash)."""
    nvcc = nvcc_path()
    if nvcc is None:
        raise ValidationError("backend='cuda' needs nvcc: set NVCC or CUDA_HOME, or put nvcc on the PATH "
                              "(or use backend='pallas')")
    cmd = [nvcc, *flags, f"-arch={arch}", "-std=c++17", "-shared", "-Xcompiler", "-fPIC",
           f"-I{jax.ffi.include_dir()}"]
    from .cache import cached_build

    return cached_build(source, lambda src, out: [*cmd, "-o", str(out), str(src)],
                        key=" ".join(cmd[1:]) + " jaxlib " + jax.__version__, compiler=nvcc, build_dir=build_dir,
                        folder="cuda", prefix="fused", suffix=".cu", what="the fused CUDA loop", error=RuntimeError)


def loop_call(body_closed, row_dtypes, length: int, groups_in, *, threads: int = THREADS, flags=("-O3",)):
    """``length`` iterations of ``body_closed`` (one scalar per row in, one per row out) for every column
    of ``groups_in`` (one ``(rows, n)`` array per dtype group of ``row_dtypes``), as one CUDA kernel;
    returns the updated arrays. Builds and registers the kernel on first use."""
    placeholder = "FCCBF_NAME"
    src = (kernel_source(body_closed, row_dtypes, placeholder, threads) + "\n"
           + handler_source(row_dtypes, placeholder, threads))
    name = "fccbf_fused_" + hashlib.sha256(src.encode()).hexdigest()[:16]
    src = src.replace(placeholder, name)
    if name not in _REGISTERED:
        path = build(src, arch=_arch(), flags=flags)
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(name, jax.ffi.pycapsule(getattr(lib, name)), platform="CUDA")
        _REGISTERED[name] = lib
    call = jax.ffi.ffi_call(name, [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in groups_in],
                            input_output_aliases={g: g for g in range(len(groups_in))})
    return call(*groups_in, length=np.int64(length))
