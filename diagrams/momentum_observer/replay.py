"""The observers of the study, replaying the measured records (:mod:`drake_pigp.systems.replay`)."""

from __future__ import annotations

import numpy as np

from diagrams._common import advance_with_progress, progress

from .scenario import NUM_DOF

#: The replay's fixed RK2 step and the sample time of the records (s).
DT = 1e-3
#: How often the adaptive observers update their gain (Hz), and log it.
GAIN_UPDATE_RATE = 100.0


def _shared_variance(evaluator, size=8):
    """``evaluator.torque_variance`` remembered for its last ``size`` distinct inputs (in place).

    Σ-adaptive observers of one model that differ only in ``σ_ref`` or the contact gain evaluate
    ``Σ_τ`` at the same inputs at every gain update (the static residual ``r_0``, hence the
    acceleration estimate and its filter, do not depend on the adaptive gain), so the tuning's grid
    costs one evaluation per filter time constant instead of one per grid point. Exact: a hit
    returns the array computed for identical input bytes."""
    variance = getattr(evaluator, "torque_variance", None)
    if variance is None:
        return evaluator
    memo = {}

    def torque_variance(q, v, vdot):
        arrays = [np.asarray(a, dtype=float) for a in (q, v, vdot)]
        key = b"".join(a.tobytes() for a in arrays)
        if key not in memo:
            if len(memo) >= size:
                memo.pop(next(iter(memo)))  # the oldest
            memo[key] = variance(q, v, vdot)
        return memo[key]

    evaluator.torque_variance = torque_variance
    return evaluator


def _advance(label):
    return lambda simulator, t_final: advance_with_progress(simulator, t_final, f"observers {label}")


def run_observers(models: dict, meas, gain, *, adaptive=None, label="", acceleration="residual", options=None):
    """One ``MomentumObserver`` per model, all replaying the measured ``[q; v]`` and ``tau_m``.

    ``adaptive``: ``{name: reference_std}`` of the observers with the Σ-adaptive gain; ``options``:
    ``{name: dict}`` of further ``MomentumObserver`` keywords (e.g. ``residual_covariance``). The
    L-GP observers (names ``lgp*``; a :class:`~drake_pigp.systems.evaluators.FrozenVariance` of an
    L-GP too) share one :class:`~drake_pigp.systems.evaluators.MemoizingEvaluator` per L-GP: at a
    given integrator stage they all ask for ``M^(q)``, ``g^(q)``, ``C^(q, v)`` at the same held
    inputs; and its ``Σ_τ`` at each gain update (:func:`_shared_variance`).

    Returns ``(estimates, observers, logs)``: ``{name: r (K, 7)}`` on the measurement times, the
    observers, and the replay's logs (:func:`~drake_pigp.systems.replay.replay_observers`; the
    adaptive observers also log ``"gain"`` and, with the contact test, ``"contact"`` every 10 ms).
    """
    from drake_pigp.systems import MomentumObserver
    from drake_pigp.systems.evaluators import FrozenVariance, MemoizingEvaluator
    from drake_pigp.systems.replay import replay_observers

    adaptive = adaptive or {}
    observers, periods, evaluators = {}, {}, {}
    for name, model in models.items():
        if isinstance(model, FrozenVariance):  # the same evaluations of the L-GP, a constant Σ_τ
            if id(model.model) not in evaluators:
                evaluators[id(model.model)] = _shared_variance(MemoizingEvaluator(model.model))
            model = FrozenVariance(evaluators[id(model.model)], model.variance)
        elif name.startswith("lgp"):
            if id(model) not in evaluators:
                evaluators[id(model)] = _shared_variance(MemoizingEvaluator(model))
            model = evaluators[id(model)]
        obs = MomentumObserver(model, gain, adaptive=name in adaptive, reference_std=adaptive.get(name, "auto"),
                               gain_update_period=1.0 / GAIN_UPDATE_RATE, acceleration=acceleration,
                               **(options or {}).get(name, {}))
        obs.set_name(f"observer_{name}")
        periods[name] = {"tau_ext_estimate": DT}
        if obs.adaptive:
            periods[name]["gain"] = 1.0 / GAIN_UPDATE_RATE
        if obs.residual_covariance is not None:
            periods[name]["contact"] = 1.0 / GAIN_UPDATE_RATE
        observers[name] = obs
    t = meas["t"]
    logs = replay_observers(observers, t, np.hstack([meas["q"], meas["v"]]), meas["tau_m"], dt=DT,
                            log_periods=periods, advance=_advance(label))
    estimates = {}
    for name in observers:
        r = logs[name]["tau_ext_estimate"][1].T
        estimates[name] = r[:min(len(t), r.shape[0])]
    return estimates, observers, logs


def observer_info(observers, logs, gain):
    """What the adaptive observers did, per observer (``adaptive*`` for ``lgp_adaptive*``):
    ``<key>_reference_std`` (N,) of ``lgp_adaptive``; ``<key>_free_gain_median`` (N,), the gain's
    median outside detected contacts (``K_0`` where there is no such sample);
    ``<key>_gain_ratio_median``, the median gain over ``K_0``; ``<key>_contact_fraction``, the
    share of time the contact test fired."""
    info = {}
    for name, obs in observers.items():
        key = name.replace("lgp_adaptive", "adaptive")
        if obs.adaptive and name == "lgp_adaptive":
            info["adaptive_reference_std"] = np.asarray(obs.reference_std, dtype=float)
        if obs.residual_covariance is not None:
            gains = logs[name]["gain"][1]
            free = logs[name]["contact"][1][0] < 0.5
            info[f"{key}_free_gain_median"] = (np.median(gains[:, free], axis=1) if free.any()
                                               else np.full(NUM_DOF, float(gain)))
    for name, obs in observers.items():
        key = name.replace("lgp_adaptive", "adaptive")
        if "gain" in logs[name]:
            info[f"{key}_gain_ratio_median"] = float(np.median(logs[name]["gain"][1]) / gain)
        if "contact" in logs[name]:
            info[f"{key}_contact_fraction"] = float(np.mean(logs[name]["contact"][1]))
    return info


def run_median_gain_control(lgp, meas, gain, free_gain, reference_std, options, *, label=""):
    """The control row ``lgp_median_gain``: the Σ-adaptive observer (same contact test, contact gain
    and gain law) with ``Σ_τ`` held at the constant ``Σ̄`` at which the gain law gives ``free_gain``
    (:func:`~drake_pigp.models.observer_calibration.variance_for_gain`), the Σ-adaptive observer's
    per-joint median gain outside detected contacts on the same record. The two rows differ only
    in whether the gain follows ``Σ_τ`` from state to state. Returns what :func:`run_observers` does."""
    from drake_pigp.models.observer_calibration import variance_for_gain
    from drake_pigp.systems.evaluators import FrozenVariance

    frozen = variance_for_gain(reference_std, gain, free_gain)
    return run_observers({"lgp_median_gain": FrozenVariance(lgp, frozen)}, meas, gain,
                         adaptive={"lgp_median_gain": reference_std},
                         options={"lgp_median_gain": options}, label=f"{label}, control")


def calibrate_contact_test(lgp, meas, gain, skip=1.0):
    """``C_0`` of the contact test from a contact-free record
    (:func:`~drake_pigp.systems.replay.contact_free_residual_covariance`)."""
    from drake_pigp.systems.replay import contact_free_residual_covariance

    progress("calibrating the contact test on a contact-free record ...")
    return contact_free_residual_covariance(lgp, meas["t"], np.hstack([meas["q"], meas["v"]]), meas["tau_m"],
                                            gain, dt=DT, skip=skip, advance=_advance("contact-free calibration"))
