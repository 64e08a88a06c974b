"""Unattended use: Ctrl-C keeps the best point, batch mode keeps going and resumes, equal
inputs give equal JSON, outputs are never half-written or silently overwritten."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from bad_inputs import setup_dir

from difflight._cli import fit_light_params

ROOT = os.path.join(os.path.dirname(__file__), "..")


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    d = str(tmp_path_factory.mktemp("rel"))
    setup_dir(d)
    return d


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP],
                         ids=["SIGINT", "SIGTERM", "SIGHUP"])
def test_ctrl_c_writes_best_so_far_and_exits_130(tmp_path, signum):
    """Ctrl-C, SIGTERM and SIGHUP: the best point so far is written with status
    interrupted, and the exit code is 128 + the signal's number (130, 143, 129)."""
    out = tmp_path / "r.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # the run's compile cache (conftest)
    proc = subprocess.Popen(
        [sys.executable, "-m", "difflight._cli", "fit", os.path.join(ROOT, "data",
                                                                   "demo_target.png"),
         "--scene", os.path.join(ROOT, "data", "demo_guess.toml"), "--out", str(out),
         "--max-steps", "100000"],
        stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 240
    for line in proc.stderr:  # wait until the solver iterates, then press Ctrl-C
        if "iter" in line:
            proc.send_signal(signum)
            break
        assert time.time() < deadline
    proc.communicate(timeout=240)
    assert proc.returncode == 128 + signum
    doc = json.loads(out.read_text())
    assert doc["status"] == "interrupted" and "best point so far" in doc["message"]
    assert all(x is not None for x in doc["lights"][0]["position"])


def test_same_inputs_same_json(folder, tmp_path):
    args = [os.path.join(folder, "t.png"), "--scene", os.path.join(folder, "s.toml"),
            "--free", "theta,phi,falloff", "--quiet", "--no-timings"]
    assert fit_light_params(args + ["--out", str(tmp_path / "a.json")]) == 0
    assert fit_light_params(args + ["--out", str(tmp_path / "b.json")]) == 0
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert "time_s" not in json.loads((tmp_path / "a.json").read_text())


def test_batch_keeps_going_records_failures_and_resumes(folder, tmp_path, capsys):
    lst = tmp_path / "list.txt"
    t, s = os.path.join(folder, "t.png"), os.path.join(folder, "s.toml")
    lst.write_text(f"# target scene\n{t} {s}\n{folder}/missing.png {s}\nonly-one-field\n"
                   f"{t}   {s}  # the same pair again is one entry name\n")
    out = tmp_path / "out"
    out.mkdir()
    args = ["--batch", str(lst), "--out-dir", str(out), "--free", "theta,phi,falloff",
            "--quiet"]
    assert fit_light_params(args) == 1  # not everything converged: two bad lines
    summary = json.loads((out / "batch.json").read_text())
    statuses = [e["status"] for e in summary["entries"]]
    assert statuses.count("converged") == 2 and statuses.count("error") == 2
    # The process's memory as the fits went by, the last sample after the last fit.
    memory = summary["memory"]
    assert memory and memory[-1]["fitted"] == summary["fitted"] >= 1
    assert all(m["memory_maps"] > 0 and m["rss_mb"] > 0 for m in memory)
    assert [m["fitted"] for m in memory] == sorted(m["fitted"] for m in memory)
    errors = sorted(p.name for p in out.glob("*.error.json"))
    assert len(errors) == 2
    missing = json.loads((out / next(e for e in errors if e.startswith("missing"))).read_text())
    assert "not found" in missing["error"]
    good = next(p for p in out.glob("t-*.json"))
    stamp = good.stat().st_mtime_ns
    # A killed run is resumed: a finished entry is skipped, a missing one is redone.
    errors_before = {p.name: p.stat().st_mtime_ns for p in out.glob("*.error.json")}
    capsys.readouterr()
    assert fit_light_params(args[:-1]) == 1
    assert good.stat().st_mtime_ns == stamp
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("*.error.json")} == errors_before
    assert "already done" in capsys.readouterr().err
    good.unlink()
    assert fit_light_params(args) == 1
    assert good.exists()


def test_no_temporary_files_left(folder, tmp_path):
    out = tmp_path / "r.json"
    assert fit_light_params([os.path.join(folder, "t.png"), "--scene",
                             os.path.join(folder, "s.toml"), "--free", "theta,phi",
                             "--out", str(out), "--report", str(tmp_path / "r.png"),
                             "--quiet"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "r.png"]


def test_batch_refits_corrupt_and_interrupted_results(folder, tmp_path, capsys):
    """A 0-byte or non-JSON result file is named in one line and refitted; an entry recorded
    as interrupted is fitted again on the next run (no --force needed); a byte-order mark at
    the start of the list is ignored."""
    lst = tmp_path / "list.txt"
    t, s = os.path.join(folder, "t.png"), os.path.join(folder, "s.toml")
    lst.write_bytes(b"\xef\xbb\xbf" + f"{t} {s}\n".encode())
    out = tmp_path / "out"
    out.mkdir()
    args = ["--batch", str(lst), "--out-dir", str(out), "--free", "theta,phi"]
    assert fit_light_params(args + ["--quiet"]) == 0
    (result,) = [p for p in out.glob("*.json") if p.name != "batch.json"]
    for broken in (b"", b"{not json"):
        result.write_bytes(broken)
        capsys.readouterr()
        assert fit_light_params(args) == 0
        err = capsys.readouterr().err
        assert f"{result}: unreadable result" in err and "fitting the entry again" in err
        assert json.loads(result.read_text())["status"] == "converged"
    doc = json.loads(result.read_text())
    result.write_text(json.dumps(dict(doc, status="interrupted")))
    capsys.readouterr()
    assert fit_light_params(args) == 0
    assert "interrupted before; fitting it again" in capsys.readouterr().err
    assert json.loads(result.read_text())["status"] == "converged"


def test_scene_with_a_byte_order_mark(folder, tmp_path):
    scene = tmp_path / "bom.toml"
    scene.write_bytes(b"\xef\xbb\xbf" + open(os.path.join(folder, "s.toml"), "rb").read())
    assert fit_light_params([os.path.join(folder, "t.png"), "--scene", str(scene), "--free",
                             "theta,phi", "--quiet"]) == 0


def test_json_is_strict_with_non_finite_numbers():
    """NaN and infinities become null, each named with its place in the document."""
    import math

    import numpy as np

    from difflight._io import json_bytes

    doc = {"status": "nonfinite", "identifiability": {"condition_number": math.inf},
           "history": [1.0, float("nan"), np.float32(2.5)], "r2": np.float64(-np.inf)}

    def no_constants(name):
        raise ValueError(f"non-standard JSON constant {name}")

    back = json.loads(json_bytes(doc), parse_constant=no_constants)
    assert back["identifiability"]["condition_number"] is None
    assert back["history"] == [1.0, None, 2.5] and back["r2"] is None
    assert back["nonfinite"] == ["identifiability.condition_number: inf", "history[1]: nan",
                                 "r2: -inf"]


def test_interrupted_batch_resumes_with_the_interrupted_entry(tmp_path):
    """Ctrl-C during a batch: the current entry is written as interrupted, the batch stops
    (exit 130), and a rerun fits that entry again and then the rest."""
    t = os.path.join(ROOT, "data", "demo_target.png")
    s = os.path.join(ROOT, "data", "demo_guess.toml")
    other = tmp_path / "guess2.toml"
    other.write_text(open(s).read())
    lst = tmp_path / "list.txt"
    lst.write_text(f"{t} {s}\n{t} {other}\n")
    out = tmp_path / "out"
    out.mkdir()
    env = dict(os.environ, PYTHONUNBUFFERED="1")  # the run's compile cache (conftest)
    cmd = [sys.executable, "-m", "difflight._cli", "fit", "--batch", str(lst), "--out-dir",
           str(out)]  # the default free set: the demo guess's attenuation is not the truth's
    proc = subprocess.Popen(cmd + ["--max-steps", "100000"], stderr=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env=env)
    deadline = time.time() + 240
    for line in proc.stderr:
        if "iter" in line:
            proc.send_signal(signal.SIGINT)
            break
        assert time.time() < deadline
    proc.communicate(timeout=240)
    assert proc.returncode == 130
    results = sorted(p for p in out.glob("*.json") if p.name != "batch.json")
    assert len(results) == 1  # the second entry was not started
    assert json.loads(results[0].read_text())["status"] == "interrupted"
    done = subprocess.run(cmd + ["--max-steps", "300"], capture_output=True, text=True,
                          env=env, timeout=600)
    assert done.returncode == 0, done.stderr
    assert "interrupted before; fitting it again" in done.stderr
    results = sorted(p for p in out.glob("*.json") if p.name != "batch.json")
    assert [json.loads(p.read_text())["status"] for p in results] == ["converged"] * 2


def test_a_failing_device_stops_the_batch_and_leaves_its_entries_to_a_rerun(
        folder, tmp_path, capsys, monkeypatch):
    """The device failing mid-batch (session 21: an H100 whose memory another process held;
    every fit had ended nonfinite and been recorded as done): one line, exit 3, the summary
    says interrupted with the error, no entry is recorded, and a rerun fits them all."""
    import jax
    from fit_scenes import failing_solves

    import difflight._solve as solve_mod

    t, s = os.path.join(folder, "t.png"), os.path.join(folder, "s.toml")
    other = tmp_path / "s2.toml"
    other.write_text(open(s).read())
    lst = tmp_path / "list.txt"
    lst.write_text(f"{t} {s}\n{t} {other}\n")
    out = tmp_path / "out"
    args = ["--batch", str(lst), "--out-dir", str(out), "--free", "theta,phi", "--quiet"]
    real = failing_solves(monkeypatch, jax.errors.JaxRuntimeError(
        "RESOURCE_EXHAUSTED: Out of memory while trying to allocate 268435456 bytes."))
    capsys.readouterr()
    assert fit_light_params(args) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("fit-light-params: error: the device failed "
                                               "(RESOURCE_EXHAUSTED"), err
    summary = json.loads((out / "batch.json").read_text())
    assert summary["interrupted"] and "RESOURCE_EXHAUSTED" in summary["error"]
    assert summary["entries"] == [] and sorted(p.name for p in out.iterdir()) == ["batch.json"]
    monkeypatch.setattr(solve_mod, "compile_solve", real)
    assert fit_light_params(args) == 0
    summary = json.loads((out / "batch.json").read_text())
    assert [e["status"] for e in summary["entries"]] == ["converged"] * 2
    assert "error" not in summary


def test_hundred_distinct_scene_files_in_one_process(folder, tmp_path):
    """100 batch entries whose scene files differ only in name share one set of compiled
    programs: the process's memory maps stay flat (before, each new file compiled its own
    programs, about 900 maps each, and a batch of 80 died at the kernel's 65,530)."""
    text = open(os.path.join(folder, "s.toml")).read()
    lst = tmp_path / "list.txt"
    lines = []
    for i in range(100):
        (tmp_path / f"s{i}.toml").write_text(text)
        lines.append(f"{os.path.join(folder, 't.png')} s{i}.toml")

    def maps():
        with open("/proc/self/maps") as f:
            return sum(1 for _ in f)

    out = tmp_path / "out"
    out.mkdir()
    args = ["--batch", str(lst), "--out-dir", str(out), "--free", "theta,phi", "--quiet"]
    lst.write_text("\n".join(lines[:10]) + "\n")
    assert fit_light_params(args) == 0  # compiles what the entries share
    warm = maps()
    lst.write_text("\n".join(lines) + "\n")
    assert fit_light_params(args) == 0
    summary = json.loads((out / "batch.json").read_text())
    assert summary["counts"] == {"converged": 100}
    assert maps() - warm < 500, (warm, maps())


def test_batch_entry_locks(folder, tmp_path):
    """An entry locked by another live process is left to it (status elsewhere, exit 0);
    a lock left by a dead process is taken over and the entry fitted."""
    lst = tmp_path / "list.txt"
    lst.write_text(f"{os.path.join(folder, 't.png')} {os.path.join(folder, 's.toml')}\n")
    out = tmp_path / "out"
    out.mkdir()
    args = ["--batch", str(lst), "--out-dir", str(out), "--free", "theta,phi", "--quiet"]
    from difflight._batch import read_batch_list

    (entry,) = read_batch_list(str(lst))
    lock = out / (entry["name"] + ".lock")
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        lock.write_text(str(other.pid))
        assert fit_light_params(args) == 0
        summary = json.loads((out / "batch.json").read_text())
        assert summary["entries"][0]["status"] == "elsewhere"
        assert not (out / (entry["name"] + ".json")).exists() and lock.exists()
    finally:
        other.kill()
        other.wait()
    assert fit_light_params(args) == 0  # the holder is gone: the lock is stale
    assert json.loads((out / (entry["name"] + ".json")).read_text())["status"] == "converged"
    assert not lock.exists()


def test_caches_are_released_near_the_map_limit(folder):
    """Above the high-water mark of memory maps every compiled program and cached fragment
    set is freed (a long run over many problem structures would otherwise crash in LLVM)."""
    import difflight as dl
    from difflight import _cache

    dl.fit(os.path.join(folder, "t.png"), dl.load_scene(os.path.join(folder, "s.toml")),
           free="theta,phi")
    sizes = _cache.cache_sizes()
    assert sizes["compiled solves"] and sizes["scene fragments"]
    assert _cache.memory_maps() > 100
    assert not _cache.release_if_crowded(limit=10**9)
    assert _cache.cache_sizes()["compiled solves"]
    assert _cache.release_if_crowded(limit=0)
    assert not any(_cache.cache_sizes().values())


def test_every_status_is_written_as_strict_json(folder, tmp_path):
    """Each FitStatus, with the non-finite numbers the bad cases carry (an infinite condition
    number, NaN in the loss history and the metrics), goes through the CLI's writer and is
    read back by a strict parser."""
    import dataclasses
    import math

    import difflight as dl
    from difflight import FitStatus
    from difflight._io import json_bytes

    result = dl.fit(os.path.join(folder, "t.png"),
                    dl.load_scene(os.path.join(folder, "s.toml")), free="theta,phi")

    def strict(name):
        raise ValueError(f"non-standard JSON constant {name}")

    for status in FitStatus:
        bad = dataclasses.replace(
            result, status=status,
            identifiability=dataclasses.replace(result.identifiability,
                                                condition_number=math.inf),
            loss_history=list(result.loss_history) + [math.nan],
            metrics=dataclasses.replace(result.metrics, r2=-math.inf))
        path = tmp_path / f"{status.value}.json"
        path.write_bytes(json_bytes(bad.to_json()))
        doc = json.loads(path.read_text(), parse_constant=strict)
        assert doc["status"] == status.value
        assert doc["identifiability"]["condition_number"] is None
        assert doc["loss_history"][-1] is None and doc["metrics"]["r2"] is None
        assert "identifiability.condition_number: inf" in doc["nonfinite"]


def test_max_steps_fit_writes_json_and_exits_1(folder, tmp_path):
    out = tmp_path / "r.json"
    assert fit_light_params([os.path.join(folder, "t.png"), "--scene",
                             os.path.join(folder, "s.toml"), "--max-steps", "1", "--out",
                             str(out), "--quiet"]) == 1
    assert json.loads(out.read_text())["status"] == "max_steps"
