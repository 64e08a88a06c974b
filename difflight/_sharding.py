"""Sharded batches (:func:`~difflight.fit_batch` on more than one local device): the stacked
problem split over the devices on its leading (batch) axis (``NamedSharding`` on a 1-D
``Mesh``), and the vmapped loop of :mod:`difflight._solve_loop` compiled for that placement:
XLA partitions it over the devices (GSPMD). The scene and its fragments are replicated on
every device. Members are independent, so each gets the result the one-device vmapped solve
gives it, to float tolerance; as there, the batch iterates until its slowest member stops.
On 4 forced CPU devices the compiled steps hold two all-reduces (the batch's stop test) and
no other collective: each device iterates on its own members.

(``jax.shard_map`` around the loop was tried first: the solver state's operator structures
then carry the shard_map's manual mesh, and lineax refuses to compose those of two traces.)
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from ._problem import _fields, _merge, _Problem
from ._solve_loop import (
    _COMPILED,
    _COMPILED_MAX,
    _compile_key,
    _Compiled,
    _Config,
    _solve_start_batch,
    _solve_steps_batch,
)

__all__ = ["Shards"]


class Shards:
    """A 1-D mesh over ``devices`` (axis ``batch``): :meth:`pad` a batch to a multiple of
    the device count, :meth:`put` a stacked problem on the devices, :meth:`compile` the
    solve for it. :func:`~difflight._solve.solve` calls the last two for every stage."""

    def __init__(self, devices: Sequence):
        self.devices = list(devices)
        self.mesh = Mesh(np.asarray(self.devices), ("batch",))
        self.split = NamedSharding(self.mesh, P("batch"))
        self.whole = NamedSharding(self.mesh, P())

    def __len__(self) -> int:
        return len(self.devices)

    def pad(self, members: list) -> list:
        """``members`` and copies of the last one up to a multiple of the device count (the
        caller drops the copies' results)."""
        return members + [members[-1]] * (-len(members) % len(self.devices))

    def put(self, problem: _Problem) -> _Problem:
        """The batched fields split over the devices, every other array on each of them."""
        fields = jax.device_put(_fields(problem), self.split)
        rest = jax.tree.map(lambda x: jax.device_put(x, self.whole) if eqx.is_array(x) else x,
                            _merge(problem, [None] * len(fields)))
        return _merge(rest, fields)

    def compile(self, problem: _Problem, z0, cfg: _Config) -> _Compiled:
        """The solve's two halves for ``problem`` (placed by :meth:`put`), compiled ahead of
        time and kept with the one-device programs (the same LRU, released alike)."""
        key = _compile_key(problem, z0, cfg, ("sharded", tuple(d.id for d in self.devices)))
        if key is not None and key in _COMPILED:
            _COMPILED.move_to_end(key)
            return _COMPILED[key]
        # XLA partitions the vmapped loop by the inputs' shardings; the carry (the loop's
        # state) is kept split on the batch axis between chunks, so each chunk's inputs
        # match what it was compiled for.
        c_start = _solve_start_batch.lower(problem, z0, cfg).compile()
        carry = jax.device_put(c_start(problem, z0, cfg), self.split)
        c_steps = _solve_steps_batch.lower(problem, carry, jnp.asarray(1), cfg).compile()
        split = self.split

        def start(problem, z0, cfg):
            return jax.device_put(c_start(problem, z0, cfg), split)

        def steps(problem, carry, until, cfg):
            return jax.device_put(c_steps(problem, carry, until, cfg), split)

        compiled = _Compiled(start=start, steps=steps)
        if key is not None:
            _COMPILED[key] = compiled
            while len(_COMPILED) > _COMPILED_MAX:
                _COMPILED.popitem(last=False)
        return compiled
