"""Validation of per-joint plant parameters (shared by the plant builders)."""

import numpy as np


def per_joint(value, name, num_joints, default=None):
    """``value`` as a finite float array of shape (num_joints,); a scalar is repeated.

    ``None`` gives ``default`` repeated. Raises ``ValueError`` naming ``name``, the expected
    shape and what was found.
    """
    if value is None:
        value = default
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = np.full(num_joints, float(arr))
    if arr.shape != (num_joints,):
        raise ValueError(f"{name}: expected a scalar or shape ({num_joints},), found shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite values, found {arr}")
    return arr
