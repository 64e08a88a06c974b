"""The process's caches of compiled programs and derived data, in one place.

difflight keeps compiled solves (:mod:`difflight._solve`, an LRU keyed by problem
structure), each recent scene's fragments and VertexMap (:mod:`difflight._targets`), and
JAX keeps every program it compiled. XLA's CPU backend maps memory for each compiled
program, and the kernel allows a process about 65,530 maps (``vm.max_map_count``): a long
run over many *different* problem structures would reach it and crash inside LLVM.
:func:`release_if_crowded`, called at the start of every fit, frees all of them when the
process nears that limit. Programs of one structure are shared whatever the scene files are
called (see ``Scene.content``), so ordinary batches never get there.
"""

from __future__ import annotations

__all__ = ["clear_caches", "memory_maps", "release_if_crowded"]

# Free everything above this many memory maps (the kernel's default limit is 65,530).
MAPS_HIGH_WATER = 40_000


def clear_caches() -> None:
    """Free every compiled program and cached fragment set of this process (JAX's too)."""
    import jax

    from . import _rasterizer, _solve, _targets

    _solve._COMPILED.clear()
    _targets._FRAGMENTS.clear()
    _rasterizer._FITS_IN_MEMORY.clear()
    jax.clear_caches()


def memory_maps() -> int | None:
    """This process's number of memory maps (Linux), or None where it cannot be read."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def release_if_crowded(limit: int | None = None) -> bool:
    """Clear the caches when the process holds more than ``limit`` (default
    ``MAPS_HIGH_WATER``) memory maps; True if it did."""
    n = memory_maps()
    if n is None or n <= (MAPS_HIGH_WATER if limit is None else limit):
        return False
    clear_caches()
    return True
