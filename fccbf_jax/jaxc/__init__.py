"""jaxc: the compiler package. A jaxpr becomes C (scalar, or vectors over a batch), CUDA or a lane-wise
JAX program; a ``lax.scan`` over a batch becomes one generated loop.

It imports nothing of the physics (``control``, ``robots``, ``sim``, ``deploy``, ``environment``; only
:mod:`fccbf_jax.validation`'s error), and the physics imports only the names below
(``tests/test_layout.py``). Its modules:

* :mod:`.lanes`: a jaxpr evaluated lane-wise, every scalar one vector over the batch (:func:`batch_minor`);
* :mod:`.codegen`: a jaxpr as C99 (:func:`c_module`, :func:`c_header`, :func:`jaxpr_to_c`), compiled and
  called through ``ctypes`` (:class:`CFunction`);
* :mod:`.kernels`: hand-written C for the jaxpr equations the translation would make too large (the filter
  QPs' active-set searches, registered by the name of their ``jax.jit``);
* :mod:`.vector_c`: the same C with every value a vector of examples (GCC's vector extensions);
* :mod:`.fused`: :func:`fused_loop` and :func:`fused_scan`, a batched scan as one generated C loop (CPU),
  CUDA kernel (run on one H200 so far, jax 0.11.2: docs/performance.md) or Pallas kernel; :mod:`.ffi` calls the C loop
  as an XLA FFI custom call, :mod:`.cuda` builds the kernel;
* :mod:`.cache`: the per-user build cache that verifies a library before it is loaded, and JAX's persistent
  compilation cache in the same folder (:func:`enable_compilation_cache`), and whole compiled programs stored
  and verified the same way (:func:`cached_executable`).
"""

from .cache import CacheError, cached_executable, caching_on, enable_compilation_cache, source_digest
from .codegen import (
    CFunction,
    CodegenError,
    build_library,
    c_header,
    c_literal,
    c_module,
    c_type,
    compiler_command,
    jaxpr_to_c,
    load_library,
)
from .fused import C_BLOCK, FusedOptions, RolloutSummary, default_backend, fused_loop, fused_scan, monte_carlo_summary
from .lanes import LaneError, batch_minor

__all__ = [
    # batched loops
    "fused_loop", "fused_scan", "FusedOptions", "monte_carlo_summary", "RolloutSummary", "default_backend", "C_BLOCK",
    "batch_minor", "LaneError",
    # C
    "c_module", "c_header", "jaxpr_to_c", "CFunction", "CodegenError", "build_library", "load_library",
    "compiler_command", "c_type", "c_literal",
    # the build cache
    "CacheError", "enable_compilation_cache", "cached_executable", "source_digest", "caching_on",
]
