"""``drake_pigp.systems.evaluators``: the memoizing evaluator and the frozen-variance wrapper."""

import numpy as np
import pytest

from drake_pigp.systems.evaluators import FrozenVariance, MemoizingEvaluator


class CountingModel:
    """A small model of the protocol that counts its calls (its ``compile`` returns itself)."""

    num_dof = 2

    def __init__(self):
        self.calls = {}
        self.compiled = 0

    def _count(self, name):
        self.calls[name] = self.calls.get(name, 0) + 1

    def compile(self):
        self.compiled += 1
        return self

    def mass_matrix(self, q):
        self._count("mass_matrix")
        return np.array([[2.0 + np.cos(q[1]), 0.1], [0.1, 1.0]])

    def gravity(self, q):
        self._count("gravity")
        return np.array([np.sin(q[0]), 0.5 * q[1]])

    def coriolis_matrix(self, q, v):
        self._count("coriolis_matrix")
        return np.array([[0.0, -np.sin(q[1]) * v[1]], [np.sin(q[1]) * v[0], 0.0]])

    def forward_dynamics(self, q, v, tau):
        self._count("forward_dynamics")
        return np.linalg.solve(self.mass_matrix(q), tau - self.gravity(q))

    def inverse_dynamics(self, q, v, vdot):
        self._count("inverse_dynamics")
        return self.mass_matrix(q) @ vdot + self.gravity(q), np.zeros((2, 2))

    def torque_variance(self, q, v, vdot):
        self._count("torque_variance")
        return np.diag([q[0] ** 2, v[1] ** 2])

    def training_inputs(self):
        return np.zeros((3, 2)), np.ones((3, 2)), np.full((3, 2), 2.0)


def test_memoizing_evaluator_returns_the_models_values_and_calls_it_once_per_new_input():
    model, reference = CountingModel(), CountingModel()
    ev = MemoizingEvaluator(model)
    assert model.compiled == 1 and ev.evaluator is model and ev.num_dof == 2
    rng = np.random.default_rng(0)
    inputs = [rng.standard_normal(2) for _ in range(3)]
    # each input asked three times in a row (RK2 stages, several observers), then the first again
    sequence = [x for x in inputs for _ in range(3)] + [inputs[0]]
    for q in sequence:
        v = 2.0 * q
        np.testing.assert_array_equal(ev.mass_matrix(q), reference.mass_matrix(q))
        np.testing.assert_array_equal(ev.gravity(q), reference.gravity(q))
        np.testing.assert_array_equal(ev.coriolis_matrix(q, v), reference.coriolis_matrix(q, v))
    # one evaluation per change of input: 3 distinct runs + the return to the first
    assert model.calls == {"mass_matrix": 4, "gravity": 4, "coriolis_matrix": 4}
    # a changed second argument is a new input
    q = inputs[0]
    ev.coriolis_matrix(q, q)
    ev.coriolis_matrix(q, q + 1e-16 + 1e-12)
    assert model.calls["coriolis_matrix"] == 6


def test_memoizing_evaluator_passes_the_rest_through_unmemoized():
    model = CountingModel()
    ev = MemoizingEvaluator(model)
    q, v, vdot = np.array([0.2, -0.1]), np.array([0.3, 0.4]), np.array([1.0, 2.0])
    for _ in range(2):
        np.testing.assert_array_equal(ev.torque_variance(q, v, vdot), model.torque_variance(q, v, vdot))
        tau, _ = ev.inverse_dynamics(q, v, vdot)
    assert model.calls["torque_variance"] == 4 and model.calls["inverse_dynamics"] == 2  # 2 + the 2 references
    for a, b in zip(ev.training_inputs(), model.training_inputs()):
        np.testing.assert_array_equal(a, b)
    # methods the model lacks are absent, so a system sees the model's protocol
    assert not hasattr(ev, "bias_term") and not hasattr(ev, "dissipation") and not hasattr(ev, "compile")
    with pytest.raises(TypeError, match="num_dof"):
        MemoizingEvaluator(object())


def test_frozen_variance_is_constant_and_keeps_the_model():
    model = CountingModel()
    frozen = FrozenVariance(model, [0.01, 0.04])
    q, v, vdot = np.array([0.2, -0.1]), np.array([0.3, 0.4]), np.array([1.0, 2.0])
    np.testing.assert_array_equal(frozen.torque_variance(q, v, vdot), np.diag([0.01, 0.04]))
    np.testing.assert_array_equal(frozen.torque_variance(2 * q, v, vdot), np.diag([0.01, 0.04]))
    np.testing.assert_array_equal(frozen.mass_matrix(q), model.mass_matrix(q))
    tau, cov = frozen.inverse_dynamics(q, v, vdot)
    np.testing.assert_array_equal(tau, model.inverse_dynamics(q, v, vdot)[0])
    np.testing.assert_array_equal(cov, np.diag([0.01, 0.04]))
    compiled = frozen.compile()
    assert isinstance(compiled, FrozenVariance) and compiled.model is model
    np.testing.assert_array_equal(compiled.torque_variance(q, v, vdot), np.diag([0.01, 0.04]))
    # on a model that does not compile (a memoizing evaluator), compile() is the wrapper itself
    on_memo = FrozenVariance(MemoizingEvaluator(model), np.zeros((2, 2)))
    assert on_memo.compile() is on_memo
    with pytest.raises(ValueError, match="variance"):
        FrozenVariance(model, [[1.0, 2.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="variance"):
        FrozenVariance(model, [-1.0, 1.0])
