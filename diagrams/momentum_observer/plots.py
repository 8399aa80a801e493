"""The study's plots: estimates against the true external torque, the adaptive gains at work and
the σ_ref sweep."""

from __future__ import annotations

import numpy as np

from diagrams._common import new_figure

from .scenario import NUM_DOF
from .study import LABELS, sweep_name


def plot_estimates(val, title):
    """Per joint: the true ``tau_ext`` and every observer's estimate (the sweep's observers left out)."""
    fig, axes = new_figure(NUM_DOF, 1, figsize=(10, 1.7 * NUM_DOF), sharex=True)
    t, tau_ext = val.measured["t"], val.measured["tau_ext"]
    for j in range(NUM_DOF):
        ax = axes[j, 0]
        ax.plot(t, tau_ext[:, j], "k", lw=2.0, label="true τ_ext")
        for name, est in val.estimates.items():
            if name in LABELS and name != "lgp_median_gain":  # the sweep's observers: their own plot
                ax.plot(t[:len(est)], est[:, j], lw=0.8, label=LABELS[name])
        ax.set_ylabel(f"joint {j + 1}\n(N m)")
    axes[0, 0].set_title(title)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("t (s)")
    return fig


def plot_gains(val, title, joints=(1, 2, 7)):
    """The adaptive observer at work: the true contacts against the test's verdict (top), and the
    gain in use on a few joints, Σ-adaptive against the median-gain control (bottom)."""
    import matplotlib.ticker

    logs = val.logs
    if "gain" not in logs.get("lgp_adaptive", {}):
        return None
    fig, axes = new_figure(2, 1, figsize=(10, 5.2), sharex=True)
    t, tau_ext = val.measured["t"], val.measured["tau_ext"]
    tl, gain = logs["lgp_adaptive"]["gain"]
    ax = axes[0, 0]
    ax.plot(t, np.linalg.norm(tau_ext, axis=1), "k", lw=1.5, label="‖true τ_ext‖")
    top = max(1.0, float(np.linalg.norm(tau_ext, axis=1).max()))
    ax.set_ylim(0.0, 1.1 * top)
    if "contact" in logs["lgp_adaptive"]:
        ax.fill_between(tl, 0, top * logs["lgp_adaptive"]["contact"][1][0], step="post", color="C4",
                        alpha=0.25, label="contact test fired")
    ax.set_ylabel("N m")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=7)
    ax = axes[1, 0]
    control = logs.get("lgp_median_gain", {}).get("gain")
    for k, j in enumerate(joints):
        ax.semilogy(tl, gain[j - 1], color=f"C{k}", lw=0.9, label=f"Σ-adaptive, joint {j}")
        if control is not None:
            ax.semilogy(control[0], control[1][j - 1], color=f"C{k}", lw=0.9, ls="--", label=f"control, joint {j}")
    ticks = [v for v in (1, 2, 5, 10, 20, 50, 100, 200) if v <= 1.5 * max(np.max(gain), 1.0)]
    ax.set_yticks(ticks, [f"{v:g}" for v in ticks])
    ax.yaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    ax.set_ylabel("gain K_O,jj (1/s)")
    ax.set_xlabel("t (s)")
    ax.legend(loc="lower right", fontsize=7, ncol=len(joints))
    return fig


def plot_sweep(figures, sweep):
    """Estimation-error std against ``reference_std`` (both scenarios), static L-GP as reference."""
    import matplotlib.ticker

    fig, axes = new_figure(1, 2, figsize=(11.5, 3.8))
    values = np.asarray(sorted(sweep), dtype=float)
    for ax, suffix, title in ((axes[0, 0], "", "τ_ext = 0"), (axes[0, 1], "_ext", "contact pulses")):
        ax.semilogx(values, [figures[f"std_{sweep_name(v)}{suffix}"] for v in values], "o-",
                    label="Σ-adaptive L-GP-MO")
        ax.set_xticks(values, [f"{v:g}" for v in values])
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ref = figures.get("adaptive_reference_std")
        if f"std_lgp_median_gain{suffix}" in figures and not isinstance(ref, str):
            ax.plot([ref], [figures[f"std_lgp_median_gain{suffix}"]], "s", color="C3", mfc="none",
                    label=f"{LABELS['lgp_median_gain']} (at σ_ref = {ref:g})")
        for name, style in (("lgp_static", "--"), ("parametric", ":"), ("exact", "-.")):
            if f"std_{name}{suffix}" in figures:
                ax.axhline(figures[f"std_{name}{suffix}"], ls=style, color="k", lw=1,
                           label=LABELS[name])
        ax.set_xlabel("σ_ref (N m)")
        ax.set_ylabel("std of r − τ_ext (N m)")
        ax.set_title(title)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Σ-adaptive gain K_0 (I + D⁻¹ Σ_τ D⁻¹)⁻¹, D = diag(σ_ref)"
                 + (f", {figures.get('adaptive_contact_gain', figures['observer_gain']):g} /s on a detected contact"
                    if figures.get("adaptive_contact_test") else ""), fontsize=10)
    return fig


def plot(results, figures, sweep=()):
    """``{file stem: figure}`` of the study: estimates and gains per validation, the sweep if run."""
    plots = {}
    for suffix, val in results.validations.items():
        name = "free motion (τ_ext = 0)" if not suffix else "contact pulses τ_ext(t)"
        plots[f"momentum_observer{suffix or '_free'}"] = plot_estimates(val, f"estimated vs true τ_ext: {name}")
        gains = plot_gains(val, f"Σ-adaptive L-GP-MO at work: {name}")
        if gains is not None:
            plots[f"momentum_observer_gain{suffix or '_free'}"] = gains
    if sweep:
        plots["momentum_observer_sweep"] = plot_sweep(figures, sweep)
    return plots
