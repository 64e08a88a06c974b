"""Multi-host batches (issue 16): two local CPU processes under ``--batch --distributed``
with a localhost coordinator split a list of four entries (process i takes the entries
k % 2 == i), every entry gets its result, ``batch.json`` merges both shares; the same two
commands run again skip every entry (resume). Bad distributed flags get one line and exit 2.
"""

import json
import os
import socket
import subprocess
import sys

from bad_inputs import small_scene_text

from difflight._cli import fit_light_params, main

CLI = "import sys; from difflight._cli import fit_light_params; " \
      "sys.exit(fit_light_params(sys.argv[1:]))"
TRUTHS = [(22.0, 47.0), (25.0, 50.0), (28.0, 54.0), (24.0, 52.0)]


def _scene_text(theta, phi):
    text = small_scene_text().replace("width = 48", "width = 32").replace(
        "height = 48", "height = 32").replace("colour = [0.0, 0.0, 0.0]",
                                              "colour = [0.1, 0.1, 0.1]")
    return text.replace("theta_deg = 25.0", f"theta_deg = {theta}").replace(
        "phi_deg = 50.0", f"phi_deg = {phi}")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run_both(d, port):
    """The two processes, started together; each may take at most 120 s."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env.pop("XLA_FLAGS", None)
    procs = [subprocess.Popen(
        [sys.executable, "-c", CLI, "--batch", str(d / "list.txt"), "--out-dir",
         str(d / "out"), "--free", "theta,phi", "--no-timings", "--no-recheck",
         "--distributed", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
         "--process-id", str(i)], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        text=True) for i in range(2)]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=120)
            outs.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    return outs


def test_two_processes_split_a_list_and_resume(tmp_path):
    d = tmp_path
    for i, (th, ph) in enumerate(TRUTHS):
        (d / f"true{i}.toml").write_text(_scene_text(th, ph))
        assert main(["render", str(d / f"true{i}.toml"), "--out", str(d / f"t{i}.png"),
                     "--quiet"]) == 0
    (d / "guess.toml").write_text(_scene_text(20.0, 56.0))
    (d / "list.txt").write_text("".join(f"t{i}.png guess.toml\n" for i in range(4)))

    outs = _run_both(d, _free_port())
    for i, (code, out, err) in enumerate(outs):
        assert code == 0, err[-3000:]
        assert f"process {i} of 2: 2 entries of the list" in err
        assert "batch: 2 converged" in out
    results = {p.name: json.loads(p.read_text()) for p in (d / "out").glob("t*.json")}
    assert sorted(n.split("-")[0] for n in results) == ["t0", "t1", "t2", "t3"]
    assert all(r["status"] == "converged" for r in results.values())
    assert not list((d / "out").glob("*.lock"))

    shares = [json.loads((d / "out" / f"batch.{i}-of-2.json").read_text()) for i in range(2)]
    for i, s in enumerate(shares):
        assert s["process"] == i and s["processes"] == 2 and s["fitted"] == 2
        assert [row["line"] for row in s["entries"]] == [i + 1, i + 3]  # k % 2 == i
        assert len(s["devices"]) == 1
    merged = json.loads((d / "out" / "batch.json").read_text())
    assert merged["processes"] == 2 and merged["shares_present"] == [0, 1]
    assert merged["shares_missing"] == []
    assert [row["line"] for row in merged["entries"]] == [1, 2, 3, 4]
    assert merged["counts"] == {"converged": 4} and merged["fitted"] == 4
    assert [p["process"] for p in merged["per_process"]] == [0, 1]
    assert len(merged["devices"]) == 2 and merged["fits_per_s"] > 0

    outs = _run_both(d, _free_port())  # the rerun: each process resumes its own share
    for i, (code, out, err) in enumerate(outs):
        assert code == 0, err[-3000:]
        assert err.count("already done (converged)") == 2 and "fitted in" not in err
    merged = json.loads((d / "out" / "batch.json").read_text())
    assert merged["fitted"] == 0 and merged["counts"] == {"converged": 4}
    assert all(row["skipped"] for row in merged["entries"])


def test_bad_distributed_flags_one_line(tmp_path, capsys):
    (tmp_path / "list.txt").write_text("t.png s.toml\n")
    base = ["--batch", str(tmp_path / "list.txt"), "--out-dir", str(tmp_path / "out")]
    for extra, needle in [
            (["--distributed", "--num-processes", "2", "--process-id", "2"], "below"),
            (["--distributed", "--coordinator", "nohostport"], "HOST:PORT"),
            (["--process-id", "1"], "need --distributed")]:
        assert fit_light_params(base + extra) == 2
        err = capsys.readouterr().err
        assert needle in err and len(err.strip().splitlines()) == 1, err
    # No coordinator and no cluster to detect: JAX's own error, in one line.
    env = {k: v for k, v in os.environ.items() if not k.startswith(("SLURM", "OMPI", "JAX_"))}
    env["JAX_PLATFORMS"] = "cpu"
    child = subprocess.run([sys.executable, "-c", CLI] + base + ["--distributed"],
                           capture_output=True, text=True, env=env, timeout=120)
    assert child.returncode == 2, child.stderr[-2000:]
    assert "cannot initialise jax.distributed" in child.stderr
    assert len(child.stderr.strip().splitlines()) == 1, child.stderr
