"""The process's caches of compiled programs and derived data, in one place.

difflight keeps compiled solves (:mod:`difflight._solve_loop`, an LRU keyed by problem
structure), each recent scene's fragments and VertexMap (:mod:`difflight._targets`), the
memory checks already made (:mod:`difflight._raster_plan`), and JAX keeps every program it
compiled. :func:`clear_caches` frees them all; :func:`enable_persistent_cache` makes JAX
keep compiled programs on disk, so that a fresh process starts fast.

XLA's CPU backend maps memory for each compiled program, and the kernel allows a process
about 65,530 maps (``vm.max_map_count``): a long run over many *different* problem
structures would reach it and crash inside LLVM. :func:`release_if_crowded`, called at the
start of every fit, frees all of them when the process nears that limit. Programs of one
structure are shared whatever the scene files are called (see ``Scene.content``), so
ordinary batches never get there.
"""

from __future__ import annotations

import os

__all__ = ["cache_sizes", "clear_caches", "enable_persistent_cache", "memory_maps", "resident_mb",
           "release_if_crowded"]

# Free everything above this many memory maps (the kernel's default limit is 65,530).
MAPS_HIGH_WATER = 40_000


def _registry() -> dict:
    """The caches difflight itself keeps, by what they hold (each a dict with ``clear``)."""
    from . import _export, _raster_plan, _solve_loop, _targets

    return {"compiled solves": _solve_loop._COMPILED,
            "exported programs": _export._PROGRAMS,
            "scene fragments": _targets._FRAGMENTS,
            "memory checks": _raster_plan._FITS_IN_MEMORY}


def cache_sizes() -> dict[str, int]:
    """How many entries each of difflight's caches holds now."""
    return {name: len(cache) for name, cache in _registry().items()}


def clear_caches() -> None:
    """Free every compiled program and cached fragment set of this process (JAX's too)."""
    import jax

    for cache in _registry().values():
        cache.clear()
    jax.clear_caches()


def default_cache_dir() -> str:
    """``$DIFFLIGHT_CACHE_DIR``, else ``~/.cache/difflight/jax``."""
    return os.environ.get("DIFFLIGHT_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "difflight", "jax"))


def enable_persistent_cache(path: str | None = None) -> bool:
    """Keep every compiled program in JAX's persistent compilation cache at ``path``
    (default :func:`default_cache_dir`), so that the first fit of a new process is fast.
    Returns False (and changes nothing) where the folder cannot be made, e.g. a read-only
    home: fitting works, only slower to start."""
    import jax

    path = default_cache_dir() if path is None else path
    try:
        os.makedirs(path, exist_ok=True)
    except OSError:
        return False
    from ._export import set_folder

    jax.config.update("jax_compilation_cache_dir", path)
    set_folder(os.path.join(path, "difflight-exported"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return True


def memory_maps() -> int | None:
    """This process's number of memory maps (Linux), or None where it cannot be read."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return None


def resident_mb() -> float | None:
    """This process's resident memory in MB (Linux), or None where it cannot be read."""
    try:
        with open("/proc/self/status") as f:
            line = next(x for x in f if x.startswith("VmRSS:"))
        return int(line.split()[1]) / 1024
    except (OSError, StopIteration, ValueError, IndexError):
        return None


def release_if_crowded(limit: int | None = None) -> bool:
    """Clear the caches when the process holds more than ``limit`` (default
    ``MAPS_HIGH_WATER``) memory maps; True if it did."""
    n = memory_maps()
    if n is None or n <= (MAPS_HIGH_WATER if limit is None else limit):
        return False
    clear_caches()
    return True
