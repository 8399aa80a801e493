"""L-GP-based momentum observers on a simulated 7-DoF KUKA iiwa 14 (seed 001, "L-GP-MOs").

Seed ``001_4e261a0bf7300cac.txt`` ("L-GP-based Momentum Observers", Evangelisti & Hirche, IEEE
T-RO 40, 2024): four generalized-momentum observers, all fed the same measured signals, estimate
the external joint torque; the table reports the standard deviation of the estimation error
``r - tau_ext`` without and with an external torque. The README compares the measured figures
with the seed's.

**Scenario** (:mod:`.scenario`, :mod:`.truth`). The simulated "real robot" is a continuous
``MultibodyPlant``: the link inertials of the published iiwa 14 (``make_iiwa14_plant``) plus drive
effects that no link-parameter model contains -- reflected rotor inertia (armature, added to
``M`` through the actuators' ``rotor_inertia``, :func:`~drake_pigp.plants.set_rotor_inertia`) and
a Stribeck-Coulomb friction (:class:`~drake_pigp.plants.friction.StribeckCoulombFriction`, a
:class:`~drake_pigp.systems.friction.JointFriction` ``LeafSystem`` into the plant's
``applied_generalized_force`` port) beside the plant's own viscous damping; the external torque
``tau_ext(t)`` of contact-like pulses (:func:`~drake_pigp.models.excitation.contact_pulses`)
enters the same port. Drake's ``InverseDynamicsController`` on the manufacturer model drives the
arm along Fourier excitations (:mod:`drake_pigp.models.excitation`). Measurements at 1 kHz:
``q``, ``v``, ``vdot`` (for learning only) and the motor torque ``tau_m``, with Gaussian noise
(:class:`~.scenario.Noise`).

**Run** (:mod:`.models`, :mod:`.replay`, :func:`~.study.run`). ``MomentumObserver`` s with gain
``K_O`` replay the measured ``[q; v]`` and ``tau_m`` (:func:`drake_pigp.systems.replay.replay_observers`:
zero-order holds, fixed-step RK2 at 1 ms), one per model:

1. **nominal** -- the manufacturer model: link masses and inertias off by a random factor in
   [0.75, 1.25] per link (seeded), no friction, no armature;
2. **parametric** -- the manufacturer model with identified parameters: one scale factor per link
   and per-joint viscous and Coulomb friction (tanh, the drives' ``eps``), by linear least squares
   against ``tau_m`` on the training excitation (:func:`~.models.identify_parametric`);
3. **static L-GP** -- ``LagrangianGP`` with the manufacturer model as prior and viscous-Coulomb
   dissipation, fitted on ``--samples`` samples of the training excitation with bounds from what
   an engineer knows of the arm (:func:`~.models.fit_lgp`): the sensors' noise std fixed at their
   specification (:class:`~.scenario.Noise`) and a per-joint model-discrepancy term ``δ`` in the
   torque covariance, chosen on a second measured record of another motion near the training one
   (``Scenario.discrepancy_validation``; never the reported validation) (``--no-discrepancy``:
   the earlier fit, ``σ_τ`` and ``σ_α`` learned, no ``δ``);
4. **Σ-adaptive L-GP** -- the same model with ``adaptive=True``: the gain
   ``K_0 (I + D^-1 Σ_τ D^-1)^-1``, ``D = diag(σ_ref)`` (``--reference-std``), sample-and-hold at
   100 Hz, ``Σ_τ`` at the (filtered, ``--acceleration-time-constant``) acceleration of the
   static-gain residual ``r_0``, with ``MomentumObserver``'s contact test: ``C_0``, the per-joint
   mean square of ``r_0`` on a contact-free calibration record
   (:func:`drake_pigp.systems.replay.contact_free_residual_covariance`), and a residual that
   ``Σ_τ + C_0`` does not explain at chi2 level 0.999 switches to the contact gain ``K_c``
   (``--contact-gain``) until the test is quiet again (``--no-contact-test``: without it);
5. **control** ``lgp_median_gain`` (``--no-control``: without it) -- the adaptive observer with
   the same test and contact gain but ``Σ_τ`` frozen
   (:class:`~drake_pigp.systems.evaluators.FrozenVariance`) where the gain law gives, per joint,
   the adaptive gain's median outside contacts on the same record: what the *variation* of the
   gain with ``Σ_τ`` buys;
6. **sparse L-GP of the robot log** ``lgp_sparse_log_static`` / ``lgp_sparse_log_adaptive``
   (``--sparse-model PATH``; default ``benchmarks/results/lgp_scale/models/sparse_n100000.npz``
   where ``benchmarks.lgp_scale`` has written it, the rows are left out otherwise, said on stderr)
   -- the ``SparseLagrangianGP`` fitted, without a prior, on the ten-minute 1 kHz log of
   :mod:`drake_pigp.plants.robot_log` (encoder ``q``, Savitzky-Golay ``v``, ``vdot``, noisy torque),
   with the static gain and with the Σ-adaptive gain, contact test (its own ``C_0`` on the same
   calibration record), ``σ_ref``, ``K_c`` and filter of row 4. The log's arm is this study's "real"
   arm (the same plant, damping, rotor inertia and drive friction; tested), so the model is the same
   for every seed: one arm, one log, never any of this study's records;
7. **exact model** -- the truth's own plant and friction law, the floor of the static gain.

**Tuning and report** (:mod:`.tuning`). ``σ_ref``, ``K_c`` and the acceleration filter's time
constant are chosen by ``python -m diagrams.momentum_observer.tuning`` on seeds 100-102 (a grid,
scored by the adaptive observer's error std relative to the static one's), never on the reported
seeds; ``--settings FILE`` reads its choice (and refuses a seed it was tuned on). The fit bounds
were chosen on seeds 1 and 2. ``--seeds 3 4 5 6 7`` runs the seeds one after another and writes the
means over them (the same keys), ``<key>_spread`` (the std over seeds, ddof 1) and
``momentum_observer_table.md`` (the README's table, and what the Σ-adaptive gain buys, in words, from
the per-seed paired ratios ``ratio_<a>_over_<b>``); ``--sweep 0.02,0.05,0.1,0.2,0.5`` adds
Σ-adaptive observers over ``σ_ref``.

**Report** (:func:`~.study.report`). On a validation excitation different from the training one
(``--validation``: ``nearby``, default, or ``random``), after a 1 s start-up:
``std = sqrt(mean_j std_t(r_j - tau_ext,j)^2)`` (N m), without contact (``std_*``) and with the
pulses (``std_*_ext``), and the RMS error ``rms_*``; the models' inverse-dynamics error, mass-matrix
error and posterior calibration on the free validation run (``model_quality``); what the adaptive
observers did (gain medians, the share of time the contact test fired).

**Plot** (:mod:`.plots`): ``momentum_observer_free.png`` / ``_ext.png`` (estimates against the
true ``tau_ext``), ``momentum_observer_gain_*.png`` (the test and the gains at work) and, with
``--sweep``, ``momentum_observer_sweep.png``.

    python -m diagrams.momentum_observer --out out/momentum_observer
    python -m diagrams.momentum_observer.tuning --out out/momentum_observer_tuning
    python -m diagrams.momentum_observer --settings out/momentum_observer_tuning/momentum_observer_tuning.json \
        --seeds 3 4 5 6 7 --out out/momentum_observer
"""

from __future__ import annotations

import pathlib
import sys

import numpy as np

from diagrams._common import Timer, make_parser, start_meshcat, write_report

from .models import DEFAULT_SPARSE_MODEL, load_sparse_model
from .plots import plot
from .scenario import CONTACT_PEAK, HOME, NUM_DOF, Noise, RobotTruth, Scenario, excitation, make_scenario
from .study import LABELS, OBSERVERS, PAIRED_RATIOS, StudyResults, model_quality, report, run, sweep_name

__all__ = ["CONTACT_PEAK", "DEFAULT_SPARSE_MODEL", "HOME", "LABELS", "NUM_DOF", "Noise", "OBSERVERS", "PAIRED_RATIOS",
           "RobotTruth", "Scenario", "StudyResults", "adaptive_statement", "aggregate", "excitation",
           "load_sparse_model", "main", "make_scenario", "markdown_table", "model_quality", "plot", "print_table",
           "report", "run", "sweep_name"]


def _drop_option(argv, name, nargs=1):
    """``argv`` without ``name VALUE`` / ``name=VALUE`` (``nargs="+"``: every value up to the next option)."""
    out, skip = [], False
    for a in argv:
        if skip:
            if nargs == "+" and not a.startswith("--"):
                continue
            skip = False
            if nargs != "+":
                continue
        if a == name:
            skip = True
        elif not a.startswith(name + "="):
            out.append(a)
    return out


def print_table(figures):
    """The observers' table: ``std`` without and with contact (N m), with the spread over seeds if any."""
    print("\nobserver                              τ_ext = 0              τ_ext(t)")
    for name in OBSERVERS:
        a, b = figures.get(f"std_{name}"), figures.get(f"std_{name}_ext")
        if a is not None:
            sa, sb = figures.get(f"std_{name}_spread"), figures.get(f"std_{name}_ext_spread")
            cells = [f"{x:9.4f}" + (f" ± {sx:.4f}" if sx is not None else "") for x, sx in ((a, sa), (b, sb))]
            print(f"{LABELS[name]:<34}  {cells[0]:<20}  {cells[1]}")


def aggregate(per_seed):
    """Means over seeds of every numeric figure (the existing keys) and ``<key>_spread``, the
    sample standard deviation over seeds (ddof = 1; 0 for one seed); ``seeds`` lists them."""
    seeds = sorted(per_seed)
    out = {"seeds": ",".join(str(s) for s in seeds), "num_seeds": len(seeds)}
    keys = [k for k, v in per_seed[seeds[0]].items()
            if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "seed"]
    for key in keys:
        values = np.array([per_seed[s].get(key, np.nan) for s in seeds], dtype=float)
        out[key] = float(np.mean(values))
        out[f"{key}_spread"] = float(np.std(values, ddof=1)) if len(seeds) > 1 else 0.0
    for key, value in per_seed[seeds[0]].items():  # settings shared by every seed (strings, flags)
        if key not in out and not (isinstance(value, (int, float)) and not isinstance(value, bool)):
            out[key] = value
    return out


def markdown_table(figures):
    """The README's table (Markdown): per observer the error std without and with contact pulses,
    mean ± spread over the seeds (N m)."""
    seeds = figures.get("seeds", str(figures.get("seed", "")))
    rows = [f"| observer (seeds {seeds}) | std(r − τ_ext), τ_ext = 0 (N m) | std(r − τ_ext), contact pulses (N m) |",
            "|---|---|---|"]
    for name in OBSERVERS:
        if f"std_{name}" not in figures:
            continue
        cells = []
        for suffix in ("", "_ext"):
            mean, spread = figures[f"std_{name}{suffix}"], figures.get(f"std_{name}{suffix}_spread")
            cells.append(f"{mean:.3f}" + (f" ± {spread:.3f}" if spread is not None else ""))
        rows.append(f"| {LABELS[name]} | {cells[0]} | {cells[1]} |")
    return "\n".join(rows) + "\n"


#: The smallest change of an error std (relative) that :func:`adaptive_statement` calls material.
MATERIAL_CHANGE = 0.02


def _ratio_sentence(figures, num, den, what):
    """One sentence on the paired ratio ``std_num / std_den`` over the seeds (both validations)."""
    parts, verdicts = [], []
    n = max(int(figures.get("num_seeds", 1)), 1)
    for suffix, where in (("", "without contact"), ("_ext", "with contact pulses")):
        key = f"ratio_{num}_over_{den}{suffix}"
        if key not in figures:
            return None
        mean, spread = figures[key], figures.get(f"{key}_spread", 0.0)
        # a difference counts where the mean ratio is more than two standard errors from 1
        clear = n > 1 and abs(mean - 1.0) > 2.0 * spread / np.sqrt(n)
        parts.append(f"{mean:.3f} ± {spread:.3f} {where}")
        change = f"{'lower' if mean < 1 else 'higher'} by {100 * abs(mean - 1.0):.1f} %"
        if not clear:
            verdicts.append("no clear difference")
        elif abs(mean - 1.0) < MATERIAL_CHANGE:
            verdicts.append(f"{change}: consistent over the seeds but below {100 * MATERIAL_CHANGE:g} %, immaterial")
        else:
            verdicts.append(change)
    return (f"{what}: the ratio of the error stds (per seed, paired on the same records; mean ± std over "
            f"{n} seeds) is {parts[0]} ({verdicts[0]}) and {parts[1]} ({verdicts[1]}).")


def adaptive_statement(figures):
    """What the Σ-adaptive gain buys, in words, from the paired ratios of :func:`~.study.report`
    (``ratio_<num>_over_<den>``, aggregated): over the static gain, over its own median gain held
    constant (the control) and, with the robot-log sparse L-GP, the same comparisons for it. A ratio
    counts as a difference where its mean over the seeds is more than two standard errors from 1,
    and as immaterial where that difference is below :data:`MATERIAL_CHANGE`."""
    sentences = [_ratio_sentence(figures, "lgp_adaptive", "lgp_static",
                                 "Σ-adaptive against static L-GP-MO (what the adaptive observer buys)"),
                 _ratio_sentence(figures, "lgp_median_gain", "lgp_static",
                                 "median-gain control against static L-GP-MO (what a lower constant gain alone buys)"),
                 _ratio_sentence(figures, "lgp_adaptive", "lgp_median_gain",
                                 "Σ-adaptive against the median-gain control (what the gain's variation with Σ_τ "
                                 "buys beyond its level)"),
                 _ratio_sentence(figures, "lgp_sparse_log_static", "lgp_static",
                                 "static sparse L-GP (robot log) against static L-GP"),
                 _ratio_sentence(figures, "lgp_sparse_log_adaptive", "lgp_sparse_log_static",
                                 "Σ-adaptive against static sparse L-GP (robot log)")]
    return "\n".join(f"- {s}" for s in sentences if s) + "\n"


def _resolve_settings(args, seeds):
    """The Σ-adaptive settings of this run: the tuning file's (``--settings``) or the options'."""
    if args.settings is None:
        return {"reference_std": args.reference_std if args.reference_std in ("auto", "residual")
                else float(args.reference_std),
                "contact_gain": args.contact_gain, "acceleration_time_constant": args.acceleration_time_constant}, {}
    from .tuning import load_settings

    setting, tuning_seeds, study = load_settings(args.settings)
    overlap = sorted(set(seeds) & set(tuning_seeds))
    if overlap:
        raise ValueError(f"seeds: expected seeds the settings were not tuned on (tuned on {tuning_seeds}), "
                         f"found {overlap}")
    mine = {"duration": args.duration, "train_duration": args.train_duration, "num_samples": args.samples,
            "gain": args.gain}
    differ = {k: (study[k], mine[k]) for k in mine if float(study[k]) != float(mine[k])}
    if differ:
        print(f"note: the settings were tuned with other sizes (tuned, now): {differ}", file=sys.stderr)
    recorded = {"settings_file": str(args.settings), "tuning_seeds": ",".join(map(str, tuning_seeds))}
    return setting, recorded


def _sparse_model(args):
    """The robot-log sparse L-GP to add as rows, or None (said on stderr)."""
    if args.no_sparse:
        return None
    path = args.sparse_model if args.sparse_model is not None else DEFAULT_SPARSE_MODEL
    if args.sparse_model is None and not path.is_file():
        print(f"note: no sparse L-GP of the robot log at {path} (benchmarks.lgp_scale writes it): the rows "
              "lgp_sparse_log_* are left out", file=sys.stderr)
        return None
    return load_sparse_model(path)


def main(argv=None):
    parser = make_parser("momentum_observer", default_duration=8.0, description=__doc__)
    parser.add_argument("--seeds", nargs="+", default=None,
                        help="seeds, space- or comma-separated (3 4 5 6 7), run one after another: the JSON then "
                             "holds the means over them (the same keys) and <key>_spread (std over seeds, ddof 1), "
                             "momentum_observer_table.md the README's table and statement; each seed's own report "
                             "goes to OUT/seed<k>/ (default: --seed alone)")
    parser.add_argument("--settings", type=pathlib.Path, default=None,
                        help="momentum_observer_tuning.json of python -m diagrams.momentum_observer.tuning: its "
                             "chosen sigma_ref, contact gain and acceleration filter replace --reference-std, "
                             "--contact-gain and --acceleration-time-constant (a seed it was tuned on is refused)")
    parser.add_argument("--sparse-model", type=pathlib.Path, default=None,
                        help="a SparseLagrangianGP .npz fitted on the robot log (benchmarks.lgp_scale) for the rows "
                             "lgp_sparse_log_static / _adaptive (default: "
                             "benchmarks/results/lgp_scale/models/sparse_n100000.npz if it exists; the rows are "
                             "left out otherwise)")
    parser.add_argument("--no-sparse", action="store_true", help="leave out the sparse L-GP rows")
    parser.add_argument("--no-lgp", action="store_true",
                        help="leave out the L-GP fitted here and its rows (static, Σ-adaptive, control): the "
                             "parametric, exact and sparse rows only")
    parser.add_argument("--train-duration", type=float, default=15.0,
                        help="length of the training excitation in s (default 15)")
    parser.add_argument("--samples", type=int, default=300, help="L-GP training samples (default 300)")
    parser.add_argument("--gain", type=float, default=20.0, help="observer gain K_O in 1/s (default 20)")
    parser.add_argument("--fit-samples", type=int, default=100,
                        help="subsample for the L-GP hyperparameters (default 100)")
    parser.add_argument("--restarts", type=int, default=1, help="L-GP fit restarts (default 1)")
    parser.add_argument("--maxiter", type=int, default=40, help="L-BFGS-B iterations per restart (default 40)")
    parser.add_argument("--no-discrepancy", action="store_true",
                        help="the L-GP without its model-discrepancy term (the torque covariance of earlier "
                             "versions: the Lagrangian posterior alone)")
    parser.add_argument("--validation", choices=("nearby", "random"), default="nearby",
                        help="validation excitation: near the training one (default) or a new random one")
    parser.add_argument("--reference-std", default="0.05",
                        help="sigma_ref of the Σ-adaptive gain K_0 (I + D^-1 Σ D^-1)^-1, D = diag(sigma_ref): "
                             "N m (default 0.05), 'auto' (the median prior std over the training inputs) or "
                             "'residual' (the contact-free residual's std)")
    parser.add_argument("--no-contact-test", action="store_true",
                        help="the adaptive observers without MomentumObserver's contact test")
    parser.add_argument("--contact-gain", type=float, default=80.0,
                        help="the adaptive observers' gain during a detected contact in 1/s (default 80; "
                             "0: the static gain)")
    parser.add_argument("--acceleration-time-constant", type=float, default=0.05,
                        help="time constant in s of the filter of the acceleration at which the adaptive "
                             "gain evaluates Σ_τ (default 0.05; 0: unfiltered)")
    parser.add_argument("--no-control", action="store_true",
                        help="leave out the control row: the Σ-adaptive observer's median gain, held constant")
    parser.add_argument("--acceleration", choices=("residual", "model"), default="residual",
                        help="where the adaptive gain evaluates Σ_τ: FD(q, v, tau_m + r_0) with a static-gain "
                             "residual r_0 (default) or FD(q, v, tau_m) (see MomentumObserver)")
    parser.add_argument("--sweep", default="",
                        help="comma-separated sigma_ref values (N m) of extra Σ-adaptive observers, e.g. "
                             "0.5,1,2,4,8: the gain-strength trade-off, plotted in momentum_observer_sweep.png")
    args = parser.parse_args(argv)
    from .tuning import parse_seeds

    seeds = parse_seeds(args.seeds) if args.seeds else None
    setting, recorded = _resolve_settings(args, seeds or [args.seed])
    if seeds:
        rest = [a for a in (argv if argv is not None else sys.argv[1:])]
        rest = _drop_option(_drop_option(_drop_option(rest, "--seeds", nargs="+"), "--out"), "--seed")
        per_seed = {}
        for seed in seeds:
            per_seed[seed] = main(rest + ["--seed", str(seed), "--out", str(args.out / f"seed{seed}")])
        figures = aggregate(per_seed)
        write_report(args.out, "momentum_observer", figures,
                     title=f"momentum observers, mean over seeds {figures['seeds']} (spread: std over seeds)")
        (args.out / "momentum_observer_table.md").write_text(
            markdown_table(figures) + "\n" + adaptive_statement(figures))
        print_table(figures)
        print("\n" + adaptive_statement(figures))
        return figures
    sweep = tuple(float(v) for v in args.sweep.split(",") if v.strip())
    import jax

    jax.config.update("jax_enable_x64", True)
    meshcat = start_meshcat() if args.meshcat else None
    scenario = make_scenario(args.seed, args.validation)
    sparse = _sparse_model(args)
    contact_gain = setting["contact_gain"]
    with Timer() as wall:
        results = run(scenario, duration=args.duration, include_lgp=not args.no_lgp, train_duration=args.train_duration,
                      num_samples=args.samples, gain=args.gain, meshcat=meshcat,
                      fit_options={"fit_samples": args.fit_samples, "restarts": args.restarts,
                                   "maxiter": args.maxiter, "discrepancy": not args.no_discrepancy},
                      reference_std=setting["reference_std"],
                      sweep=sweep, acceleration=args.acceleration, contact_test=not args.no_contact_test,
                      contact_gain=contact_gain if contact_gain > 0 else None,
                      median_gain_control=not args.no_control,
                      acceleration_time_constant=setting["acceleration_time_constant"] or None,
                      sparse_model=sparse)
    figures = report(results)
    figures.update(recorded)
    if sparse is not None:
        figures["sparse_model"] = str(args.sparse_model or DEFAULT_SPARSE_MODEL)
        figures["sparse_model_num_samples"] = sparse.num_samples
        figures["sparse_model_num_inducing"] = sparse.num_inducing
    figures["wall_time_s"] = wall.seconds
    write_report(args.out, "momentum_observer", figures, plots=plot(results, figures, sweep),
                 title="momentum observers: STD of r - τ_ext (N m), RMS over joints of per-joint std")
    print_table(figures)
    return figures
