"""DeLaN faithfulness check and L-GP comparison on DeLaN's own character data set.

    python -m benchmarks.delan_compare --out out/        # full run (DeLaN's 5000 epochs, seeds 1-3, 3 noise levels)
    python -m benchmarks.delan_compare --quick           # reduced run (smoke test, seconds)

Protocol (DeLaN's ``jax_example_DeLaN.py``): train on the 17 characters other than ``e, q, v`` (2459
samples), test on ``e, q, v`` (454 samples). Every model sees exactly the same training samples. Torque
noise ``σ_j = s · std(τ_j)`` (``s`` = 1 % and 10 % of the training torque std of joint ``j``, seeded, one
draw per level shared by all models) is added to the TRAINING torques only; the test torques are the
noise-free ones. Nothing is tuned: DeLaN runs its published configuration
(:data:`drake_pigp.models.delan.DELAN_DEFAULTS`); its reported seeds are 1, 2, 3 (seed 0 is the one a
tuning run would use). The L-GP's hyperparameters are trained on a seeded subsample
(``--lgp-max-fit-samples``) and it is then conditioned on all 2459 training samples.

Figures (one flat JSON object in ``DIR/delan_compare.json``; RMS = per-element test torque RMS, N·m):

* ``delan_char_test_rms`` (mean over the reported seeds), ``delan_char_test_rms_std``,
  ``delan_char_test_rms_seed<k>``, ``delan_char_fit_s`` (mean wall time of one training run),
  ``delan_reference_rms`` = 0.0033 and its range ``delan_reference_rms_low/high`` = 0.0026/0.0044
  (DeLaN's stored 10-seed results), ``delan_in_reference_range``;
* ``lgp_char_test_rms``, ``lgp_char_fit_s``, ``lgp_char_coverage95`` (test torques inside the L-GP's
  95 % interval of the noise-free torque), ``lgp_fit_subsample``;
* the same RMS figures with the suffixes ``_noise01`` and ``_noise10``;
* with ``--ensemble``: ``ensemble_char_test_rms``, ``ensemble_char_coverage95`` (test torques inside
  the 5-member DeLaN ensemble's 95 % interval), ``ensemble_char_mean_halfwidth95``, ``ensemble_char_fit_s``
  (all members), noise 0;
* extras: ``mlp_char_test_rms*`` and ``gp_char_test_rms*`` (black-box MLP and independent SE GPs),
  ``*_char_mass_rms`` and ``*_char_gravity_rms`` (against the data set's ``M(q)`` and ``g(q)``, noise 0).
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from drake_pigp.data import load_delan_character
from drake_pigp.models import LagrangianGP
from drake_pigp.models.baselines import BlackBoxGP, MLPInverseDynamics
from drake_pigp.models.delan import DELAN_DEFAULTS, DeepLagrangianNetwork, DelanEnsemble

DELAN_PATH = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "delan_character.npz"
DELAN_REFERENCE_RMS = (0.0033, 0.0026, 0.0044)  # structured DeLaN, stored 10-seed results: mean, min, max
NOISE_LEVELS = {"": 0.0, "_noise01": 0.01, "_noise10": 0.10}
NOISE_SEED = 20190501  # one draw per level, shared by every model
LGP_OPTIONS = {"restarts": 2, "maxiter": 150, "max_fit_samples": 250, "equilibrium": False}

FULL = {"every": 1, "seeds": (1, 2, 3), "delan_epochs": DELAN_DEFAULTS["epochs"], "mlp_epochs": 5000,
        "lgp": LGP_OPTIONS, "gp": {"restarts": 2, "max_fit_samples": 500, "maxiter": 200}}
QUICK = {"every": 10, "seeds": (1,), "delan_epochs": 20, "mlp_epochs": 20,
         "lgp": {"restarts": 1, "maxiter": 10, "max_fit_samples": 30, "equilibrium": False},
         "gp": {"restarts": 1, "max_fit_samples": 40, "maxiter": 10}}


def _rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def noisy_torques(tau, level, index):
    """``τ + σ ε``, ``σ_j = level · std(τ_j)``, seeded by ``(NOISE_SEED, index)``."""
    if level == 0:
        return tau.copy()
    rng = np.random.default_rng([NOISE_SEED, index])
    return tau + level * np.std(tau, axis=0) * rng.standard_normal(tau.shape)


def run(path=DELAN_PATH, settings=FULL, progress=True, baselines=True, log=print):
    """Run every model at every noise level; return ``(figures, arrays for the plot)``."""
    split = load_delan_character(path)
    train, test = split.train.subsample(settings["every"]), split.test
    q, v, vdot, tau_clean = train.arrays()
    figures = {"num_train": train.num_samples, "num_test": test.num_samples, "delan_epochs": settings["delan_epochs"],
               "delan_reported_seeds": list(settings["seeds"]), "lgp_fit_subsample": settings["lgp"]["max_fit_samples"],
               "noise_seed": NOISE_SEED, "delan_reference_rms": DELAN_REFERENCE_RMS[0],
               "delan_reference_rms_low": DELAN_REFERENCE_RMS[1], "delan_reference_rms_high": DELAN_REFERENCE_RMS[2]}
    arrays = {"tau": test.tau, "labels": test.extras["label"]}
    for index, (suffix, level) in enumerate(NOISE_LEVELS.items()):
        tau = noisy_torques(tau_clean, level, index)
        name = suffix or "_clean"
        # DeLaN, one run per reported seed
        rms, fit_s = [], []
        for seed in settings["seeds"]:
            model = DeepLagrangianNetwork.fit(q, v, vdot, tau, seed=seed, epochs=settings["delan_epochs"],
                                              progress=progress)
            tau_hat = model.inverse_dynamics(test.q, test.v, test.vdot)[0]
            rms.append(_rms(tau_hat, test.tau))
            fit_s.append(model.info["fit_s"])
            figures[f"delan_char_test_rms{suffix}_seed{seed}"] = rms[-1]
            log(f"[delan_compare] noise {level:.2f}: DeLaN seed {seed}: RMS {rms[-1]:.4g} N·m, fit {fit_s[-1]:.1f} s")
            if seed == settings["seeds"][0]:
                arrays[f"delan{name}"] = tau_hat
                if level == 0:
                    figures["delan_char_mass_rms"] = _rms(model.mass_matrix(test.q), test.extras["mass_matrix"])
                    figures["delan_char_gravity_rms"] = _rms(model.gravity(test.q), test.extras["g"])
        figures[f"delan_char_test_rms{suffix}"] = float(np.mean(rms))
        figures[f"delan_char_test_rms{suffix}_std"] = float(np.std(rms, ddof=1)) if len(rms) > 1 else 0.0
        figures[f"delan_char_test_rms{suffix}_min"] = float(np.min(rms))
        figures[f"delan_char_test_rms{suffix}_max"] = float(np.max(rms))
        figures[f"delan_char_fit_s{suffix}"] = float(np.mean(fit_s))

        # L-GP, conditioned on all training samples
        t0 = time.perf_counter()
        lgp = LagrangianGP.fit(q, v, vdot, tau, seed=settings["seeds"][0], **settings["lgp"])
        figures[f"lgp_char_fit_s{suffix}"] = time.perf_counter() - t0
        tau_hat, cov = lgp.inverse_dynamics(test.q, test.v, test.vdot)
        figures[f"lgp_char_test_rms{suffix}"] = _rms(tau_hat, test.tau)
        half = 1.959963984540054 * np.sqrt(np.maximum(np.diagonal(cov, axis1=-2, axis2=-1), 0.0))
        figures[f"lgp_char_coverage95{suffix}"] = float(np.mean(np.abs(tau_hat - test.tau) <= half))
        arrays[f"lgp{name}"] = tau_hat
        if level == 0:
            figures["lgp_char_mass_rms"] = _rms(lgp.mass_matrix(test.q), test.extras["mass_matrix"])
            figures["lgp_char_gravity_rms"] = _rms(lgp.gravity(test.q), test.extras["g"])
        log(f"[delan_compare] noise {level:.2f}: L-GP: RMS {figures[f'lgp_char_test_rms{suffix}']:.4g} N·m, "
            f"fit {figures[f'lgp_char_fit_s{suffix}']:.1f} s")

        if baselines:
            seed = settings["seeds"][0]
            mlp = MLPInverseDynamics.fit(q, v, vdot, tau, seed=seed, epochs=settings["mlp_epochs"], progress=progress)
            arrays[f"mlp{name}"] = mlp.inverse_dynamics(test.q, test.v, test.vdot)[0]
            figures[f"mlp_char_test_rms{suffix}"] = _rms(arrays[f"mlp{name}"], test.tau)
            figures[f"mlp_char_fit_s{suffix}"] = mlp.info["fit_s"]
            gp = BlackBoxGP.fit(q, v, vdot, tau, seed=seed, **settings["gp"])
            arrays[f"gp{name}"] = gp.inverse_dynamics(test.q, test.v, test.vdot)[0]
            figures[f"gp_char_test_rms{suffix}"] = _rms(arrays[f"gp{name}"], test.tau)
            figures[f"gp_char_fit_s{suffix}"] = gp.info["fit_s"]
            log(f"[delan_compare] noise {level:.2f}: MLP RMS {figures[f'mlp_char_test_rms{suffix}']:.4g}, "
                f"GP RMS {figures[f'gp_char_test_rms{suffix}']:.4g} N·m")
    lo, hi = DELAN_REFERENCE_RMS[1:]
    figures["delan_in_reference_range"] = bool(lo <= figures["delan_char_test_rms"] <= hi)
    return figures, arrays


def ensemble_study(path=DELAN_PATH, settings=FULL, num_members=5, progress=True):
    """A 5-member DeLaN ensemble (ensemble seed = the first reported seed), noise 0: RMS and 95 % coverage."""
    split = load_delan_character(path)
    train, test = split.train.subsample(settings["every"]), split.test
    ens = DelanEnsemble.fit(*train.arrays(), seed=settings["seeds"][0], num_members=num_members,
                            epochs=settings["delan_epochs"], progress=progress)
    mean = ens.inverse_dynamics(test.q, test.v, test.vdot)[0]
    lo, hi = ens.predictive_interval(test.q, test.v, test.vdot, level=0.95)
    return {"ensemble_char_test_rms": _rms(mean, test.tau),
            "ensemble_char_coverage95": float(np.mean((lo <= test.tau) & (test.tau <= hi))),
            "ensemble_char_mean_halfwidth95": float(np.mean(hi - lo) / 2), "ensemble_char_fit_s": ens.fit_s,
            "ensemble_num_members": num_members}


def plot(figures, arrays, out):
    """Test torque traces (truth and models, noise 0) per joint, and RMS against the noise level."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tau, labels = arrays["tau"], arrays["labels"]
    models = [(k, c, lbl) for k, c, lbl in (("delan", "C3", "DeLaN"), ("lgp", "C0", "L-GP"), ("mlp", "C2", "MLP"),
                                            ("gp", "C1", "black-box GP")) if f"{k}_clean" in arrays]
    fig, axes = plt.subplots(5, 1, figsize=(11, 13), gridspec_kw={"height_ratios": [1, 1, 1, 1, 0.9]})
    bounds = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    edges = np.concatenate([[0], bounds, [len(labels)]])
    for j in range(2):
        ax, ax_err = axes[j], axes[2 + j]
        ax.plot(tau[:, j], "k", lw=2.2, label="ground truth")
        for k, c, lbl in models:
            ax.plot(arrays[f"{k}_clean"][:, j], color=c, lw=1.0, alpha=0.85, label=lbl)
            err = np.maximum(np.abs(arrays[f"{k}_clean"][:, j] - tau[:, j]), 1e-8)
            ax_err.plot(err, color=c, lw=0.8, alpha=0.85, label=lbl)
        ax.set_ylabel(f"τ_{j + 1} [N·m]")
        ax_err.set_yscale("log")
        ax_err.set_ylabel(f"|τ̂_{j + 1} − τ_{j + 1}| [N·m]")
        for a in (ax, ax_err):
            for b in bounds:
                a.axvline(b, color="0.6", ls="--", lw=0.6)
            a.set_xticks((edges[:-1] + edges[1:]) / 2, labels[edges[:-1]])
    axes[0].legend(loc="upper right", ncol=5, fontsize=8)
    axes[0].set_title("DeLaN character data, test characters (trained on the other 17, noise-free torques; "
                      "DeLaN: first reported seed)")
    axes[2].set_title("absolute prediction error", fontsize=9)
    ax = axes[4]
    levels = list(NOISE_LEVELS.items())
    x = np.arange(len(levels))
    for k, c, lbl in models:
        vals = [figures.get(f"{k}_char_test_rms{s}") for s, _ in levels]
        ax.plot(x, vals, "o-", color=c, label=lbl)
        if k == "delan":
            lo = [figures.get(f"delan_char_test_rms{s}_min") for s, _ in levels]
            hi = [figures.get(f"delan_char_test_rms{s}_max") for s, _ in levels]
            ax.fill_between(x, lo, hi, color=c, alpha=0.2, lw=0)
    ax.axhspan(DELAN_REFERENCE_RMS[1], DELAN_REFERENCE_RMS[2], color="0.85", label="DeLaN published range (noise 0)")
    ax.set_xticks(x, [f"{100 * lvl:g} % of std(τ)" for _, lvl in levels])
    ax.set_yscale("log")
    ax.set_ylabel("test torque RMS [N·m]")
    ax.set_xlabel("training torque noise")
    ax.legend(fontsize=8, ncol=3)
    fig.tight_layout()
    fig.savefig(out / "delan_compare.png", dpi=110)
    plt.close(fig)


def print_table(figures, log=print):
    names = [("DeLaN", "delan"), ("L-GP", "lgp"), ("MLP", "mlp"), ("black-box GP", "gp")]
    log(f"\n{'model':<14}" + "".join(f"{'RMS ' + (s[1:] if s else 'noise0'):>16}" for s in NOISE_LEVELS)
        + f"{'fit [s]':>10}")
    for label, key in names:
        if f"{key}_char_test_rms" not in figures:
            continue
        row = "".join(f"{figures[f'{key}_char_test_rms{s}']:>16.4g}" for s in NOISE_LEVELS)
        log(f"{label:<14}{row}{figures[f'{key}_char_fit_s']:>10.1f}")
    if "delan_char_test_rms_std" in figures:
        log(f"DeLaN seeds {figures['delan_reported_seeds']}: noise 0 RMS {figures['delan_char_test_rms']:.4g} "
            f"± {figures['delan_char_test_rms_std']:.2g} (min {figures['delan_char_test_rms_min']:.4g}, "
            f"max {figures['delan_char_test_rms_max']:.4g}); published 0.0033 (0.0026-0.0044): "
            f"{'inside' if figures['delan_in_reference_range'] else 'OUTSIDE'} the range")


def write(figures, arrays, out):
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "delan_compare.json").write_text(json.dumps(figures, indent=2, sort_keys=True))
    np.savez(out / "delan_compare_predictions.npz", **arrays)  # test predictions, to redraw the plot
    plot(figures, arrays, out)


def quick(out=None, path=DELAN_PATH, baselines=True):
    """The reduced run (every 10th training sample, 20 epochs, one seed): figures, and files if ``out``."""
    figures, arrays = run(path, QUICK, progress=False, baselines=baselines, log=lambda *a: None)
    if out is not None:
        write(figures, arrays, out)
    return figures


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=None, help="write DIR/delan_compare.json and a PNG")
    parser.add_argument("--quick", action="store_true", help="reduced run (every 10th sample, 20 epochs, seed 1)")
    parser.add_argument("--data", type=pathlib.Path, default=DELAN_PATH)
    parser.add_argument("--seeds", type=int, nargs="+", default=None, help="reported DeLaN seeds (default 1 2 3)")
    parser.add_argument("--epochs", type=int, default=None, help=f"DeLaN epochs (default {DELAN_DEFAULTS['epochs']})")
    parser.add_argument("--no-baselines", action="store_true", help="skip the black-box MLP and GP")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")
    parser.add_argument("--ensemble", action="store_true", help="also a 5-member DeLaN ensemble at noise 0")
    args = parser.parse_args(argv)
    settings = dict(QUICK if args.quick else FULL)
    if args.seeds:
        settings["seeds"] = tuple(args.seeds)
    if args.epochs:
        settings["delan_epochs"] = args.epochs
    t0 = time.perf_counter()
    figures, arrays = run(args.data, settings, progress=not args.no_progress, baselines=not args.no_baselines)
    if args.ensemble:
        figures.update(ensemble_study(args.data, settings, progress=not args.no_progress))
    figures["total_s"] = time.perf_counter() - t0
    print_table(figures)
    if args.out is not None:
        write(figures, arrays, args.out)
        print(f"wrote {args.out / 'delan_compare.json'} and delan_compare.png")
    return figures


if __name__ == "__main__":
    main()
