"""Mitsuba 3 peer benchmark (experiments/peer_mitsuba.py): a tiny llvm_ad_rgb fit runs, returns
the documented keys and moves every parameter toward the truth.

Skipped (never failed) where Mitsuba or Dr.Jit's LLVM backend (libLLVM, e.g. Debian's
``libllvm19``) is missing, which is the case on a fresh CI machine."""

from __future__ import annotations

import json

import peer_mitsuba
import pytest

KEYS = ("variant", "mitsuba_version", "res", "spp", "iterations", "fit_s", "fit_s_after_warmup",
        "iter_ms_median", "render_fwd_ms", "render_fwd_bwd_ms", "true", "guess", "fitted",
        "err_phi_deg", "err_theta_deg", "err_intensity_rel", "differentiable_keys", "notes")


def test_quick_fit_moves_toward_the_truth():
    reason = peer_mitsuba.available()
    if reason is not None:
        pytest.skip(f"Mitsuba peer unavailable: {reason}")
    # In a child process: Dr.Jit's libLLVM next to XLA's in this one crashes XLA's compiler.
    r = peer_mitsuba.mitsuba_fit_in_child(quick=True)
    assert all(k in r for k in KEYS)
    json.dumps(r)  # JSON-serializable
    assert r["variant"] == "llvm_ad_rgb" and r["res"] == 32 and 1 <= r["iterations"] <= 30
    assert {"light.cutoff_angle", "light.beam_width"} <= set(r["differentiable_keys"])
    assert r["err_phi_deg"] < r["guess_err_phi_deg"]
    assert r["err_theta_deg"] < r["guess_err_theta_deg"]
    assert r["err_intensity_rel"] < r["guess_err_intensity_rel"]
