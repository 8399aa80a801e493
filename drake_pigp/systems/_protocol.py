"""Helpers shared by the Drake systems: model resolution, gains, and the non-finite-input policy.

**State lives in the Context.** A system of this package keeps nothing between evaluations on the
Python object. Every value it remembers (a held output or input, a counter, a filter state, an
adaptive gain) is a discrete-state group of its Context of its own (one ``DeclareDiscreteState``
per quantity, its index kept under the quantity's name), written only by declared events. Two
contexts of one system are therefore independent, a rejected trial step of an error-controlled
integrator changes nothing, and a Monte-Carlo run that reuses a diagram gives the results of
freshly built ones.

**Non-finite-input policy** (every system of this package; the MPC reports it in its own
``MpcStatus`` layout, with the code ``NON_FINITE_INPUT`` and the count ``NON_FINITE_COUNT``). A
system never raises on a non-finite input (NaN or inf) during a simulation:

* it *holds* a value while an input it reads is non-finite: a controller its last finite output;
  a dynamics block its last finite input (its time derivatives are evaluated at it); an observer,
  which does both, its last finite output on its output port and its last finite inputs for its
  integration; a system updated periodically (an adaptive gain, a reference's data window) skips
  the update and keeps its state;
* what it holds lives in its Context, stored by a per-step discrete-update event
  (``DeclarePerStepDiscreteUpdateEvent``) at the start of every simulator step whose inputs are
  finite: the inputs themselves (one group per input port; a controller's held torque is its
  static law at them, i.e. its last finite output, so the event evaluates no model) and any
  output that also depends on the system's state (an observer's estimate). The held values are
  those at the start of the last such step (zero before the first one);
* the same event counts, in a discrete-state group ``nonfinite_count``, the steps that start with
  a non-finite input, and logs one warning per context;
* the ``"status"`` output port reads ``[nonfinite, count]``: ``status[0]`` is 1 while an input (or
  the model's result from finite inputs) is non-finite *now*, else 0; ``status[1]`` is the count.

Because only the per-step event writes, what an integrator's trial stages (accepted or rejected)
see is a function of the Context at the step start and of the stage's own inputs: the trajectory
does not depend on how the integrator chose its steps. The same handler is also a forced
discrete-update event, so ``system.ExecuteForcedEvents(context)`` latches the held values of a
context outside a ``Simulator`` (unit tests). A system built without memory on purpose
(``LagrangianGPDynamics(..., hold_nonfinite_input=False)``: Drake's ``Linearize``,
``LinearQuadraticRegulator`` and ``DirectCollocation`` take continuous-state-only systems) raises a
``ValueError`` naming the input instead.

A system declares the policy with :class:`NonFinitePolicy` (its watched inputs, whose last finite
values it stores, and its status port), plus :meth:`NonFinitePolicy.hold_law` for a static law of
the inputs (a controller's output) or :meth:`NonFinitePolicy.hold` for an output that also depends
on the system's state (an observer's estimate); see ``AugmentedPDController``.
"""

from __future__ import annotations

import functools
import logging
import math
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


class ModelTerms:
    """``(M^(q), C^(q, v) w, g^(q))`` of a model at one state, by the cheapest path it offers.

    A compiled L-GP's ``control_terms(q, v, w)`` gives all three from one kernel pass; a model with
    ``dynamics_terms(q, v) -> (M, C(q, v) v, g)`` gives ``M``, ``g`` and ``b(q, v + w)`` from one,
    plus one more bias term; otherwise three protocol calls. ``C(q, v) w`` is the polarization
    ``[b(q, v + w) - b(q, v - w)] / 4`` of the bias term ``b(q, v) = C(q, v) v`` (a Christoffel
    quadratic form, symmetric in its two slots), so no ``dM/dq`` tensor is formed. The methods are
    looked up once: this runs in every integrator step's controller callback.
    """

    def __init__(self, evaluator):
        self._evaluator = evaluator
        self._control_terms = getattr(evaluator, "control_terms", None)
        self._dynamics_terms = getattr(evaluator, "dynamics_terms", None)

    def __call__(self, q, v, w):
        if self._control_terms is not None:
            return self._control_terms(q, v, w)
        ev = self._evaluator
        if self._dynamics_terms is not None:
            M, b_plus, g = self._dynamics_terms(q, v + w)
            return M, 0.25 * (b_plus - ev.bias_term(q, v - w)), g
        return ev.mass_matrix(q), 0.25 * (ev.bias_term(q, v + w) - ev.bias_term(q, v - w)), ev.gravity(q)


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


_SMALL = 16  # up to this many entries a Python loop over math.isfinite beats the ufunc and its reduction


def all_finite(*arrays):
    """True when every entry of every array (float or ``AutoDiffXd``) is finite."""
    for a in arrays:  # (runs in every callback: no generator, no np.all wrapper)
        if type(a) is np.ndarray and a.ndim == 1 and a.dtype == np.float64 and a.size <= _SMALL:
            if not all(map(math.isfinite, a)):  # a port's value: a few entries
                return False
        elif not np.isfinite(_values(a)).all():
            return False
    return True


def _scalar(system):
    """``float`` or ``AutoDiffXd``: the scalar type of a ``LeafSystem_[T]``."""
    return AutoDiffXd if isinstance(system, LeafSystem_[AutoDiffXd]) else float


class HeldValue:
    """An output a system holds at its last finite value (module docstring): the observer's estimate.

    Made by :meth:`NonFinitePolicy.hold`. ``value(context)`` is ``calc(context, *inputs)`` (the
    values of its watched inputs) when those and the result are finite, else the value the
    per-step event stored at the start of the last step where they were. ``calc`` is a cache
    entry, so the output port, the status port and the event share one evaluation.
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
        inputs = [p.Eval(context) for p in self._inputs]
        if all_finite(*inputs):
            value = np.asarray(self._calc(context, *inputs)).reshape(-1)
            if not all_finite(value):
                value = None
        abstract.set_value(value)

    def candidate(self, context):
        """``calc(context, *inputs)``, or None while a watched input or the result is non-finite."""
        return self._cache.Eval(context)

    def held(self, context):
        """The held value in ``context`` (the last finite one at a step start; zeros before)."""
        return context.get_discrete_state(self.index).CopyToVector()

    def value(self, context):
        """What the system outputs now: the candidate when finite, else the held value."""
        value = self.candidate(context)
        return self.held(context) if value is None else value


class HeldLaw:
    """A static law of the inputs (a controller's torque) held at its last finite output.

    Made by :meth:`NonFinitePolicy.hold_law`. ``value(context)`` is ``law(*inputs)`` at the live
    inputs while they and the result are finite; else ``law`` at the last finite inputs the
    per-step event stored, which *is* the last finite output of a static law (so the event stores
    inputs and evaluates no model); zeros before the first finite step or if that is not finite
    either. A cache entry.
    """

    def __init__(self, policy, name, size, law, checks_finite=False):
        self.name, self.size, self._law, self._policy = name, int(size), law, policy
        self._checks_finite = bool(checks_finite)
        system = policy._system
        self._cache = system.DeclareCacheEntry(
            f"{name} (value, holding)",
            ValueProducer(allocate=lambda: Value[object](None), calc=self._calc),
            policy.input_tickets())
        self.tickets = {self._cache.ticket()}

    def _checked_law(self, inputs):
        """``law(*inputs)`` (size,), or None where an input or the result is not finite."""
        if self._checks_finite:
            return self._law(*inputs)
        if not all_finite(*inputs):
            return None
        value = np.asarray(self._law(*inputs)).reshape(-1)
        return value if all_finite(value) else None

    def _calc(self, context, abstract):
        value = self._checked_law([p.Eval(context) for p in self._policy.inputs_ports])
        if value is not None:
            abstract.set_value((value, False))
            return
        value = np.zeros(self.size)  # before the first finite step, or if the law fails there too
        if self._policy.has_held_inputs(context):
            held = self._checked_law(self._policy.held_inputs(context))
            value = value if held is None else held
        abstract.set_value((value, True))

    def value(self, context):
        """The output now (module docstring)."""
        return self._cache.Eval(context)[0]

    def holding(self, context):
        """True while the output is held (a non-finite input or law result)."""
        return self._cache.Eval(context)[1]


class NonFinitePolicy:
    """The non-finite-input policy of one system (module docstring), declared in its constructor::

        self._policy = NonFinitePolicy(self, [state_port, desired_port, accel_port])
        self._tau = self._policy.hold_law("tau", n, self.control_law)   # then self._tau.value(context)
        self._policy.declare_status_port()

    Declares, as discrete-state groups, the last finite value of each watched input (one group
    per input, and a flag that they were stored; with ``hold_inputs``) and ``nonfinite_count``
    (one group), and the per-step (and forced)
    discrete-update event that stores them: at the start of a step whose watched inputs are all
    finite it stores them (and every :class:`HeldValue`), else it counts the step. A dynamics
    block evaluates its derivatives at :meth:`inputs`.
    """

    def __init__(self, system, inputs, *, hold_inputs=True):
        self._system = system
        self._name = type(system).__name__.split("_")[0]  # LagrangianGPDynamics_[T] -> LagrangianGPDynamics
        self.inputs_ports = tuple(inputs)
        self._held = []
        self._laws = []
        self._scalar = _scalar(system)
        self._one = np.array([self._scalar(1.0)], dtype=object) if self._scalar is not float else np.ones(1)
        self._input_indices = self._stored_index = None
        if hold_inputs:  # one group per watched input, and whether they were ever stored
            self._input_indices = [system.DeclareDiscreteState(p.size()) for p in self.inputs_ports]
            self._stored_index = system.DeclareDiscreteState(1)
        self.count_index = system.DeclareDiscreteState(1)
        system.DeclarePerStepDiscreteUpdateEvent(self._on_step)
        system.DeclareForcedDiscreteUpdateEvent(self._on_step)

    def input_tickets(self):
        """The dependency tickets of :meth:`inputs`: the watched inputs and their held values."""
        s = self._system
        tickets = {s.input_port_ticket(p.get_index()) for p in self.inputs_ports}
        held = (self._input_indices or []) + ([self._stored_index] if self._stored_index is not None else [])
        return tickets | {s.discrete_state_ticket(i) for i in held}

    def has_held_inputs(self, context):
        """True once the per-step event has stored finite inputs in ``context``."""
        return _values(context.get_discrete_state(self._stored_index).CopyToVector())[0] > 0.5

    def held_inputs(self, context):
        """The last finite values of the watched inputs stored in ``context`` (zeros before any)."""
        return [context.get_discrete_state(i).CopyToVector() for i in self._input_indices]

    def inputs(self, context):
        """The watched inputs' values: live while all are finite, else :meth:`held_inputs`."""
        live = [p.Eval(context) for p in self.inputs_ports]
        return live if all_finite(*live) else self.held_inputs(context)

    def hold(self, name, size, calc, *, inputs=None, prerequisites=()):
        """Declare an output held at its last finite value, stored by the per-step event:
        ``calc(context, *values) -> (size,)``, called with the values of ``inputs`` (default: all
        watched inputs) while they are finite; ``prerequisites``: further dependency tickets of
        ``calc`` (states, ...). Returns the :class:`HeldValue`."""
        held = HeldValue(self._system, name, size, calc,
                         self.inputs_ports if inputs is None else inputs, prerequisites)
        self._held.append(held)
        return held

    def hold_law(self, name, size, law, *, checks_finite=False):
        """Declare a static law ``law(*inputs) -> (size,)`` of the watched inputs held at its last
        finite output (needs ``hold_inputs``). ``checks_finite``: the law itself returns None when an
        input or its result is not finite (a compiled law that checks in the same call), so the
        policy skips its own checks. Returns the :class:`HeldLaw`."""
        held = HeldLaw(self, name, size, law, checks_finite)
        self._laws.append(held)
        return held

    def count(self, context):
        """The number of steps that started with a non-finite input, in ``context``."""
        return int(_values(context.get_discrete_state(self.count_index).CopyToVector())[0])

    def nonfinite_now(self, context):
        """True while a watched input, or a held quantity's result, is non-finite."""
        return (not all_finite(*(p.Eval(context) for p in self.inputs_ports))
                or any(h.candidate(context) is None for h in self._held)
                or any(law.holding(context) for law in self._laws))

    def declare_status_port(self, name="status"):
        """The ``"status"`` port ``[nonfinite_now, count]`` (direct feedthrough from the inputs)."""
        s = self._system
        tickets = self.input_tickets() | {s.discrete_state_ticket(self.count_index)}
        for held in self._held + self._laws:
            tickets |= held.tickets
        return s.DeclareVectorOutputPort(name, 2, self._calc_status, prerequisites_of_calc=tickets)

    def _calc_status(self, context, output):
        values = [1.0 if self.nonfinite_now(context) else 0.0, float(self.count(context))]
        output.SetFromVector(np.array([self._scalar(v) for v in values], dtype=object)
                             if self._scalar is not float else np.array(values))

    def _on_step(self, context, discrete_state):
        live = [p.Eval(context) for p in self.inputs_ports]
        bad = not all_finite(*live)
        if not bad and self._input_indices is not None:
            for index, value in zip(self._input_indices, live):
                discrete_state.get_mutable_vector(index).SetFromVector(value)
            discrete_state.get_mutable_vector(self._stored_index).SetFromVector(self._one)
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
                             "(reported on the 'status' port)", self._name,
                             float(_values(np.array([context.get_time()]))[0]))
            new = float(count + 1)
            discrete_state.get_mutable_vector(self.count_index).SetFromVector(
                np.array([self._scalar(new)], dtype=object) if self._scalar is not float else [new])
        return EventStatus.Succeeded()
