"""Helpers shared by the Drake systems: model resolution, gains, non-finite input handling."""

from __future__ import annotations

import logging

import numpy as np

_log = logging.getLogger("drake_pigp.systems")

_REQUIRED = ("mass_matrix", "bias_term", "gravity")


def resolve_model(model, required=_REQUIRED, compile=True):
    """Return ``(evaluator, num_dof)``: ``model.compile()`` when available, else the model itself.

    The evaluator is what runs inside Drake callbacks (NumPy, cheap). ``num_dof`` comes from
    ``model.num_dof`` (or the compiled evaluator's); otherwise it is probed from ``gravity``.
    """
    evaluator = model
    if compile and hasattr(model, "compile") and callable(model.compile):
        evaluator = model.compile()
    missing = [name for name in required if not callable(getattr(evaluator, name, None))]
    if missing:
        raise TypeError(f"model: expected the model protocol (methods {list(required)}), "
                        f"found {type(model).__name__} without {missing}")
    n = getattr(evaluator, "num_dof", None) or getattr(model, "num_dof", None)
    if n is None:
        raise TypeError(f"model: expected a `num_dof` attribute on {type(model).__name__}")
    return evaluator, int(n)


def gain_matrix(value, n, name):
    """A gain as an (n, n) matrix from a scalar, an (n,) diagonal or an (n, n) array."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(n)
    elif arr.shape == (n,):
        arr = np.diag(arr)
    elif arr.shape != (n, n):
        raise ValueError(f"{name}: expected a scalar, ({n},) or ({n}, {n}), found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, found {arr}")
    return arr


class NonFiniteGuard:
    """Counts non-finite inputs of a system and warns once (the system reports it on "status").

    The systems keep their last finite input/output on the Python object (not in the Context):
    a simulation goes on with held values instead of stopping. One system instance should
    therefore drive one simulation at a time.
    """

    def __init__(self, system_name):
        self.system_name = system_name
        self.count = 0

    def check(self, **arrays):
        bad = [name for name, a in arrays.items() if not np.all(np.isfinite(a))]
        if bad:
            if self.count == 0:
                _log.warning("%s: non-finite input on %s; holding the last finite output "
                             "(reported on the 'status' port)", self.system_name, bad)
            self.count += 1
            return False
        return True
