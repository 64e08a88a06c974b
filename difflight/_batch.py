"""Batch fitting: many (target, scene) pairs, unattended, resumable.

A list file holds one pair a line, ``TARGET SCENE`` separated by white space (``#`` starts a
comment; relative paths are relative to the list file's folder). Each pair gets a result
``OUT_DIR/NAME.json`` (the fit, whatever its status) or ``OUT_DIR/NAME.error.json`` (bad
input, with the one-line message), where NAME is the target's file stem, a dash and 8 hex
digits of a hash of the two paths (``demo_target-1a2b3c4d``), so a re-run finds what a
killed run finished and skips it. ``batch.json`` in
the output folder lists every entry with its status and is rewritten after each one. Every
file is written to a temporary name and renamed: a kill leaves no half-written output.

Several processes may share one output folder (on one machine): each entry is fitted under
a lock file ``OUT_DIR/NAME.lock`` holding the process id, so no entry is fitted twice; an
entry locked by a live process is recorded as ``elsewhere``, a lock left by a dead process is
taken over. The output folder is made when it does not exist and its parent does.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
from collections.abc import Callable

from ._io import check_output_path, json_bytes, write_bytes_atomically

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


def run_batch(list_path: str, out_dir: str, fit_one: Callable[[str, str], dict], *,
              redo: bool = False, say: Callable[[str], None] = lambda m: None) -> dict:
    """Fit every entry of ``list_path``; ``fit_one(target, scene)`` returns the JSON result
    or raises ``ValueError``/``OSError`` for bad input. Returns the summary (also written)."""
    if not os.path.isdir(out_dir):
        parent = os.path.dirname(os.path.abspath(out_dir))
        if os.path.exists(out_dir) or not os.path.isdir(parent):
            why = "not a folder" if os.path.exists(out_dir) else f"no parent folder {parent}"
            raise ValueError(f"{out_dir}: output folder does not exist and cannot be made "
                             f"({why})")
        os.mkdir(out_dir)
    check_output_path(os.path.join(out_dir, "batch.json"), overwrite=True)
    entries = read_batch_list(list_path)
    summary = {"list": os.path.abspath(list_path), "entries": []}
    for k, e in enumerate(entries, 1):
        out = os.path.join(out_dir, e["name"] + ".json")
        err = os.path.join(out_dir, e["name"] + ".error.json")
        row = {"line": e["line"], "name": e["name"], "target": e.get("target"),
               "scene": e.get("scene")}
        done = None
        if not redo and (os.path.exists(out) or os.path.exists(err)):
            done = _read_done(out if os.path.exists(out) else err, say)
            if done is not None and done.get("status") == "interrupted":
                say(f"[{k}/{len(entries)}] {e['name']}: interrupted before; fitting it again")
                done = None
        if done is not None:
            row.update(status=done.get("status", "error"), skipped=True,
                       message=done.get("message", done.get("error")))
            say(f"[{k}/{len(entries)}] {e['name']}: already done ({row['status']})")
        elif "error" in e:
            _write_json(err, {"status": "error", "error": e["error"], "line": e["line"]})
            row.update(status="error", message=e["error"])
            say(f"[{k}/{len(entries)}] {e['error']}")
        elif (holder := _lock(lock := os.path.join(out_dir, e["name"] + ".lock"))) is not None:
            row.update(status="elsewhere", message=f"being fitted by process {holder}")
        else:
            try:
                # Another process may have finished it between the first look and the lock.
                doc = _read_done(out, say) if not redo and os.path.exists(out) else None
                if not doc or doc.get("status") == "interrupted":
                    doc = fit_one(e["target"], e["scene"])
                _write_json(out, doc)
                row.update(status=doc["status"], message=doc["message"])
            except KeyboardInterrupt:
                raise
            except Exception as ex:  # keep going: record the failure and move on
                msg = str(ex).strip().splitlines()[0] if str(ex).strip() else type(ex).__name__
                _write_json(err, {"status": "error", "error": msg, "target": e["target"],
                                  "scene": e["scene"], "type": type(ex).__name__})
                row.update(status="error", message=msg)
            finally:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(lock)
            say(f"[{k}/{len(entries)}] {e['name']}: {row['status']}"
                + (f" ({row['message']})" if row["status"] in ("error", "elsewhere") else ""))
        summary["entries"].append(row)
        _write_json(os.path.join(out_dir, "batch.json"), summary)
        if row["status"] == "interrupted":  # written as interrupted; a rerun fits it again
            say(f"batch interrupted after {k} of {len(entries)} entries; run again to resume")
            summary["interrupted"] = True
            break
    counts: dict[str, int] = {}
    for row in summary["entries"]:
        counts[row["status"]] = counts.get(row["status"], 0) + 1
    summary["counts"] = counts
    _write_json(os.path.join(out_dir, "batch.json"), summary)
    return summary


