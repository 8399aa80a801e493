"""Shared pytest set-up: float64 JAX everywhere, and the shared data set's location."""

import pathlib

import jax
import pytest

jax.config.update("jax_enable_x64", True)

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"


@pytest.fixture(scope="session")
def delan_path():
    path = SHARED / "data" / "delan_character.npz"
    if not path.exists():
        pytest.skip(f"shared data set not found at {path}")
    return path
