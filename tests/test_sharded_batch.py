"""Sharded batches (issue 16): ``fit_batch`` and ``--batch`` on four CPU devices (forced with
XLA_FLAGS, so in a subprocess: the flag must be set before jax starts) give the answers of
one device (``dl.fit`` of each target alone, what ``--batch`` gives on one CPU device);
uneven chunks are padded and the padding dropped; a bad target in a chunk gets its own
error file; batch.json lists the devices and the throughput. One child process does it
all, to pay jax's start-up and the compiles once (about 40 s on 2 cores)."""

import json
import math
import os
import subprocess
import sys

import pytest
from bad_inputs import small_scene_text

TRUTHS = [(22.0, 47.0), (25.0, 50.0), (28.0, 54.0), (24.0, 52.0), (26.0, 48.0)]

CHILD = """
import json, sys
import jax
jax.config.update("jax_enable_x64", True)
import difflight as dl
from difflight._cli import fit_light_params, main
dl.enable_persistent_cache()
d, n = sys.argv[1], int(sys.argv[2])
for i in range(n):
    assert main(["render", f"{d}/true{i}.toml", "--out", f"{d}/t{i}.png", "--quiet"]) == 0
code = fit_light_params(["--batch", f"{d}/list.txt", "--out-dir", f"{d}/out4", "--free",
                         "theta,phi", "--no-timings", "--no-recheck",
                         "--batch-size", "4"])
scene, options = dl.load_scene(f"{d}/guess.toml"), dl.FitOptions(recheck=False)
targets = [f"{d}/t{i}.png" for i in range(n)]
batch = dl.fit_batch(targets[:3], scene, options, free="theta,phi")  # padded to 4
alone = [dl.fit(t, scene, options, free="theta,phi") for t in targets]  # on device 0
row = lambda r: [r.status.value, float(r.lights[0].theta), float(r.lights[0].phi)]
print(json.dumps({"devices": jax.local_device_count(), "code": code,
                  "batch": [row(r) for r in batch], "alone": [row(r) for r in alone]}))
"""


def _scene_text(theta, phi):
    text = small_scene_text().replace("colour = [0.0, 0.0, 0.0]", "colour = [0.1, 0.1, 0.1]")
    return text.replace("theta_deg = 25.0", f"theta_deg = {theta}").replace(
        "phi_deg = 50.0", f"phi_deg = {phi}")  # ambient light: no channel at black


def test_four_devices_give_the_one_device_answers(tmp_path):
    d = tmp_path
    for i, (th, ph) in enumerate(TRUTHS):
        (d / f"true{i}.toml").write_text(_scene_text(th, ph))
    (d / "guess.toml").write_text(_scene_text(20.0, 56.0))
    lines = [f"t{i}.png guess.toml" for i in range(len(TRUTHS))]
    lines.insert(4, "missing.png guess.toml")  # chunks of 4: the second is one fit, padded
    (d / "list.txt").write_text("\n".join(lines) + "\n")
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_force_host_platform_device_count=4")
    child = subprocess.run([sys.executable, "-c", CHILD, str(d), str(len(TRUTHS))],
                           capture_output=True, text=True, env=env, timeout=300)
    assert child.returncode == 0, child.stderr[-3000:]
    out = json.loads(child.stdout.strip().splitlines()[-1])
    assert out["devices"] == 4 and out["code"] == 1  # 1: the missing target
    progress = [x for x in child.stderr.splitlines() if "fits/s" in x]
    assert len(progress) == 2 and progress[0].startswith("[4/6] 4 fitted in ")
    assert ", ETA " in progress[0] and progress[1].startswith("[6/6] 1 fitted in ")

    for (status, theta, phi), (s1, theta1, phi1) in zip(out["batch"], out["alone"]):
        assert status == s1 == "converged"
        assert theta == pytest.approx(theta1, rel=1e-4)
        assert phi == pytest.approx(phi1, rel=1e-4)
    docs = {p.name: json.loads(p.read_text()) for p in (d / "out4").glob("*.json")}
    summary = docs.pop("batch.json")
    assert len(docs) == len(TRUTHS) + 1
    for i, (s1, theta1, phi1) in enumerate(out["alone"]):
        (doc,) = [v for k, v in docs.items() if k.startswith(f"t{i}-")]
        assert doc["status"] == s1 == "converged"
        assert doc["lights"][0]["theta_deg"] == pytest.approx(math.degrees(theta1), rel=1e-4)
        assert doc["lights"][0]["phi_deg"] == pytest.approx(math.degrees(phi1), rel=1e-4)
    (err,) = [v for k, v in docs.items() if k.endswith(".error.json")]
    assert "not found" in err["error"]
    assert len(summary["devices"]) == 4 and summary["batch_size"] == 4
    assert summary["fitted"] == len(TRUTHS) and summary["fits_per_s"] > 0
    assert summary["wall_s"] > 0
    assert summary["counts"] == {"converged": len(TRUTHS), "error": 1}
