"""Helpers shared by the Drake systems: model resolution, gains, and the non-finite-input policy.

**State lives in the Context.** A system of this package keeps nothing between evaluations on the
Python object. Every value it remembers (a held output or input, a counter, a filter state, an
adaptive gain) is a named discrete-state group of its Context (one ``DeclareDiscreteState`` per
quantity), written only by declared events. Two contexts of one system are therefore independent,
a rejected trial step of an error-controlled integrator changes nothing, and a Monte-Carlo run
that reuses a diagram gives the results of freshly built ones.

**Non-finite-input policy** (every system of this package; the MPC reports it in its own
``MpcStatus`` layout). A system never raises on a non-finite input (NaN or inf) during a
simulation:

* it *holds* a value while an input it reads is non-finite: a controller or an observer its last
  finite output, a dynamics block its last finite input (its time derivatives are evaluated at it);
* the held value is a discrete-state group of its Context, refreshed by a per-step discrete-update
  event (``DeclarePerStepDiscreteUpdateEvent``) at the start of every simulator step whose inputs
  are finite: it is the value at the start of the last such step (zero before the first one);
* the same event counts, in a discrete-state group ``nonfinite_count``, the steps that start with a
  non-finite input (or whose model output is non-finite), and logs one warning per context;
* the ``"status"`` output port reads ``[nonfinite, count]``: ``status[0]`` is 1 while an input (or
  the model's result) is non-finite *now*, else 0; ``status[1]`` is the count.

Because only the per-step event writes, what an integrator's trial stages (accepted or rejected)
see is a function of the Context at the step start and of the stage's own inputs: the trajectory
does not depend on how the integrator chose its steps. Periodic updates of a system (an adaptive
gain) are skipped while their inputs are non-finite. The same handler is also a forced
discrete-update event, so ``system.ExecuteForcedEvents(context)`` latches the held values of a
context outside a ``Simulator`` (unit tests). A system built without memory on purpose
(``LagrangianGPDynamics(..., hold_nonfinite_input=False)``: Drake's ``Linearize``,
``LinearQuadraticRegulator`` and ``DirectCollocation`` take continuous-state-only systems) raises a
``ValueError`` naming the input instead.

A system declares the policy with :class:`NonFinitePolicy` (its watched inputs, its status port)
and one :meth:`NonFinitePolicy.hold` per held quantity; see ``AugmentedPDController``.
"""

from __future__ import annotations

import functools
import logging
import warnings

import numpy as np
from pydrake.autodiffutils import AutoDiffXd, ExtractValue
from pydrake.common.value import Value
from pydrake.systems.framework import EventStatus, LeafSystem_, ValueProducer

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


def renamed_keywords(**old_to_new):
    """Decorator: accept the deprecated keyword names ``old=new`` of a public method (with a
    ``DeprecationWarning``), e.g. ``@renamed_keywords(qdd_d="vdot_d")``."""

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            for old, new in old_to_new.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{fn.__name__}: got both {old!r} (deprecated) and {new!r}")
                    warnings.warn(f"{fn.__name__}: the keyword {old!r} is deprecated, use {new!r}",
                                  DeprecationWarning, stacklevel=2)
                    kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return wrapper

    return decorate


def _values(a):
    """The float values of an array that may hold ``AutoDiffXd`` entries."""
    a = np.asarray(a)
    return ExtractValue(a).reshape(a.shape) if a.dtype == object else a


def all_finite(*arrays):
    """True when every entry of every array (float or ``AutoDiffXd``) is finite."""
    return all(np.all(np.isfinite(_values(a))) for a in arrays)


def _scalar(system):
    """``float`` or ``AutoDiffXd``: the scalar type of a ``LeafSystem_[T]``."""
    return AutoDiffXd if isinstance(system, LeafSystem_[AutoDiffXd]) else float


class HeldValue:
    """One quantity a system holds under the non-finite-input policy (module docstring).

    Made by :meth:`NonFinitePolicy.hold`. ``value(context)`` is ``calc(context)`` when its watched
    inputs and the result are finite, else the held value of ``context``. ``calc`` runs once per
    change of its prerequisites (a cache entry), so the output port, the status port and the
    per-step event share one evaluation.
    """

    def __init__(self, system, name, size, calc, inputs, prerequisites):
        self.name, self.size = name, int(size)
        self._calc, self._inputs = calc, tuple(inputs)
        self.index = system.DeclareDiscreteState(self.size)  # the held value, zeros at the start
        tickets = {system.input_port_ticket(p.get_index()) for p in self._inputs} | set(prerequisites)
        self._cache = system.DeclareCacheEntry(
            f"{name} (None while non-finite)",
            ValueProducer(allocate=lambda: Value[object](None), calc=self._calc_candidate),
            tickets or {system.nothing_ticket()})
        self.tickets = {self._cache.ticket(), system.discrete_state_ticket(self.index)}

    def _calc_candidate(self, context, abstract):
        value = None
        if all_finite(*(p.Eval(context) for p in self._inputs)):
            value = np.asarray(self._calc(context)).reshape(-1)
            if value.shape != (self.size,):
                raise ValueError(f"{self.name}: expected {self.size} values, found shape {value.shape}")
            if not all_finite(value):
                value = None
        abstract.set_value(value)

    def candidate(self, context):
        """``calc(context)``, or None while a watched input or the result is non-finite."""
        return self._cache.Eval(context)

    def held(self, context):
        """The held value in ``context`` (the last finite one at a step start; zeros before)."""
        return context.get_discrete_state(self.index).get_value()

    def value(self, context):
        """What the system uses now: the candidate when finite, else the held value."""
        value = self.candidate(context)
        return self.held(context) if value is None else value


class NonFinitePolicy:
    """The non-finite-input policy of one system (module docstring), declared in its constructor::

        self._policy = NonFinitePolicy(self, inputs=[state_port, desired_port])
        self._tau = self._policy.hold("tau", n, self._law)   # then self._tau.value(context)
        self._policy.declare_status_port()

    Declares the discrete-state group ``nonfinite_count`` and the per-step (and forced)
    discrete-update event that refreshes every :class:`HeldValue` and counts the steps with a
    non-finite input.
    """

    def __init__(self, system, inputs):
        self._system = system
        self._name = type(system).__name__
        self._inputs = tuple(inputs)
        self._held = []
        self._scalar = _scalar(system)
        self.count_index = system.DeclareDiscreteState(1)
        system.DeclarePerStepDiscreteUpdateEvent(self._on_step)
        system.DeclareForcedDiscreteUpdateEvent(self._on_step)

    def hold(self, name, size, calc, *, inputs=None, prerequisites=()):
        """Declare a held quantity: ``calc(context) -> (size,)``, evaluated only while ``inputs``
        (default: all watched inputs) are finite; ``prerequisites``: further dependency tickets
        of ``calc`` (states, ...). Returns the :class:`HeldValue`."""
        held = HeldValue(self._system, name, size, calc,
                         self._inputs if inputs is None else inputs, prerequisites)
        self._held.append(held)
        return held

    def count(self, context):
        """The number of steps that started with a non-finite input, in ``context``."""
        return int(_values(context.get_discrete_state(self.count_index).get_value())[0])

    def nonfinite_now(self, context):
        """True while a watched input, or a held quantity's result, is non-finite."""
        return (not all_finite(*(p.Eval(context) for p in self._inputs))
                or any(h.candidate(context) is None for h in self._held))

    def declare_status_port(self, name="status"):
        """The ``"status"`` port ``[nonfinite_now, count]`` (direct feedthrough from the inputs)."""
        s = self._system
        tickets = {s.input_port_ticket(p.get_index()) for p in self._inputs}
        tickets |= {h._cache.ticket() for h in self._held}
        tickets.add(s.discrete_state_ticket(self.count_index))
        return s.DeclareVectorOutputPort(name, 2, self._calc_status, prerequisites_of_calc=tickets)

    def _calc_status(self, context, output):
        values = [1.0 if self.nonfinite_now(context) else 0.0, float(self.count(context))]
        output.SetFromVector(np.array([self._scalar(v) for v in values], dtype=object)
                             if self._scalar is not float else np.array(values))

    def _on_step(self, context, discrete_state):
        bad = not all_finite(*(p.Eval(context) for p in self._inputs))
        for held in self._held:
            value = held.candidate(context)
            if value is None:
                bad = True
            else:
                discrete_state.get_mutable_vector(held.index).SetFromVector(value)
        if bad:
            count = self.count(context)
            if count == 0:
                _log.warning("%s: non-finite input at t = %g s; holding the last finite values "
                             "(reported on the 'status' port)", self._name, float(_values(np.array([context.get_time()]))[0]))
            new = float(count + 1)
            discrete_state.get_mutable_vector(self.count_index).SetFromVector(
                np.array([self._scalar(new)], dtype=object) if self._scalar is not float else [new])
        return EventStatus.Succeeded()
