"""Batch fitting: many (target, scene) pairs, unattended, resumable.

A list file holds one pair a line, ``TARGET SCENE`` separated by white space (``#`` starts a
comment; relative paths are relative to the list file's folder). Each pair gets a result
``OUT_DIR/NAME.json`` (the fit, whatever its status) or ``OUT_DIR/NAME.error.json`` (bad
input, with the one-line message), where NAME is the target's file stem, a dash and 8 hex
digits of a hash of the two paths (``demo_target-1a2b3c4d``), so a re-run finds what a
killed run finished and skips it. ``batch.json`` in the output folder lists every entry with
its status, the devices, the throughput and the process's memory maps and RSS as the fits
went by (``memory``: about 100 samples, to show a long run stays flat); it is rewritten
after a chunk (at most every few seconds) and at the end. Every file is written to a
temporary name and renamed: a kill leaves no half-written output.

Entries whose scene files resolve to the same path are fitted together, a chunk at a time
(``fit_group``, the CLI's: :func:`~difflight.fit_batch`, sharded over the local devices
when there are several); only one chunk's targets are read at a time, and a bad target in
a chunk gets its own error file. The device failing (:class:`~difflight.DeviceError`) stops
the run: the summary records it (``interrupted``, ``error``), the chunk's entries are left
to a rerun, and the error is raised.

Several processes may share one output folder (on one machine): each entry is fitted under
a lock file ``OUT_DIR/NAME.lock`` holding the process id, so no entry is fitted twice; an
entry locked by a live process is recorded as ``elsewhere``, a lock left by a dead process is
taken over. The output folder is made when it does not exist and its parent does.

Under ``--distributed`` (several processes, maybe on several hosts, through
``jax.distributed``) each process takes a share of the list (``share=(i, n)``: the entries
``k % n == i``), writes ``batch.<i>-of-<n>.json`` and merges the shares present into
``batch.json`` (:mod:`difflight._distributed`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import time
from collections.abc import Callable

from ._cache import memory_maps, resident_mb
from ._io import check_output_path, json_bytes, write_bytes_atomically
from ._monitor import DeviceError, device_failure, device_message

__all__ = ["read_batch_list", "run_batch"]


def read_batch_list(path: str) -> list[dict]:
    """Entries ``{"line", "target", "scene", "name"}`` or ``{"line", "error"}`` per line."""
    if not os.path.isfile(path):
        raise ValueError(f"{path}: batch list not found")
    try:
        with open(path, encoding="utf-8-sig") as f:  # a byte-order mark is dropped
            lines = f.read().splitlines()
    except (OSError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: cannot read batch list ({e})") from None
    base = os.path.dirname(os.path.abspath(path))
    entries = []
    for i, raw in enumerate(lines, 1):
        text = raw.split("#", 1)[0].strip()
        if not text:
            continue
        fields = text.split()
        if len(fields) != 2:
            entries.append({"line": i, "name": f"line{i:05d}", "error":
                            f"{path}:{i}: expected 'TARGET SCENE', got {len(fields)} fields"})
            continue
        target, scene = (os.path.normpath(os.path.join(base, x)) for x in fields)
        digest = hashlib.sha1(f"{target}\n{scene}".encode()).hexdigest()[:8]
        stem = os.path.splitext(os.path.basename(target))[0] or "target"
        entries.append({"line": i, "target": target, "scene": scene,
                        "name": f"{stem}-{digest}"})
    if not entries:
        raise ValueError(f"{path}: batch list has no entries")
    return entries


def _write_json(path: str, doc: dict) -> None:
    write_bytes_atomically(path, json_bytes(doc), overwrite=True)


def _read_done(path: str, say: Callable[[str], None]) -> dict | None:
    """A finished entry's result, or ``None`` (said in one line) when the file is empty or
    not JSON: the entry is then fitted again."""
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        say(f"{path}: unreadable result ({type(e).__name__}: {e}); fitting the entry again")
        return None


def _lock(path: str) -> int | None:
    """Take the entry's lock file (holding this process's id): ``None`` when taken, else the
    id of the live process on this machine that holds it. A lock left by a dead process is
    taken over."""
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                with open(path) as f:
                    holder = int(f.read().strip() or 0)
            except (OSError, ValueError):
                holder = 0
            if holder > 0 and holder != os.getpid() and _alive(holder):
                return holder
            with contextlib.suppress(FileNotFoundError):
                os.remove(path)  # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            f.write(str(os.getpid()))
        return None
    return -1  # lost a race to another process twice: leave the entry to it


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


FitGroup = Callable[[str, list[str]], list]


def run_batch(list_path: str, out_dir: str, fit_group: FitGroup, *, chunk: int = 8,
              redo: bool = False, say: Callable[[str], None] = lambda m: None,
              share: tuple[int, int] | None = None) -> dict:
    """Fit every entry of ``list_path``. Entries that share a scene file (the same resolved
    path) are fitted together, ``chunk`` at a time, in the order of the list:
    ``fit_group(scene, targets)`` returns per target its JSON result, the exception that
    made it bad input, or ``None`` when it was not started (a stop request). Only one
    chunk's targets are read at a time. Returns the summary (also written).

    ``share=(i, n)`` (``--distributed``): only the entries whose index ``k`` in the list has
    ``k % n == i``; the summary goes to ``batch.<i>-of-<n>.json`` and is then merged with
    the other shares present into ``batch.json`` (:mod:`difflight._distributed`)."""
    t_run = time.perf_counter()  # the summary's wall_s starts here
    if not os.path.isdir(out_dir):
        parent = os.path.dirname(os.path.abspath(out_dir))
        if os.path.isdir(parent):
            with contextlib.suppress(FileExistsError):  # another process made it just now
                os.mkdir(out_dir)
        if not os.path.isdir(out_dir):  # checked after the attempt: no race with the other
            why = "not a folder" if os.path.exists(out_dir) else f"no parent folder {parent}"
            raise ValueError(f"{out_dir}: output folder does not exist and cannot be made "
                             f"({why})")
    check_output_path(os.path.join(out_dir, "batch.json"), overwrite=True)
    entries = read_batch_list(list_path)
    summary_path = os.path.join(out_dir, "batch.json")
    if share is not None:
        from ._distributed import share_path

        i, n = share
        entries = [e for k, e in enumerate(entries) if k % n == i]
        summary_path = share_path(out_dir, i, n)
        say(f"process {i} of {n}: {len(entries)} entries of the list")
    run = _Run(entries, out_dir, chunk, redo, say, list_path, t_run, summary_path)
    if share is not None:
        run.summary = {"process": i, "processes": n, "host": _host()} | run.summary
    groups: dict[str, list[int]] = {}
    names, again = set(), []
    for k, e in enumerate(entries):
        if e.get("name") in names:
            again.append(k)  # the same pair twice: looked at again once the first is done
        elif run.first_look(k):
            names.add(e["name"])
            groups.setdefault(os.path.realpath(e["scene"]), []).append(k)
    try:
        for ks in groups.values():
            for i in range(0, len(ks), chunk):
                if run.fit_chunk(ks[i:i + chunk], fit_group):
                    raise _Stopped
        for k in again:
            if run.first_look(k) and run.fit_chunk([k], fit_group):
                raise _Stopped
    except _Stopped:
        say(f"batch interrupted after {len(run.rows)} of {len(entries)} entries; run again "
            "to resume")
        run.summary["interrupted"] = True
    except RuntimeError as ex:
        if not device_failure(ex):
            raise
        # The device failed: the chunk's entries are not recorded (a rerun fits them), the
        # summary says so, and the caller gets the error (the CLI: one line, exit 3).
        msg = device_message(ex)
        run.summary["interrupted"] = True
        run.summary["error"] = msg
        run.write(final=True)
        raise DeviceError(msg) from None
    summary = run.write(final=True)
    if share is not None:
        from ._distributed import merge_shares

        merged = merge_shares(out_dir, share[1], say)
        if merged["shares_missing"]:
            say(f"batch.json: shares {merged['shares_present']} of {share[1]} merged; the "
                "last process to finish merges them all")
    return summary


def _host() -> str:
    import socket

    return socket.gethostname()


class _Stopped(Exception):
    pass


class _Run:
    """The state of one ``run_batch``: a row per entry done, the throughput so far, and the
    summary (rewritten after a chunk, at most every few seconds, and at the end)."""

    def __init__(self, entries, out_dir, chunk, redo, say, list_path, t0, summary_path):
        import jax

        self.entries, self.out_dir, self.redo, self.say = entries, out_dir, redo, say
        self.rows: dict[int, dict] = {}
        self.fitted, self.fit_s, self.t0 = 0, 0.0, t0
        self.last_write, self.write_s, self.summary_path = 0.0, 0.0, summary_path
        self.summary = {"list": os.path.abspath(list_path),
                        "devices": [str(d) for d in jax.local_devices()],
                        "batch_size": chunk, "entries": []}
        # The process's memory maps and RSS as fits go by: about 100 samples over the run.
        self.memory: list[dict] = []
        self.sample_every = max(1, len(entries) // 100)

    def path(self, k: int, kind: str = "") -> str:
        return os.path.join(self.out_dir, self.entries[k]["name"] + kind + ".json")

    def _row(self, k: int, **fields) -> dict:
        e = self.entries[k]
        row = {"line": e["line"], "name": e["name"], "target": e.get("target"),
               "scene": e.get("scene")} | fields
        self.rows[k] = row
        return row

    def _done(self, k: int) -> dict | None:
        """The entry's finished result (not ``interrupted``), or ``None`` to fit it."""
        out, err = self.path(k), self.path(k, ".error")
        if self.redo or not (os.path.exists(out) or os.path.exists(err)):
            return None
        done = _read_done(out if os.path.exists(out) else err, self.say)
        if done is not None and done.get("status") == "interrupted":
            self.say(f"{self.entries[k]['name']}: interrupted before; fitting it again")
            return None
        return done

    def first_look(self, k: int) -> bool:
        """Record an entry already done or a bad line; True for one to fit."""
        e, n = self.entries[k], len(self.entries)
        done = self._done(k)
        if done is not None:
            row = self._row(k, status=done.get("status", "error"), skipped=True,
                            message=done.get("message", done.get("error")))
            self.say(f"[{len(self.rows)}/{n}] {e['name']}: already done ({row['status']})")
            return False
        if "error" in e:
            _write_json(self.path(k, ".error"), {"status": "error", "error": e["error"],
                                                 "line": e["line"]})
            self._row(k, status="error", message=e["error"])
            self.say(f"[{len(self.rows)}/{n}] {e['error']}")
            return False
        return True

    def fit_chunk(self, ks: list[int], fit_group: FitGroup) -> bool:
        """Lock, fit and record the entries ``ks`` (one scene); True if it was stopped."""
        n = len(self.entries)
        mine, locks = [], []
        try:
            for k in ks:
                lock = self.path(k)[:-len(".json")] + ".lock"
                holder = _lock(lock)
                if holder is not None:
                    self._row(k, status="elsewhere", message=f"being fitted by process {holder}")
                    self.say(f"[{len(self.rows)}/{n}] {self.entries[k]['name']}: elsewhere "
                             f"(being fitted by process {holder})")
                    continue
                locks.append(lock)
                # Another process may have finished it between the first look and the lock.
                done = self._done(k) if os.path.exists(self.path(k)) else None
                if done is not None:
                    self._row(k, status=done.get("status", "error"), skipped=True,
                              message=done.get("message"))
                    continue
                mine.append(k)
            if not mine:
                return False
            t0 = time.perf_counter()
            docs = _fit_isolated(fit_group, self.entries[mine[0]]["scene"],
                                 [self.entries[k]["target"] for k in mine])
            dt = time.perf_counter() - t0
            stopped, before = False, self.fitted
            for k, doc in zip(mine, docs):
                if doc is None:
                    stopped = True  # not started: absent from the summary, fitted next run
                    continue
                e = self.entries[k]
                if isinstance(doc, BaseException):
                    msg = _one_line(doc)
                    _write_json(self.path(k, ".error"), {
                        "status": "error", "error": msg, "target": e["target"],
                        "scene": e["scene"], "type": type(doc).__name__})
                    row = self._row(k, status="error", message=msg)
                else:
                    _write_json(self.path(k), doc)
                    row = self._row(k, status=doc["status"], message=doc["message"])
                    self.fitted += 1
                    stopped |= doc["status"] == "interrupted"
                self.say(f"[{len(self.rows)}/{n}] {e['name']}: {row['status']}"
                         + (f" ({row['message']})" if row["status"] == "error" else ""))
            self.fit_s += dt
            self._progress(self.fitted - before, dt)
            if not self.memory or self.fitted - self.memory[-1]["fitted"] >= self.sample_every:
                self._sample()
            self.write()
            return stopped
        finally:
            for lock in locks:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(lock)

    def _progress(self, fitted: int, dt: float) -> None:
        n, done = len(self.entries), len(self.rows)
        rate = self.fitted / self.fit_s if self.fit_s > 0 else 0.0
        eta = f", ETA {_duration((n - done) / rate)}" if rate > 0 and done < n else ""
        self.say(f"[{done}/{n}] {fitted} fitted in {dt:.1f} s; {rate:.3g} fits/s{eta}")

    def _sample(self) -> None:
        self.memory.append({"fitted": self.fitted, "wall_s": time.perf_counter() - self.t0,
                            "memory_maps": memory_maps(), "rss_mb": resident_mb()})

    def write(self, final: bool = False) -> dict:
        """Write the summary: at the end, or when the last write is more than 5 s and ten
        times its own duration ago (a list of 100,000 entries makes a large file)."""
        now = time.perf_counter()
        if not final and now - self.last_write < max(5.0, 10 * self.write_s):
            return self.summary
        s = self.summary
        s["entries"] = [self.rows[k] for k in sorted(self.rows)]
        counts: dict[str, int] = {}
        for row in s["entries"]:
            counts[row["status"]] = counts.get(row["status"], 0) + 1
        s["counts"] = counts
        s["fitted"] = self.fitted
        s["fit_s"] = self.fit_s
        s["fits_per_s"] = self.fitted / self.fit_s if self.fit_s > 0 else None
        s["wall_s"] = now - self.t0
        if final and self.fitted and (not self.memory
                                      or self.memory[-1]["fitted"] != self.fitted):
            self._sample()
        s["memory"] = self.memory
        _write_json(self.summary_path, s)
        self.last_write = time.perf_counter()
        self.write_s = self.last_write - now
        return s


def _fit_isolated(fit_group: FitGroup, scene: str, targets: list[str]) -> list:
    """``fit_group`` on a chunk; if the chunk fails as a whole, each target alone, so one
    target's unexpected error does not sink the others."""
    try:
        docs = fit_group(scene, targets)
    except KeyboardInterrupt:
        raise
    except Exception as ex:  # keep going: record the failure and move on
        if device_failure(ex):  # not the target's: stop, and leave the chunk to a rerun
            raise
        if len(targets) == 1:
            return [ex]
        docs = [_fit_isolated(fit_group, scene, [t])[0] for t in targets]
    if len(docs) != len(targets):
        raise RuntimeError(f"fit_group returned {len(docs)} results for {len(targets)} targets")
    return docs


def _one_line(ex: BaseException) -> str:
    return str(ex).strip().splitlines()[0] if str(ex).strip() else type(ex).__name__


def _duration(seconds: float) -> str:
    """``42 s``, ``3 min 20 s``, ``2 h 05 min``."""
    s = int(round(seconds))
    if s < 60:
        return f"{s} s"
    if s < 3600:
        return f"{s // 60} min {s % 60:02d} s"
    return f"{s // 3600} h {s % 3600 // 60:02d} min"
