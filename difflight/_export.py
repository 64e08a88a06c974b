"""The compiled solve's traced programs kept on disk (``jax.export``), so that a fresh process
skips tracing them.

JAX's persistent cache (:func:`difflight.enable_persistent_cache`) keeps compiled programs,
but a new process still traces and lowers the solve's two halves before it can look them up:
about 0.45 s of a first fit, plus importing optimistix and lineax to trace with. Here each
half is exported once, as a function of flat arrays only (the problem's arrays, the loop
state's arrays), and written next to JAX's cache; a later process of the same problem
structure reads it back and compiles that (a persistent-cache hit) without tracing.

A saved program is used only for exactly the same structure: its file holds the whole key,
which has the problem's full tree structure with every static value written out, every
array's shape and dtype, the settings, the versions of difflight (and a hash of its source),
JAX, equinox, optimistix and lineax, the backend and the float width. A structure whose
written form could hide a difference (numpy's shortened ``...`` or an object shown by
address) is never saved. Unbatched solves only; :func:`difflight.clear_caches` does not
touch the files (delete the folder to drop them).

:func:`exportable` does the same for the other programs a fresh fit traces (the first look
at the guess, the rasterizer and its planning, the diagnostics' Jacobian): about 0.2 s of
tracing and lowering each.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import os
import struct
import tempfile

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ._arrays import device_array

__all__ = ["ExportedSolve", "exportable", "load_or_export", "set_folder"]

_FOLDER: list[str | None] = [None]
_MAGIC = b"difflight-exported-solve-2\n"
_PROGRAM_MAGIC = b"difflight-exported-program-1\n"
_PROGRAMS: dict[str, object] = {}  # this process's compiled programs, by full key


def set_folder(path: str | None) -> None:
    """Where exported solves are kept (None: nowhere, the default without a persistent
    cache)."""
    _FOLDER[0] = path


@functools.cache
def _versions() -> str:
    here = os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha256()
    for name in sorted(os.listdir(here)):
        if name.endswith(".py"):
            with open(os.path.join(here, name), "rb") as f:
                digest.update(name.encode() + b"\0" + f.read())
    parts = [digest.hexdigest()]
    for dist in ("jax", "jaxlib", "equinox", "optimistix", "lineax"):
        try:
            parts.append(f"{dist}={importlib.metadata.version(dist)}")
        except importlib.metadata.PackageNotFoundError:
            parts.append(f"{dist}=?")
    return " ".join(parts)


def _key(problem, z0, cfg, until) -> str | None:
    """The full written key of a solve, or None where its written form is not faithful."""
    leaves, treedef = jax.tree.flatten((problem, z0, cfg, until))
    spec = [f"{x.dtype}{list(x.shape)}" if eqx.is_array(x) else repr(x) for x in leaves]
    key = "\n".join([_versions(), jax.default_backend(), str(jnp.result_type(float)),
                     repr(treedef), " ".join(spec)])
    if "..." in key or " at 0x" in key:
        return None
    return key


def _arrays(problem) -> tuple:
    return tuple(jax.tree.leaves(eqx.filter(problem, eqx.is_array)))


def _spec(tree):
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype), tree)


@dataclasses.dataclass
class ExportedSolve:
    """A solve's two halves compiled from their exported programs: called as the traced
    ones are (``start(problem, z0, cfg)``, ``steps(problem, carry, until, cfg)``), with the
    loop state's arrays as flat tuples in the carry (``carry[0]`` the step, ``[1]`` the
    point, ``[3]`` done, ``[4]`` the loss history, as before)."""

    start_c: object
    steps_c: object
    step_s: float | None = None

    def start(self, problem, z0, cfg):
        return self.start_c(_arrays(problem), z0)

    def steps(self, problem, carry, until, cfg):
        return self.steps_c(_arrays(problem), carry, until)


def _flat_programs(problem, z0, cfg, start_impl, steps_impl):
    """The two halves as functions of flat arrays (traced here, once)."""
    dyn, static = eqx.partition(problem, eqx.is_array)
    pdef = jax.tree.structure(dyn)
    shape = eqx.filter_eval_shape(start_impl, problem, z0, cfg)

    def split(tree):
        is_spec = lambda x: isinstance(x, jax.ShapeDtypeStruct)  # noqa: E731
        d, s = eqx.partition(tree, is_spec)
        return jax.tree.structure(d), s

    (sdef, s_static), (edef, e_static) = split(shape[2]), split(shape[5])

    def rebuild(leaves):
        return eqx.combine(jax.tree.unflatten(pdef, leaves), static)

    def to_flat(c):
        i, z, state, done, hist, extra = c
        return (i, z, tuple(jax.tree.leaves(eqx.filter(state, eqx.is_array))), done, hist,
                tuple(jax.tree.leaves(eqx.filter(extra, eqx.is_array))))

    def from_flat(c):
        i, z, state, done, hist, extra = c
        return (i, z, eqx.combine(jax.tree.unflatten(sdef, state), s_static), done, hist,
                eqx.combine(jax.tree.unflatten(edef, extra), e_static))

    def start(arrays, z):
        return to_flat(start_impl(rebuild(arrays), z, cfg))

    def steps(arrays, carry, until):
        return to_flat(steps_impl(rebuild(arrays), from_flat(carry), until, cfg))

    return start, steps


def _write(path: str, magic: bytes, key: str, blobs: tuple[bytes, ...]) -> None:
    """``magic``, the key and the programs' bytes into ``path``, whole or not at all."""
    folder = os.path.dirname(path)
    os.makedirs(folder, exist_ok=True)
    k = key.encode()
    sizes = struct.pack(f"<{1 + len(blobs)}Q", len(k), *(len(b) for b in blobs))
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(magic + sizes + k + b"".join(blobs))
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _read(path: str, magic: bytes, key: str, count: int) -> tuple[bytes, ...] | None:
    """The ``count`` programs saved under exactly ``key``, or None (no file, another key
    behind the same hash, or a damaged file: the caller traces)."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    head = len(magic) + 8 * (1 + count)
    if not data.startswith(magic) or len(data) < head:
        return None
    nk, *sizes = struct.unpack(f"<{1 + count}Q", data[len(magic):head])
    if len(data) != head + nk + sum(sizes) or data[head:head + nk] != key.encode():
        return None
    out, at = [], head + nk
    for n in sizes:
        out.append(data[at:at + n])
        at += n
    return tuple(out)


def load_or_export(problem, z0, cfg, until, start_impl, steps_impl) -> ExportedSolve | None:
    """The solve of this structure from its saved programs, or exported and saved now; None
    where nothing is kept (no folder, an unfaithful key, or an export that failed: the
    caller traces as usual)."""
    folder = _FOLDER[0]
    if folder is None:
        return None
    key = _key(problem, z0, cfg, until)
    if key is None:
        return None
    path = os.path.join(folder, hashlib.sha256(key.encode()).hexdigest() + ".bin")
    arrays = _arrays(problem)
    saved = _read(path, _MAGIC, key, 2)
    try:
        if saved is not None:
            exp_start, exp_steps = (jax.export.deserialize(bytearray(b)) for b in saved)
        else:
            start, steps = _flat_programs(problem, z0, cfg, start_impl, steps_impl)
            exp_start = jax.export.export(jax.jit(start))(_spec(arrays), _spec(z0))
            carry = jax.tree.unflatten(exp_start.out_tree, exp_start.out_avals)
            exp_steps = jax.export.export(jax.jit(steps))(_spec(arrays), _spec(carry),
                                                          _spec(until))
    except Exception:  # noqa: BLE001 - a program JAX cannot export is traced as usual
        return None
    carry = _spec(jax.tree.unflatten(exp_start.out_tree, exp_start.out_avals))
    c_start = jax.jit(exp_start.call).lower(_spec(arrays), _spec(z0)).compile()
    c_steps = jax.jit(exp_steps.call).lower(_spec(arrays), carry, _spec(until)).compile()
    if saved is None:
        try:
            _write(path, _MAGIC, key, (bytes(exp_start.serialize()),
                                       bytes(exp_steps.serialize())))
        except (OSError, ImportError):
            pass  # a read-only cache, or no flatbuffers: this process still has the programs
    return ExportedSolve(start_c=c_start, steps_c=c_steps)


def exportable(fn):
    """``eqx.filter_jit(fn)`` whose traced program is kept next to the exported solves, so
    a fresh process compiles it (a persistent-cache hit) without tracing it. ``fn``'s
    arguments are pytrees: their array leaves are the program's inputs, every other leaf is
    baked in (and written into the key); its outputs are arrays in tuples and lists. Used
    eagerly (not under a trace) on arrays of the default device, with a folder set
    (:func:`set_folder`) and a faithful key; otherwise (a sharded batch's arrays, say), or
    where JAX cannot export it, it is the plain jitted function."""
    jitted = eqx.filter_jit(fn)
    name = f"{fn.__module__}.{fn.__qualname__}"

    @functools.wraps(fn)
    def call(*args):
        if _FOLDER[0] is None:
            return jitted(*args)
        leaves, treedef = jax.tree.flatten(args)
        if any(isinstance(x, jax.core.Tracer) for x in leaves):
            return jitted(*args)
        slots = [i for i, x in enumerate(leaves) if eqx.is_array(x)]
        inputs = [device_array(leaves[i]) if isinstance(leaves[i], np.ndarray) else leaves[i]
                  for i in slots]
        if not all(_on_default_device(x) for x in inputs):
            return jitted(*args)  # sharded or elsewhere: the program is the default device's
        spec = [f"{x.dtype}{list(x.shape)}" for x in inputs]
        static = [repr(x) for x in leaves if not eqx.is_array(x)]
        key = "\n".join([_PROGRAM_MAGIC.decode().strip(), name, _versions(),
                         jax.default_backend(), str(jnp.result_type(float)), repr(treedef),
                         " ".join(static), " ".join(spec)])
        if "..." in key or " at 0x" in key:
            return jitted(*args)
        program = _PROGRAMS.get(key)
        if program is None:
            program = _load_or_export_program(key, fn, leaves, treedef, slots, inputs)
            if program is None:
                return jitted(*args)
            _PROGRAMS[key] = program
        return program(*inputs)

    return call


def _on_default_device(x) -> bool:
    """Whether the array ``x`` lives whole on the default device (what an exported program
    is compiled for); a sharded batch's arrays do not."""
    sharding = getattr(x, "sharding", None)
    return (isinstance(sharding, jax.sharding.SingleDeviceSharding)
            and sharding.device_set == {jax.devices()[0]})


def _load_or_export_program(key, fn, leaves, treedef, slots, inputs):
    """The compiled program of ``key``, from its file or exported (and written) now; None
    where JAX cannot export it."""
    path = os.path.join(_FOLDER[0], "p-" + hashlib.sha256(key.encode()).hexdigest() + ".bin")
    specs = [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in inputs]
    saved = _read(path, _PROGRAM_MAGIC, key, 1)
    try:
        if saved is not None:
            exported = jax.export.deserialize(bytearray(saved[0]))
        else:
            def flat(*arrays):
                full = list(leaves)
                for i, a in zip(slots, arrays):
                    full[i] = a
                return fn(*jax.tree.unflatten(treedef, full))

            exported = jax.export.export(jax.jit(flat))(*specs)
    except Exception:  # noqa: BLE001 - a program JAX cannot export is traced as usual
        return None
    program = jax.jit(exported.call).lower(*specs).compile()
    if saved is None:
        try:
            _write(path, _PROGRAM_MAGIC, key, (bytes(exported.serialize()),))
        except (OSError, ImportError):
            pass  # a read-only cache, or no flatbuffers: this process still has it
    return program
