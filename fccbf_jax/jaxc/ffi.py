"""The fused C loop called from XLA as an FFI custom call on the CPU, on XLA's own buffers.

:func:`fccbf_jax.jaxc.fused._c_rows` runs a generated C loop (``fccbf_fused_loop`` in a shared
library). Through ``jax.pure_callback`` every call goes through Python, and XLA copies what the loop
returns into buffers of its own: for the gradient's loops, which hand each step's carry from the
forward loop to the backward one, that was about as long as the loops themselves (batch 128,
3000 steps, 2-core VM). Here one small C++ handler (``fccbf_fused_c_loop``), built once per
machine with the FFI headers of the installed ``jaxlib`` and cached, calls the loop on XLA's
buffers directly: attributes name the loop's library (opened once, ``dlopen``) and its sizes;
the carry rows are aliased in and out.

Without a C++ compiler (``$CXX``, ``c++``, ``g++``, ``clang++``) or where the build fails,
:func:`available` is False and the loop keeps ``jax.pure_callback``.
"""

from __future__ import annotations

import ctypes
import os
import shutil

import jax
import numpy as np

TARGET = "fccbf_fused_c_loop"

_HANDLER = r"""
#include <dlfcn.h>
#include <cstdint>
#include <cstring>
#include <mutex>
#include <string>
#include <unordered_map>
#include <vector>
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
typedef int (*fccbf_loop_fn)(int64_t, int64_t, int64_t, int64_t, void **, void **, void **);

static fccbf_loop_fn fccbf_lookup(std::string_view library, std::string *err) {
    static std::mutex lock;
    static std::unordered_map<std::string, fccbf_loop_fn> loops;
    std::lock_guard<std::mutex> guard(lock);
    std::string path(library);
    auto it = loops.find(path);
    if (it != loops.end()) return it->second;
    void *handle = dlopen(path.c_str(), RTLD_NOW | RTLD_LOCAL);
    if (!handle) { *err = std::string("fused C loop: cannot open ") + path + ": " + dlerror(); return nullptr; }
    void *fn = dlsym(handle, "fccbf_fused_loop");
    if (!fn) { *err = std::string("fused C loop: no fccbf_fused_loop in ") + path; return nullptr; }
    loops[path] = (fccbf_loop_fn)fn;
    return (fccbf_loop_fn)fn;
}

static ffi::Error fccbf_fused_c_loop_impl(ffi::RemainingArgs args, ffi::RemainingRets rets,
                                          std::string_view library, int64_t n_carry, int64_t n_blocks,
                                          int64_t length, int64_t padded, int64_t reverse) {
    std::string err;
    fccbf_loop_fn fn = fccbf_lookup(library, &err);
    if (!fn) return ffi::Error::Internal(err);
    const int64_t nx = (int64_t)args.size() - n_carry, ny = (int64_t)rets.size() - n_carry;
    if (nx < 0 || ny < 0) return ffi::Error::InvalidArgument("fused C loop: fewer arrays than carry rows");
    std::vector<void *> carry(n_carry + 1), xs(nx + 1), ys(ny + 1);
    for (int64_t i = 0; i < n_carry; i++) {
        auto a = args.get<ffi::AnyBuffer>(i);
        auto r = rets.get<ffi::AnyBuffer>(i);
        if (a.has_error()) return a.error();
        if (r.has_error()) return r.error();
        if (a->untyped_data() != (*r)->untyped_data())    // not aliased: start from a copy of the input
            std::memcpy((*r)->untyped_data(), a->untyped_data(), (*r)->size_bytes());
        carry[i] = (*r)->untyped_data();
    }
    for (int64_t j = 0; j < nx; j++) {
        auto a = args.get<ffi::AnyBuffer>(n_carry + j);
        if (a.has_error()) return a.error();
        xs[j] = a->untyped_data();
    }
    for (int64_t j = 0; j < ny; j++) {
        auto r = rets.get<ffi::AnyBuffer>(n_carry + j);
        if (r.has_error()) return r.error();
        ys[j] = (*r)->untyped_data();
    }
    int rc = fn(n_blocks, length, padded, reverse, carry.data(), xs.data(), ys.data());
    if (rc != 0) return ffi::Error::Internal("fused C loop returned " + std::to_string(rc));
    return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(fccbf_fused_c_loop, fccbf_fused_c_loop_impl,
                              ffi::Ffi::Bind().RemainingArgs().RemainingRets()
                                  .Attr<std::string_view>("library").Attr<int64_t>("n_carry")
                                  .Attr<int64_t>("n_blocks").Attr<int64_t>("length")
                                  .Attr<int64_t>("padded").Attr<int64_t>("reverse"));
"""

_STATE: dict = {}     # "lib": the handler's library once registered, "error": why not


def _cxx() -> str | None:
    for cand in (os.environ.get("CXX"), "c++", "g++", "clang++"):
        if cand and shutil.which(cand):
            return shutil.which(cand)
    return None


def available() -> bool:
    """Whether the handler is built and registered here (builds it on the first call; False where there is
    no C++ compiler or the build fails, with the reason in :func:`why_not`)."""
    if "lib" in _STATE:
        return True
    if "error" in _STATE:
        return False
    from .codegen import CodegenError
    from .cache import CacheError, cached_build

    cxx = _cxx()
    if cxx is None:
        _STATE["error"] = "no C++ compiler (set CXX)"
        return False
    cmd = [cxx, "-O2", "-std=c++17", "-fPIC", "-shared", f"-I{jax.ffi.include_dir()}"]
    try:
        path = cached_build(_HANDLER, lambda src, out: [*cmd, "-o", str(out), str(src), "-ldl"],
                            key=" ".join(cmd[1:]) + " jaxlib " + jax.__version__, compiler=cxx, folder="ffi",
                            prefix="ffi_handler", suffix=".cc", what="the C FFI handler", error=CodegenError)
        lib = ctypes.cdll.LoadLibrary(str(path))
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(getattr(lib, TARGET)), platform="cpu")
    except (CodegenError, CacheError, OSError, AttributeError) as exc:
        _STATE["error"] = f"{type(exc).__name__}: {exc}"[:2000]
        return False
    _STATE["lib"] = lib
    return True


def why_not() -> str | None:
    """Why :func:`available` is False (None if it is True or was not asked)."""
    return _STATE.get("error")


def loop_call(library, carry_rows, x_packed, out_types, *, n_blocks: int, length: int, padded: int,
              reverse: bool):
    """The loop in ``library`` (a path) on ``carry_rows`` (updated, aliased in and out) and ``x_packed``;
    returns the carry rows and the outputs (``out_types``: their shapes and dtypes)."""
    shapes = [jax.ShapeDtypeStruct(r.shape, r.dtype) for r in carry_rows] + list(out_types)
    call = jax.ffi.ffi_call(TARGET, shapes, input_output_aliases={i: i for i in range(len(carry_rows))},
                            vmap_method="sequential")
    return call(*carry_rows, *x_packed, library=str(library), n_carry=np.int64(len(carry_rows)),
                n_blocks=np.int64(n_blocks), length=np.int64(length), padded=np.int64(padded),
                reverse=np.int64(1 if reverse else 0))
