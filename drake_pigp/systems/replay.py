"""Replaying a measured record through observers, and calibrating an observer's contact test on one.

An observer of a real robot runs on logged signals: the measured state ``[q; v]`` and motor torque
``tau_m`` at the sample times. :func:`replay_observers` feeds such a record to any number of
systems with ``"state"`` and ``"tau"`` inputs (e.g. :class:`~drake_pigp.systems.MomentumObserver`)
through zero-order holds and integrates them with fixed-step RK2 at the sample time, so every
observer sees exactly the held samples (and a :class:`~drake_pigp.systems.evaluators.MemoizingEvaluator`
shared by them evaluates each held input once).

:func:`contact_free_residual_covariance` is the calibration of ``MomentumObserver``'s contact
test (seed 001, "L-GP-based Momentum Observers"): ``C_0``, the second moment of the static
observer's residual on a record without contact
(:func:`drake_pigp.models.observer_calibration.contact_free_second_moment`).
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource, VectorLogSink
from pydrake.trajectories import PiecewisePolynomial

from drake_pigp.models.observer_calibration import contact_free_second_moment

from .evaluators import MemoizingEvaluator
from .observers import MomentumObserver

__all__ = ["contact_free_residual_covariance", "replay_observers"]


def _record(t, state, tau):
    t = np.asarray(t, dtype=float)
    state = np.asarray(state, dtype=float)
    tau = np.asarray(tau, dtype=float)
    if t.ndim != 1 or t.size < 2 or not np.all(np.diff(t) > 0):
        raise ValueError(f"t: expected increasing sample times (K,), K >= 2, found shape {t.shape}")
    if state.ndim != 2 or state.shape[0] != t.size or tau.ndim != 2 or tau.shape[0] != t.size \
            or state.shape[1] != 2 * tau.shape[1]:
        raise ValueError(f"state, tau: expected shapes ({t.size}, 2N) and ({t.size}, N), "
                         f"found {state.shape} and {tau.shape}")
    return t, state, tau


def replay_observers(observers, t, state, tau, *, dt, log_periods=None, advance=None):
    """Run ``observers`` on a measured record; return the logs of their outputs.

    Args:
      observers: ``{name: system}``, each with vector input ports ``"state"`` (2N) and ``"tau"``
        (N); a system with ``set_initial_state(context, x0)`` is started at the first sample.
      t: (K,) sample times (s), increasing; ``state`` (K, 2N) ``[q; v]``; ``tau`` (K, N).
      dt: the fixed RK2 step (s), normally the sample time.
      log_periods: ``{name: {output port name: publish period (s)}}``; an observer not in it logs
        ``"tau_ext_estimate"`` every ``dt``.
      advance: ``advance(simulator, t_final)`` (default ``simulator.AdvanceTo(t_final)``), e.g.
        to report progress; the replay ends at ``t[-1]``.

    Returns:
      ``{name: {port: (sample_times (L,), data (size, L))}}``, copies of the ``VectorLog`` s.
    """
    t, state, tau = _record(t, state, tau)
    log_periods = log_periods or {}
    builder = DiagramBuilder()
    state_source = builder.AddSystem(TrajectorySource(PiecewisePolynomial.ZeroOrderHold(t, state.T)))
    tau_source = builder.AddSystem(TrajectorySource(PiecewisePolynomial.ZeroOrderHold(t, tau.T)))
    sinks = {}
    for name, observer in observers.items():
        builder.AddSystem(observer)
        builder.Connect(state_source.get_output_port(), observer.GetInputPort("state"))
        builder.Connect(tau_source.get_output_port(), observer.GetInputPort("tau"))
        for port_name, period in log_periods.get(name, {"tau_ext_estimate": dt}).items():
            port = observer.GetOutputPort(port_name)
            sink = builder.AddSystem(VectorLogSink(port.size(), publish_period=period))
            builder.Connect(port, sink.get_input_port())
            sinks[name, port_name] = sink
    simulator = Simulator(builder.Build())
    context = simulator.get_mutable_context()
    ResetIntegratorFromFlags(simulator, "runge_kutta2", float(dt))
    for observer in observers.values():
        if callable(getattr(observer, "set_initial_state", None)):
            observer.set_initial_state(observer.GetMyMutableContextFromRoot(context), state[0])
    simulator.Initialize()
    (advance or (lambda sim, t_final: sim.AdvanceTo(t_final)))(simulator, float(t[-1]))
    logs = {name: {} for name in observers}
    for (name, port_name), sink in sinks.items():
        log = sink.FindLog(context)
        logs[name][port_name] = (log.sample_times().copy(), log.data().copy())
    return logs


def contact_free_residual_covariance(model, t, state, tau, gain, *, dt, skip=1.0, advance=None):
    """``C_0`` of ``MomentumObserver``'s contact test from a record without contact (N m^2).

    Replays the record through a static ``MomentumObserver(model, gain)`` (:func:`replay_observers`)
    and returns :func:`~drake_pigp.models.observer_calibration.contact_free_second_moment` of its
    residual after ``skip`` s of start-up: ``diag(mean_t r_0,j^2)``. The record should be one the
    model was not fitted on.

    Args:
      model: the observer's model (protocol; evaluated through a :class:`MemoizingEvaluator`).
      t, state, tau: the record, as in :func:`replay_observers`.
      gain: ``K_0`` (1/s) of the static observer, as ``MomentumObserver``'s ``gain``.
      dt: the fixed RK2 step (s); skip: start-up (s); advance: as in :func:`replay_observers`.

    Returns:
      ``C_0`` (N, N), diagonal.
    """
    t, state, tau = _record(t, state, tau)
    observer = MomentumObserver(MemoizingEvaluator(model), gain)
    observer.set_name("contact_free_calibration")
    log = replay_observers({"static": observer}, t, state, tau, dt=dt, advance=advance)
    r = log["static"]["tau_ext_estimate"][1].T[:len(t)]
    return contact_free_second_moment(r, t[:len(r)], skip)
