"""Shared pytest set-up: float64 JAX everywhere, and the shared data set's location.

OpenBLAS's thread pool is pinned to one thread before NumPy loads: on a loaded 2-core machine
its spinning threads made small GP solves ~75x slower (100 ms against 1.3 ms per likelihood
gradient, measured by the reference-generator work). It changes speed only, never results.
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pathlib  # noqa: E402

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def delan_path():
    path = SHARED / "data" / "delan_character.npz"
    if not path.exists():
        pytest.skip(f"shared data set not found at {path}")
    return path
