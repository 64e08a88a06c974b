"""Experiment scripts run end to end in their --quick mode (numbers are not checked here:
timing belongs in the benchmark output, never in a test). pytest's ``pythonpath`` setting
(pyproject.toml) puts experiments/ on sys.path."""


def test_fit_accuracy_quick(tmp_path, capsys):
    import fit_accuracy

    assert fit_accuracy.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    text = (tmp_path / "fit_accuracy.md").read_text()
    assert "## Noise-free" in text and "| oblique 60 deg | converged |" in text


def test_fit_mitsuba_quick(tmp_path, capsys):
    import fit_mitsuba

    assert fit_mitsuba.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    text = (tmp_path / "fit_mitsuba.md").read_text()
    row = next(line for line in text.splitlines() if line.startswith("| spot_wall | d3d9 |"))
    theta, phi = (float(c.split()[0]) for c in row.split("|")[6:8])  # after samples, it
    # Mitsuba's cone: 2 x beam_width = 25, 2 x cutoff = 50 (different ramp shape: +- 2 deg).
    assert abs(theta - 25) < 2 and abs(phi - 50) < 2


def test_model_size_quick(tmp_path, capsys):
    import model_size

    assert model_size.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    text = (tmp_path / "model_size.md").read_text()
    assert "BIC prefers" in text and "## Tessellation" in text


def test_speed_accuracy_quick(tmp_path, capsys):
    import speed_accuracy

    assert speed_accuracy.main(["--quick", "--out-dir", str(tmp_path)]) == 0
    assert (tmp_path / "speed_accuracy.png").stat().st_size > 1000
    assert "Pareto" in (tmp_path / "speed_accuracy.md").read_text()


def test_gpu_check_quick(tmp_path, capsys):
    """float32 on the default device (the CPU here) against float64: values, gradients, fit."""
    import json

    import gpu_check

    assert gpu_check.main(["--quick", "--json", str(tmp_path / "check.json")]) == 0
    (row,) = json.loads((tmp_path / "check.json").read_text())
    assert row["recompute_grad_rel"] < 1e-4 and row["cached_grad_rel"] < 1e-4
    assert abs(row["fit_dtheta_deg"]) < 1e-3 and abs(row["fit_dphi_deg"]) < 1e-3


def test_no_second_llvm_in_the_test_process():
    """After the Mitsuba tests (alphabetically earlier) this process must not hold Dr.Jit's
    libLLVM: beside XLA's, it made XLA's CPU compiler segfault in later tests."""
    import importlib.util

    import pytest

    if importlib.util.find_spec("mitsuba") is None:
        pytest.skip("mitsuba is not installed")
    import make_mitsuba_targets

    make_mitsuba_targets._mitsuba()
    with open("/proc/self/maps") as f:
        libs = sorted({ln.split()[-1] for ln in f if "libLLVM" in ln})
    assert not libs, f"libLLVM loaded in the test process: {libs}"


def test_coverage_quick(tmp_path, capsys):
    """experiments/coverage.py on the numpy target (two encodings, two draws each): the
    rows and the tables are written, every row judged."""
    import importlib.util
    import json
    import pathlib

    # by path: the name is also coverage.py's (pytest-cov imports that one first)
    path = pathlib.Path(__file__).parents[1] / "experiments" / "coverage.py"
    spec = importlib.util.spec_from_file_location("experiments_coverage", path)
    coverage = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(coverage)
    assert coverage.main(["--quick", "--targets", "numpy", "--encodings", "exr,png",
                          "--out-dir", str(tmp_path)]) == 0
    rows = [json.loads(line) for line in (tmp_path / "coverage-rows.jsonl").open()]
    assert len(rows) == 4 and {r["encoding"] for r in rows} == {"exr", "png"}
    assert all(isinstance(r["silent"], bool) and r["truth"]["z"] for r in rows)
    text = (tmp_path / "coverage.md").read_text()
    assert "## Against the truth" in text and "| numpy | exr |" in text
