"""The simulator's one way to compile a hot loop (numba, cached on disk)."""

from __future__ import annotations

from typing import Any

__all__ = ("jit",)


def jit(fn: Any) -> Any:
    """Compile ``fn`` with numba (cached on disk) when numba is there; else run it as Python
    (the same numbers, about a thousand times slower)."""
    try:
        from numba import njit
    except ImportError:  # pragma: no cover - numba is a dependency
        return fn
    return njit(cache=True, nogil=True)(fn)
