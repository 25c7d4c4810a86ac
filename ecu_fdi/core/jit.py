"""Compiled kernels of the core, where numba is there; the same Python where it is not.

The core's per-tick work on small arrays (20 channels, 7 residuals) costs more in numpy's
per-call overhead than in arithmetic. The hot loops are therefore written as plain loops
over arrays and compiled by numba (``@kernel``). Where numba is not installed (it is an
optional dependency of the ECU: the ``jit`` extra), or ``ECU_FDI_NO_JIT=1`` is set, the same
functions run as Python: slower, and identical, since the kernels use only IEEE operations
in a fixed order (numba's default, no ``fastmath``: no reassociation, no contraction into
fused multiply-adds). ``tests/test_jit.py`` compares each kernel with its Python on seeded
inputs, and replays the golden damper-fault trace without the compiler.

Compiled code is cached beside the source (``cache=True``, ``__pycache__``); the first
process after an install compiles, which ``tools/bench_replay.py`` measures and prints.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import TypeVar

F = TypeVar("F", bound=Callable)

#: "numba" when the kernels are compiled, else why not
BACKEND: str

if os.environ.get("ECU_FDI_NO_JIT", "") not in ("", "0"):
    BACKEND = "python (ECU_FDI_NO_JIT is set)"
    _njit = None
else:
    try:
        from numba import njit as _njit
    except ImportError:  # the ECU runs without the compiler, slower but the same
        BACKEND = "python (numba is not installed: pip install 'suspension-fdi[jit]')"
        _njit = None
    else:
        BACKEND = "numba"


def kernel(fn: F) -> F:
    """Compile ``fn`` with numba (cached, no fastmath) where it is available, else return it as it is."""
    if _njit is None:
        return fn
    return _njit(cache=True, nogil=True)(fn)  # type: ignore[return-value]
