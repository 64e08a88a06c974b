"""Solve (the pipeline's second stage, see :mod:`difflight._fit`): run the compiled loop
(:mod:`difflight._solve_loop`) from each start, keep the best, then the censored stage.

The compiled loop has no host callbacks: it runs in chunks of iterations, and between chunks
the :class:`~difflight.Monitor` gets the progress and may stop the solve at its current
(accepted, so best so far) point. Multistart and the censored second stage live here only;
a vectorized batch (:func:`~difflight.fit_batch`) runs the same code with a leading batch
axis.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ._arrays import device_array
from ._monitor import DeviceError, Monitor, device_failure, device_message
from ._options import FitOptions
from ._problem import _Problem, holding, restarted, stack, unstack, with_censoring
from ._solve_loop import _Compiled, _Config, compile_solve, config

__all__ = ["Solution", "SolveStatus", "solve"]

_CHUNK_SECONDS = 0.1  # target wall time of one chunk: the Ctrl-C latency
_FIRST_CHUNK = 4  # iterations in the first chunk when nothing is known of their cost
# Restarts (fresh solver state, preconditioned again) of a fit whose last plain stage ended
# on StopRule's "stuck" (a run of rejected steps): a trust region shrunk below what the
# float32 loss can resolve is not a stationary point. E3's one silent dogleg end (start
# 60/122, offset 0.1) stalled at phi 57.1 against 50; a dogleg solve started there again
# reached the truth. A restart at a real optimum ends after one evaluation (stationary).
UNSTICK = 2


class SolveStatus(enum.Enum):
    """How the solve itself ended (the diagnostics may still find the fit undetermined or
    poor); the values are :class:`~difflight.FitStatus` values."""

    CONVERGED = "converged"
    MAX_STEPS = "max_steps"
    NONFINITE = "nonfinite"
    DIVERGED = "diverged"
    INTERRUPTED = "interrupted"


@dataclasses.dataclass
class Solution:
    """The solve's outcome for each member of the batch (one member for :func:`fit`):
    ``problems[i]`` the problem it ended on (the censored one after stage 2), ``u[i]`` its
    unconstrained parameters, ``history[i]`` the loss per iteration (stages joined),
    ``steps[i]`` the iterations, ``status[i]``; ``compile_s`` and ``solve_s`` the times."""

    problems: list[_Problem]
    u: list[jax.Array]
    steps: list[int]
    history: list[list[float]]
    status: list[SolveStatus]
    compile_s: float
    solve_s: float


def _run(compiled: _Compiled, problem, z0, cfg: _Config, monitor: Monitor, batched: bool):
    """One compiled solve, run in chunks of iterations so that the monitor's progress and
    stop requests (between chunks) need no host callback inside the compiled loop. Each call
    costs a few milliseconds of its own (the loop state, Jacobian included, goes in and out),
    so chunks are sized to take about _CHUNK_SECONDS: from the previous solve's seconds per
    iteration, else _FIRST_CHUNK iterations, doubling while a chunk takes less.

    A runtime error inside it from a numerically extreme step (Equinox's checks) ends the
    solve as non-finite instead of crashing; the device failing raises
    :class:`~difflight.DeviceError`. Returns (z, steps, done, history) with a leading
    batch axis (of 1 when not ``batched``) and whether the monitor stopped it."""
    lead = (lambda x: np.array(x)) if batched else (lambda x: np.array(x)[None])
    stopped = False
    try:
        carry = compiled.start(problem, z0, cfg)
        hist = lead(carry[4])
        monitor.progress(0, _best(hist[:, 0]))
        chunk, shown = _FIRST_CHUNK, 0
        if compiled.step_s:
            chunk = max(1, int(_CHUNK_SECONDS / compiled.step_s))
        t_loop = time.perf_counter()
        while True:
            step = int(np.max(np.asarray(carry[0])))
            if bool(np.all(np.asarray(carry[3]))) or step >= cfg.max_steps:
                break
            if monitor.should_stop():
                stopped = True
                break
            t0 = time.perf_counter()
            carry = jax.block_until_ready(compiled.steps(problem, carry, device_array(
                step + chunk, jnp.result_type(int)), cfg))
            dt = time.perf_counter() - t0
            now = int(np.max(np.asarray(carry[0])))
            hist = lead(carry[4])
            for k in range(shown + 1, now + 1):
                monitor.progress(k, _best(hist[:, k]))
            shown = now
            chunk = chunk * 2 if dt < _CHUNK_SECONDS else max(chunk // 2, 1)
        steps, z, _, done, history, extra = carry
        n = int(np.max(np.asarray(steps)))
        if n > 0:
            compiled.step_s = (time.perf_counter() - t_loop) / n
        # ended on the stop rule's "stuck" (Adam keeps no such state)
        stuck = (lead(extra[2]) >= cfg.stop.reject_window
                 if len(extra) == 3 and cfg.counts_steps
                 else np.zeros(np.shape(lead(steps)), bool))
        return (lead(z), lead(steps), lead(done) | stopped, lead(history), stuck), stopped
    except (RuntimeError, ValueError) as e:  # JaxRuntimeError, EquinoxRuntimeError
        if device_failure(e):  # the device, not the step: no answer, so no status either
            raise DeviceError(device_message(e)) from None
        monitor.note(f"solve stopped: {str(e).strip().splitlines()[0][:200]}")
        b = np.shape(z0)[0] if batched else 1
        z = np.full((b, np.shape(z0)[-1]), np.nan)
        hist = np.full((b, cfg.max_steps + 1), np.nan)
        return (z, np.zeros(b, int), np.ones(b, bool), hist, np.zeros(b, bool)), \
            monitor.should_stop()


def _best(losses: np.ndarray) -> float:
    """The lowest finite loss of a batch's members at one step (NaN if none is finite)."""
    ok = losses[np.isfinite(losses)]
    return float(ok.min()) if ok.size else math.nan


def _diverge_rtol(dtype) -> float:
    """How far above its first loss a stage's final loss may end before it counts as
    diverged: 1e-6, or 1,000 rounding units of ``dtype`` where that is more (1.2e-4 in
    float32). The loss is a sum over ~10^5 pixels, and a GPU's reductions need not add them
    in one order: on an H100 the same fit's censored-stage loss, which cannot move, varied by
    3.4e-6 of itself between runs, and 1 of 12 fresh-process fits of the demo ended
    ``diverged`` under 1e-6 (session 21)."""
    return max(1e-6, 1000 * float(np.finfo(dtype).eps))


def _status_of(final: float, u, done: bool, first_loss: float) -> SolveStatus:
    u = np.asarray(u)
    if not (math.isfinite(final) and bool(np.all(np.isfinite(u)))):
        return SolveStatus.NONFINITE
    if final > first_loss * (1 + _diverge_rtol(u.dtype)):
        return SolveStatus.DIVERGED
    if not done:
        return SolveStatus.MAX_STEPS
    return SolveStatus.CONVERGED


def _starts(z0, scale, options: FitOptions) -> list:
    """The first guess (z = 0) and ``multistart - 1`` perturbed starts (normal, 0.5 in
    unit-column coordinates)."""
    rng = np.random.default_rng(options.seed)
    return [device_array(np.zeros(z0.shape, z0.dtype))] + [
        device_array(rng.normal(0.0, 0.5, z0.shape), z0.dtype) * scale
        for _ in range(options.multistart - 1)]


def _restart_all(problem: _Problem, z, batched: bool) -> _Problem:
    """Every member started again at its point ``z[i]``, all coordinates free."""
    members = [unstack(problem, i) for i in range(z.shape[0])] if batched else [problem]
    fresh = [restarted(m, m.to_u(jnp.asarray(z[i], m.u0.dtype))) for i, m in enumerate(members)]
    return stack(fresh) if batched else fresh[0]


def solve(problem: _Problem, options: FitOptions, monitor: Monitor, *, censored: bool,
          batched: bool = False, shards=None, hold_shape: bool = True) -> Solution:
    """Solve ``problem`` (a stacked batch when ``batched``) in up to three stages:

    1. with the attenuation's shape held (only its level, the brightness, moves with the
       other parameters): every start, the best kept. Far from the answer the shape
       compensates for a wrong cone or position and its shares run into a bound of the
       simplex, where their sigmoids saturate and the solve stopped at false stationary
       points (E3: 1 of 140 starts reached the truth with the shape free from the start);
    2. every parameter free, restarted (and preconditioned again) at stage 1's point: one
       compiled program serves both (the held coordinates are data, not structure);
    3. when ``censored`` (some channel sits at the black level), the censored stage: the
       noise level from stage 2 and those channels as censored observations (without them,
       noise clipped at 0 biases the cone edges outward).

    Stage 1 is a warm start: it ends once the Gauss-Newton step left would lower the loss
    by under 1% (``StopRule.warm_rtol``; converging it to the noise, as the last stage does,
    spent 3-5 more iterations of under 0.3% each on the Cycles renders). ``hold_shape``
    False skips it (a solve from a point already near the answer).

    A fit (not a batch) whose last plain stage ends on a run of rejected steps is solved
    again from there, at most :data:`UNSTICK` times.

    The loss histories are joined; a stage that starts at its optimum ends after one
    evaluation (:class:`~difflight._solve_loop.StopRule`). ``shards`` (a batch only, a
    :class:`~difflight._sharding.Shards`) puts each stage's stacked problem on its devices
    and compiles the loop for them (:func:`~difflight.fit_batch` on several devices)."""
    if batched and options.multistart > 1:
        raise ValueError("multistart is not available in a vectorized batch; use "
                         "FitOptions(vectorize=False)")
    held = problem.layout.shape_coordinates() if hold_shape else []
    cfg = config(problem.u0, options)
    place = shards.put if shards else (lambda p: p)
    compile_ = shards.compile if shards else (lambda p, z, c: compile_solve(p, z, c, batched))
    first = place(holding(problem, held) if held else problem)
    z0 = device_array(np.zeros(first.u0.shape, first.u0.dtype))
    t0 = time.perf_counter()
    compiled = compile_(first, z0, cfg)
    t_compile = time.perf_counter() - t0
    t0 = time.perf_counter()
    best, stopped = None, False
    starts = [z0] if batched else _starts(problem.u0, problem.scale, options)
    for k, zs in enumerate(starts):
        if len(starts) > 1:
            monitor.stage(f"start {k + 1}/{len(starts)}")
        elif held:
            monitor.stage("attenuation shape held")
        run, stopped = _run(compiled, first, zs, cfg, monitor, batched)
        final = float(run[3][0, run[1][0]])
        if best is None or (math.isfinite(final) and final < best[1]) or not math.isfinite(
                best[1]):
            best = (run, final)
        if stopped:
            break
    z, steps, done, hist, stuck = best[0]
    n = z.shape[0]
    histories = [hist[i, : steps[i] + 1] for i in range(n)]
    current = first
    restarts = 0
    while not stopped and np.all(np.isfinite(z)):
        if held and current is first:
            monitor.stage("every parameter free")
        elif not batched and stuck[0] and restarts < UNSTICK:  # see UNSTICK
            monitor.stage("solved again from where the steps stalled")
            restarts += 1
        else:
            break
        current = place(_restart_all(current, z, batched))
        (z2, steps2, done2, hist2, stuck), stopped = _run(compiled, current, z0, cfg,
                                                          monitor, batched)
        for i in range(n):
            histories[i] = np.concatenate([histories[i], hist2[i, 1: steps2[i] + 1]])
        z, steps, done = z2, steps + steps2, done2
    members = [unstack(current, i) for i in range(n)] if batched else [current]
    stage_start: list = [None] * n
    finals = np.array([h[-1] for h in histories])
    if not stopped and censored and np.all(np.isfinite(finals)):
        monitor.stage("censored stage (channels at the black level)")
        censored_members = [with_censoring(m, m.to_u(jnp.asarray(z[i], m.u0.dtype)))
                            for i, m in enumerate(members)]
        problem2 = place(stack(censored_members)) if batched else censored_members[0]
        t1 = time.perf_counter()
        compiled2 = compile_(problem2, z0, cfg)
        t_compile += time.perf_counter() - t1
        (z2, steps2, done2, hist2, _), stopped = _run(compiled2, problem2, z0, cfg, monitor,
                                                      batched)
        for i in range(n):
            h2 = hist2[i, : steps2[i] + 1]
            if stopped and not np.isfinite(h2[-1]):
                continue  # stopped in stage 3 before a finite point: keep stage 2's
            members[i] = censored_members[i]
            histories[i] = np.concatenate([histories[i], h2[1:]])
            stage_start[i] = float(h2[0])  # stage 3 minimises its own objective
            z[i], steps[i], done[i] = z2[i], steps[i] + steps2[i], done2[i]
    t_solve = time.perf_counter() - t0
    us, statuses = [], []
    for i, m in enumerate(members):
        u = m.to_u(jnp.asarray(z[i], m.u0.dtype))
        history = [float(x) for x in histories[i]]
        first_loss = history[0] if stage_start[i] is None else stage_start[i]
        us.append(u)
        statuses.append(SolveStatus.INTERRUPTED if stopped else
                        _status_of(history[-1], u, bool(done[i]), first_loss))
    return Solution(problems=members, u=us, steps=[int(s) for s in steps],
                    history=[[float(x) for x in h] for h in histories], status=statuses,
                    compile_s=t_compile, solve_s=t_solve)
