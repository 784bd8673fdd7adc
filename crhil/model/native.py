"""Small hand-written C libraries, built once per machine into the compiled-model cache.

The estimator's update kernel (:mod:`crhil.estimation.kernel`), the
planner's swept-backbone test (:mod:`crhil.planning.sweep`), the Morse
index's quick test (:mod:`crhil.model.stability`) and the chart choice
(:mod:`crhil.planning.atlas`) each do a few hundred flops on arrays of a few
dozen doubles, where numpy's per-call dispatch costs more than the
arithmetic; the planner's continuation of an edge
(:mod:`crhil.planning.edge_loop`) runs the loop around the model's Newton
solves and those tests, calling them by address. Each keeps its numpy (or
Python) twin for a machine without a C compiler (or with
``CRHIL_NO_COMPILE``), and a test that the two agree.

A library is keyed by a hash of its source, the compiler and the flags, so a
changed source builds afresh and never loads a stale one. The flags are
strict IEEE (no ``-ffast-math``, no FMA contraction): the results do not
depend on the CPU's instruction set.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import subprocess
import warnings
from collections.abc import Sequence

import numpy as np

from crhil.model.compiled import _compiler as find_compiler  # the model's lookup: CC, cc, gcc, clang
from crhil.model.compiled import cache_dir

STRICT_CFLAGS = ("-O2", "-fPIC", "-ffp-contract=off", "-shared")


def address(array: np.ndarray) -> int:
    """The address of a C-contiguous, writable ``array``'s data, for a C routine to read.

    Through the buffer protocol (about 0.3 us), where ``ndarray.ctypes.data``
    builds a helper object first (1.2-1.6 us): the planner passes a few
    thousand arrays a plan. Any other array takes ``ctypes.data``.
    """
    try:
        return _addressof(_char_from_buffer(array))
    except (TypeError, ValueError, BufferError):
        return int(array.ctypes.data)


_addressof, _char_from_buffer = ctypes.addressof, ctypes.c_char.from_buffer  # looked up once


def optional_build(prefix: str, source: str, what: str) -> ctypes.CDLL | None:
    """``build``'s library, or None where there is no compiler (or ``CRHIL_NO_COMPILE``) and, with a
    warning naming ``what``, where the build fails: ``what`` then runs on its numpy twin."""
    if find_compiler() is None:
        return None
    try:
        return build(prefix, source)
    except (OSError, RuntimeError) as exc:
        warnings.warn(f"building {what} failed ({exc}): it runs on numpy", RuntimeWarning, stacklevel=3)
        return None


def build(prefix: str, source: str, cflags: Sequence[str] = STRICT_CFLAGS) -> ctypes.CDLL:
    """The library ``source`` compiles to, built into the cache on first use.

    Raises ``RuntimeError`` without a compiler or when the build fails, and
    ``OSError`` when the cache cannot be written or the library not loaded.
    Processes and threads that meet here first may both build it: each
    compiles to a private name and renames, so the cache only ever holds a
    whole library, and both load it.
    """
    compiler = find_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found (or CRHIL_NO_COMPILE set)")
    flags = list(cflags)
    key = hashlib.sha256(repr((source, compiler, flags)).encode()).hexdigest()[:20]
    target = cache_dir() / f"{prefix}_{key}.so"
    if not target.exists():
        target.parent.mkdir(parents=True, exist_ok=True)
        private = f"{os.getpid()}.{os.urandom(4).hex()}"
        src = target.with_suffix(f".{private}.c")
        tmp = target.with_suffix(f".{private}.tmp")
        src.write_text(source)
        try:
            proc = subprocess.run([compiler, *flags, "-o", str(tmp), str(src), "-lm"],
                                  capture_output=True, text=True, check=False)
        finally:
            src.unlink(missing_ok=True)
        if proc.returncode != 0 or not tmp.exists():
            tmp.unlink(missing_ok=True)
            raise RuntimeError(proc.stderr.strip()[:500] or "no library produced")
        os.replace(tmp, target)
    return ctypes.CDLL(str(target))


__all__ = ["STRICT_CFLAGS", "address", "build"]
