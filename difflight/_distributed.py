"""Multi-host batches (``--batch ... --distributed``): JAX's own runtime, no scheduler.

:func:`initialize` starts ``jax.distributed`` (cluster auto-detection: SLURM, Open MPI,
Cloud TPU; or a coordinator address, process count and id). Process ``i`` of ``n`` then
fits the list entries whose index ``k`` in the list has ``k % n == i`` on its own local
devices, with no cross-process collectives, and writes its summary to
``OUT_DIR/batch.<i>-of-<n>.json``. :func:`merge_shares` rebuilds ``OUT_DIR/batch.json``
from every share file present, under a short lock, so the last process to finish writes the
complete merge. The entries' own result files are what a rerun resumes from, so a rerun
with any process count skips what is done.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import socket
import time
from collections.abc import Callable

from ._io import json_bytes, write_bytes_atomically

__all__ = ["initialize", "merge_shares", "share_path"]

# A process that finishes its share first waits at JAX's shutdown barrier for the others (the
# coordinator lives in process 0: leaving early would end the others' runs). JAX's default of
# 300 s would abort every process when one share takes 5 min longer than another.
SHUTDOWN_TIMEOUT_S = 30 * 24 * 3600


def initialize(coordinator: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> tuple[int, int]:
    """``jax.distributed.initialize`` (before anything touches a device): returns
    ``(jax.process_index(), jax.process_count())``. Any failure is a one-line
    ``ValueError``."""
    import jax

    if num_processes is not None and process_id is not None and process_id >= num_processes:
        raise ValueError(f"--process-id {process_id} must be below --num-processes "
                         f"{num_processes}")
    if coordinator is not None and not re.fullmatch(r"\S+:\d{1,5}", coordinator):
        raise ValueError(f"--coordinator {coordinator!r}: expected HOST:PORT")
    # SIGTERM stays with the CLI's own handler (stop at the best point, write, exit 143)
    # rather than JAX's preemption notifier, which swallows it.
    jax.config.update("jax_enable_preemption_service", False)
    try:
        jax.distributed.initialize(coordinator_address=coordinator,
                                   num_processes=num_processes, process_id=process_id,
                                   shutdown_timeout_seconds=SHUTDOWN_TIMEOUT_S)
        return jax.process_index(), jax.process_count()
    except Exception as e:  # JAX raises ValueError, RuntimeError or XlaRuntimeError
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise ValueError(f"--distributed: cannot initialise jax.distributed ({msg}); give "
                         "--coordinator HOST:PORT, --num-processes N and --process-id I, "
                         "or run under SLURM / Open MPI") from None


def share_path(out_dir: str, process: int, processes: int) -> str:
    return os.path.join(out_dir, f"batch.{process}-of-{processes}.json")


def merge_shares(out_dir: str, processes: int,
                 say: Callable[[str], None] = lambda m: None) -> dict:
    """Rebuild ``OUT_DIR/batch.json`` from the share files ``batch.<i>-of-<processes>.json``
    present (an unreadable one counts as missing). Returns the merged summary."""
    with _merge_lock(os.path.join(out_dir, "batch.json.lock")):
        shares = []
        for i in range(processes):
            path = share_path(out_dir, i, processes)
            if not os.path.exists(path):
                continue
            try:
                with open(path, encoding="utf-8") as f:
                    shares.append(json.load(f))
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                say(f"{path}: unreadable share ({type(e).__name__}); left out of batch.json")
        present = [s["process"] for s in shares]
        entries = sorted((row for s in shares for row in s["entries"]),
                         key=lambda r: r["line"])
        counts: dict[str, int] = {}
        for row in entries:
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        rates = [s["fits_per_s"] for s in shares if s.get("fits_per_s")]
        doc = {
            "list": shares[0]["list"] if shares else None,
            "processes": processes, "shares_present": present,
            "shares_missing": [i for i in range(processes) if i not in present],
            "devices": [d for s in shares for d in s["devices"]],
            "batch_size": shares[0]["batch_size"] if shares else None,
            "per_process": [{k: s.get(k) for k in (
                "process", "host", "devices", "fitted", "fit_s", "fits_per_s", "wall_s",
                "counts", "interrupted", "memory")} for s in shares],
            "entries": entries, "counts": counts,
            "fitted": sum(s["fitted"] for s in shares),
            "fit_s": sum(s["fit_s"] for s in shares),
            "fits_per_s": sum(rates) if rates else None,  # the processes run side by side
            "wall_s": max((s["wall_s"] for s in shares), default=0.0),
        }
        if any(s.get("interrupted") for s in shares):
            doc["interrupted"] = True
        write_bytes_atomically(os.path.join(out_dir, "batch.json"), json_bytes(doc),
                               overwrite=True)
        return doc


@contextlib.contextmanager
def _merge_lock(path: str, wait_s: float = 30.0):
    """A lock file held for the few milliseconds of a merge; one older than ``wait_s``
    (its process died mid-merge, maybe on another host) is taken over."""
    t0 = time.monotonic()
    while True:
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            break
        except FileExistsError:
            if time.monotonic() - t0 > wait_s:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(path)
                t0 = time.monotonic()
                continue
            time.sleep(0.05)
    with os.fdopen(fd, "w") as f:
        f.write(f"{socket.gethostname()}:{os.getpid()}")
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.remove(path)
