"""Model wrappers for the evaluators that run inside Drake callbacks (NumPy, no Drake).

* :class:`MemoizingEvaluator` -- a model's compiled evaluator that remembers, per method, the
  last input and its result: several systems that evaluate one model at the same inputs (e.g.
  observers replaying one measured record) pay for one evaluation.
* :class:`FrozenVariance` -- a model whose ``torque_variance`` is a given constant: a
  Σ-adaptive ``MomentumObserver`` on it keeps its gain law and contact test but its gain no
  longer follows the state (the control experiment of seed 001's "L-GP-based Momentum
  Observers").

Both are pure functions of their inputs: the memo is a cache of a deterministic function, not
state, so Drake's rule (what a system remembers lives in its Context) is kept.
"""

from __future__ import annotations

import numpy as np

__all__ = ["FrozenVariance", "MemoizingEvaluator"]


class MemoizingEvaluator:
    """``model.compile()`` (or ``model``) with each protocol method memoized on its last input.

    The methods in :attr:`MEMOIZED` that the evaluator has are wrapped: a call with exactly the
    same input arrays (same shapes, same bytes) as that method's previous call returns the
    previous result without evaluating, any other call evaluates and becomes the remembered one.
    A fixed-step replay of zero-order-held measurements evaluates a system several times per
    sample at identical inputs (RK2: twice), and observers of one model share the evaluations,
    so this is exact and saves most of the calls. A hit returns the *same* array object: do not
    modify results in place.

    ``inverse_dynamics`` and ``torque_prior_variance`` are the evaluator's, ``torque_variance``
    the evaluator's or else the model's, ``training_inputs()`` the model's, each not memoized and
    present only where the wrapped object has it.

    Args:
      model: a model of the protocol; compiled with ``model.compile()`` when it has one.
    """

    #: The protocol methods that are memoized.
    MEMOIZED = ("mass_matrix", "bias_term", "gravity", "coriolis_matrix", "dissipation", "forward_dynamics")

    def __init__(self, model):
        compile_model = getattr(model, "compile", None)
        self.model = model
        self.evaluator = compile_model() if callable(compile_model) else model
        num_dof = getattr(self.evaluator, "num_dof", None) or getattr(model, "num_dof", None)
        if num_dof is None:
            raise TypeError(f"model: expected a `num_dof` attribute on {type(model).__name__}")
        self.num_dof = int(num_dof)
        self._memo = {}
        for name in self.MEMOIZED:
            fn = getattr(self.evaluator, name, None)
            if callable(fn):
                setattr(self, name, self._memoized(name, fn))
        for name in ("inverse_dynamics", "torque_prior_variance"):
            fn = getattr(self.evaluator, name, None)
            if callable(fn):
                setattr(self, name, fn)
        variance = getattr(self.evaluator, "torque_variance", None) or getattr(model, "torque_variance", None)
        if callable(variance):
            self.torque_variance = lambda q, v, vdot: np.asarray(variance(q, v, vdot))
        if callable(getattr(model, "training_inputs", None)):
            self.training_inputs = model.training_inputs

    def _memoized(self, name, fn):
        memo = self._memo

        def method(*args):
            arrays = [np.asarray(a, dtype=float) for a in args]
            key = (tuple(a.shape for a in arrays), b"".join(a.tobytes() for a in arrays))
            hit = memo.get(name)
            if hit is not None and hit[0] == key:
                return hit[1]
            out = fn(*args)
            memo[name] = (key, out)
            return out

        method.__name__ = name
        method.__doc__ = f"``{name}`` of the evaluator, memoized on its last input."
        return method

    def __repr__(self):
        return f"MemoizingEvaluator({self.model!r})"


class FrozenVariance:
    """``model`` with ``torque_variance(q, v, vdot) = variance``, a constant (N, N) matrix.

    Every other attribute is the model's (``inverse_dynamics`` returns the model's torque with
    the constant covariance). ``compile()`` compiles the model (if it compiles) and keeps the
    constant.

    Args:
      model: a model of the protocol.
      variance: ``Σ̄`` (N m^2): (N, N) symmetric positive semidefinite, or (N,) variances.
    """

    def __init__(self, model, variance):
        n = int(model.num_dof)
        sigma = np.asarray(variance, dtype=float)
        if sigma.shape == (n,):
            sigma = np.diag(sigma)
        if sigma.shape != (n, n) or not np.all(np.isfinite(sigma)) or not np.allclose(sigma, sigma.T) \
                or np.linalg.eigvalsh(sigma).min() < -1e-12 * max(1.0, np.abs(sigma).max()):
            raise ValueError(f"variance: expected a symmetric positive semidefinite ({n}, {n}) matrix or ({n},) "
                             f"variances (N m^2), found {np.asarray(variance)!r}")
        self.model = model
        self.variance = sigma
        self.num_dof = n

    def __getattr__(self, name):
        if name in ("model", "variance", "num_dof"):  # not set yet (copy, unpickling)
            raise AttributeError(name)
        return getattr(self.model, name)

    def torque_variance(self, q, v, vdot):
        """The constant ``Σ̄`` (N, N), whatever the state."""
        return self.variance

    def inverse_dynamics(self, q, v, vdot):
        """The model's torque and the constant covariance ``Σ̄``."""
        tau, _ = self.model.inverse_dynamics(q, v, vdot)
        return tau, self.variance

    def compile(self):
        """The compiled model (if it compiles) with the same constant ``Σ̄``."""
        compile_model = getattr(self.model, "compile", None)
        return FrozenVariance(compile_model(), self.variance) if callable(compile_model) else self

    def __repr__(self):
        return f"FrozenVariance({self.model!r})"
