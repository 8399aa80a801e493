"""The closed-form two-link model (drake_pigp.models.two_link.TwoLinkModel) against Drake's
MultibodyPlant of the same arm (``MultibodyModel(make_two_link_plant(...))``): every protocol method
at random states and random physical parameters (hypothesis), to round-off."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drake_pigp.models.two_link import TwoLinkModel
from drake_pigp.plants import MultibodyModel, make_two_link_plant

TOL = 1e-12  # relative to each quantity's largest entry (Drake's recursive algorithms vs the closed form)

_pos = st.floats(0.2, 3.0)
_params = st.fixed_dictionaries({"masses": st.tuples(_pos, _pos), "lengths": st.tuples(_pos, _pos),
                                 "gravity": st.floats(0.0, 12.0),
                                 "damping": st.tuples(st.floats(0.0, 2.0), st.floats(0.0, 2.0))})


def _close(got, want):
    want = np.asarray(want)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL * max(np.abs(want).max(), 1.0))


@settings(max_examples=15, deadline=None)
@given(params=_params, seed=st.integers(0, 2 ** 31 - 1))
def test_every_method_equals_the_multibody_plant(params, seed):
    closed, drake = TwoLinkModel(**params), MultibodyModel(make_two_link_plant(**params))
    rng = np.random.default_rng(seed)
    q, v, w, a = (rng.uniform(-np.pi, np.pi, (6, 2)) for _ in range(4))
    for name in ("mass_matrix", "gravity", "potential_energy"):
        _close(getattr(closed, name)(q), getattr(drake, name)(q))
    for name in ("bias_term", "dissipation", "coriolis_matrix", "mass_matrix_derivative", "kinetic_energy"):
        _close(getattr(closed, name)(q, v), getattr(drake, name)(q, v))
    tau, cov = closed.inverse_dynamics(q, v, a)
    _close(tau, drake.inverse_dynamics(q, v, a)[0])
    np.testing.assert_array_equal(cov, 0.0)
    _close(closed.forward_dynamics(q, v, a), drake.forward_dynamics(q, v, a))
    # the one-pass terms at single states: C(q, v) w against Drake's Christoffel matrix times w
    compiled = drake.compile()
    for k in range(q.shape[0]):
        M, Cw, g = closed.control_terms(q[k], v[k], w[k])
        _close(M, drake.mass_matrix(q[k]))
        _close(Cw, drake.coriolis_matrix(q[k], v[k]) @ w[k])
        _close(g, drake.gravity(q[k]))
        for got, want in zip(closed.projector_terms(q[k], v[k], w[k], a[k], w[k]),
                             compiled.projector_terms(q[k], v[k], w[k], a[k], w[k])):
            _close(got, want)


def test_single_states_structure_and_errors():
    model = TwoLinkModel(masses=(1.5, 0.5), lengths=(1.5, 0.5), damping=(0.5, 1.5))
    q, v = np.array([0.4, -1.1]), np.array([0.7, 0.2])
    assert model.num_dof == 2
    compiled = model.compile()  # the trusted single-state form: the same values as the validated methods
    a, w = np.array([0.3, -0.9]), np.array([-0.2, 0.5])
    for name, args in (("mass_matrix", (q,)), ("bias_term", (q, v)), ("gravity", (q,)), ("dissipation", (q, v)),
                       ("coriolis_matrix", (q, v)), ("mass_matrix_derivative", (q, v)),
                       ("potential_energy", (q,)), ("kinetic_energy", (q, v)), ("forward_dynamics", (q, v, a)),
                       ("control_terms", (q, v, w)), ("inverse_dynamics", (q, v, a))):
        got, want = getattr(compiled, name)(*args), getattr(model, name)(*args)
        for g, e in zip(got, want) if isinstance(want, tuple) else [(got, want)]:
            np.testing.assert_allclose(g, e, rtol=0, atol=1e-15)
    assert compiled.num_dof == 2 and compiled.closed_form is model.closed_form
    M = model.mass_matrix(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.all(np.linalg.eigvalsh(M) > 0)
    S = model.mass_matrix_derivative(q, v) - 2 * model.coriolis_matrix(q, v)
    np.testing.assert_allclose(S, -S.T, atol=1e-15)  # dM/dt - 2C skew-symmetric
    _close(model.potential_energy(np.zeros(2)), -10.0 * (1.5 * 0.75 + 0.5 * 1.5 + 0.5 * 0.25))  # hanging
    kind, constants = model.closed_form
    assert kind == "two_link" and constants.shape == (7,)
    with pytest.raises(ValueError, match="masses"):
        TwoLinkModel(masses=(1.0, -1.0))
    with pytest.raises(ValueError, match="q: expected shape"):
        model.gravity(np.zeros(3))
    with pytest.raises(ValueError, match="v: expected finite"):
        model.bias_term(q, np.array([np.nan, 0.0]))
