"""Deprecated: the C generator moved to the compiler package, :mod:`fccbf_jax.jaxc` (2026-12-21). This
name is kept for one release; import from ``fccbf_jax.jaxc`` instead."""

import warnings

from ..jaxc import CFunction, CodegenError, build_library, c_header, c_module, jaxpr_to_c, load_library

warnings.warn("fccbf_jax.deploy.codegen moved to fccbf_jax.jaxc (c_module, c_header, jaxpr_to_c, CFunction, "
              "CodegenError); this name goes in the next release", DeprecationWarning, stacklevel=2)

__all__ = ["CFunction", "CodegenError", "build_library", "c_header", "c_module", "jaxpr_to_c", "load_library"]
