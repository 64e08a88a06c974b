"""Host values onto the device without compiling a program for each (see
:func:`device_array`): setting up a fit builds its arrays this way."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["device_array"]


def device_array(x, dtype=None):
    """``x`` (a host value or array) on the default device as ``dtype``, without compiling.

    In jax 0.10 ``jnp.asarray`` of a host array, ``jnp.ones_like`` and a dtype conversion each
    compile a small program for every new shape and dtype: in a fresh process each costs
    10-50 ms of lowering and a persistent-cache lookup, and setting up one fit made about 40
    of them. ``jax.device_put`` of a numpy array of the right dtype compiles nothing.
    Inside a trace (``x`` a tracer) it is ``jnp.asarray``: part of the traced program."""
    if isinstance(x, jax.core.Tracer):
        return jnp.asarray(x, dtype)
    if isinstance(x, jax.Array) and (dtype is None or x.dtype == np.dtype(dtype)):
        return x
    return jax.device_put(np.asarray(x, dtype))
