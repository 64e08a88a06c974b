"""Regenerate tests/data/golden_*.npy (run by hand after a deliberate change of output:
``python tests/make_golden.py``; review the diff of the test before committing)."""

import os

import numpy as np
from test_golden import CASES, golden_image  # tests/ is the script's folder: on sys.path

if __name__ == "__main__":
    for name in CASES:
        path = os.path.join(os.path.dirname(__file__), "data", f"golden_{name}.npy")
        np.save(path, golden_image(name).astype(np.float32))
        print("wrote", path)
