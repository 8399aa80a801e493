"""Lagrangian GP benchmark: speed of the closed-form kernel and the compiled evaluator, accuracy studies.

    python -m benchmarks.lgp --out out/            # full default run (a few minutes on 2 cores)
    python -m benchmarks.lgp --quick               # smaller studies (smoke test)
    python -m benchmarks.lgp --out out/ --only gram  # just the Gram-vs-Cholesky timings

Figures (one flat JSON object in ``DIR/lgp.json``):

* ``gram_over_cholesky_n7_n500_per_entry`` (and ``gram_s_n7_n500_per_entry``,
  ``gram_over_cholesky_cpu_time_n7_n500_per_entry``): the same ratio for the seed's per-entry kinetic
  kernel (every entry of ``M`` its own lengthscales), against the same Cholesky time;
* ``gram_over_cholesky_n7_n500``: closed-form torque-Gram assembly time / Cholesky time of the same
  (3500 × 3500) matrix at N = 7, n = 500 (target ≤ 1; best-of-5 (Gram) / best-of-3 (Cholesky) wall time, the faster of JAX's and
  NumPy's Cholesky; ``gram_over_cholesky_cpu_time_*`` is the same ratio in process CPU time, which is
  less disturbed by other jobs on a shared machine); ``gram_s_n7_n500``, ``cholesky_s_n7_n500``,
  ``autodiff_gram_s_n7_n{n}`` (the generic ``𝓛 𝓛'ᵀ k_L`` reference by JAX autodiff);
* ``fit_s_n7_n500`` (7-DoF arm, hyperparameters on a subsample, conditioned on 500 samples),
  ``fit_s_two_link``, ``fit_s_delan``;
* ``query_us_n7_n500``: compiled one-state ``(M̂, Ĉ q̇, ĝ)`` at N = 7, n = 500 in µs (target ≤ 200;
  median per call, the mean is reported beside it),
  ``plant_query_us_n7`` and ``query_over_plant_n7`` (against ``CalcMassMatrix + CalcBiasTerm +
  CalcGravityGeneralizedForces`` of the true 7-DoF plant from ``make_iiwa14_plant``);
* the seed's two-link with dissipation: ``two_link_rms_lgp``, ``two_link_rms_prior``,
  ``two_link_rms_blackbox`` (held-out grid torque RMS, N·m), ``two_link_mass_rms_*``,
  ``two_link_gravity_rms_*``, ``two_link_dissipation_rms_lgp``; the same L-GP figures of the seed's
  per-entry kernel form (``kernel_form="per_entry"``, same data and grid) with the suffix
  ``_per_entry`` (``two_link_rms_lgp_per_entry``, ``fit_s_two_link_per_entry``, ...);
* DeLaN character set (test 'e', 'q', 'v'; train on the other 17): ``delan_test_rms``,
  ``delan_test_rms_tenth`` (one tenth of the training samples), ``delan_reference_rms`` = 0.0033.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)

from drake_pigp.data import load_delan_character  # noqa: E402
from drake_pigp.models import LagrangianGP  # noqa: E402
from drake_pigp.models.lgp_kernels import autodiff_torque_gram, torque_gram  # noqa: E402
from drake_pigp.models.lgp_hyperparameters import (  # noqa: E402
    KineticEnergyKernel, LagrangianGPHyperparameters, PerEntryKineticEnergyKernel, PotentialEnergyKernel,
)

DELAN_PATH = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data" / "delan_character.npz"
DELAN_REFERENCE_RMS = 0.0033  # per-element test torque RMS of structured DeLaN (its stored 10-seed results)


def _best_time(fn, repeats=3, clock=time.perf_counter):
    """Best of ``repeats`` (the least disturbed run on a shared machine)."""
    best = np.inf
    for _ in range(repeats):
        t0 = clock()
        fn()
        best = min(best, clock() - t0)
    return best


def _per_call(fn, states):
    """Median and mean wall time of ``fn(q, v)`` per call over ``states``.

    The median is the headline figure: on a shared machine a mean is dominated by the calls during
    which the process was descheduled (both the L-GP and the plant are timed the same way).
    """
    fn(*states[0])
    times = np.empty(len(states))
    for i, (q, v) in enumerate(states):
        t0 = time.perf_counter()
        fn(q, v)
        times[i] = time.perf_counter() - t0
    return float(np.median(times)), float(np.mean(times))


def _rms(a, b):
    return float(np.sqrt(np.mean((np.asarray(a) - np.asarray(b)) ** 2)))


def _samples(model, n, rng, box=1.0):
    q, v, a = (rng.uniform(-box, box, (n, model.num_dof)) for _ in range(3))
    tau = np.stack([model.inverse_dynamics(*x)[0] for x in zip(q, v, a)])
    return q, v, a, tau


# --- speed: Gram vs Cholesky ----------------------------------------------------------------------
def gram_speed(N=7, n=500, autodiff_n=500, seed=0):
    rng = np.random.default_rng(seed)
    X = tuple(jnp.asarray(rng.uniform(-1, 1, (n, N))) for _ in range(3))
    L = np.tril(rng.uniform(0.2, 1.0, (N, N)))
    ell = np.full(N, 1.0 / np.sqrt(0.5))  # w = 1/ℓ² = 0.5
    p = LagrangianGPHyperparameters(KineticEnergyKernel(L[np.tril_indices(N)], ell), PotentialEnergyKernel(2.0, ell))
    gram = jax.jit(lambda p, X: torque_gram(p, X, X))
    K = gram(p, X).block_until_ready()
    t_gram = _best_time(lambda: gram(p, X).block_until_ready(), repeats=5)
    cpu_gram = _best_time(lambda: gram(p, X).block_until_ready(), repeats=3, clock=time.process_time)
    Kn = K + 1e-2 * jnp.eye(n * N)
    chol = jax.jit(jnp.linalg.cholesky)
    chol(Kn).block_until_ready()
    t_chol_jax = _best_time(lambda: chol(Kn).block_until_ready(), repeats=3)
    Kn_np = np.asarray(Kn)
    t_chol_np = _best_time(lambda: np.linalg.cholesky(Kn_np), repeats=3)
    t_chol = min(t_chol_jax, t_chol_np)
    cpu_chol = min(_best_time(lambda: chol(Kn).block_until_ready(), repeats=2, clock=time.process_time),
                   _best_time(lambda: np.linalg.cholesky(Kn_np), repeats=2, clock=time.process_time))
    Xa = tuple(x[:autodiff_n] for x in X)
    ad = jax.jit(lambda p, X: autodiff_torque_gram(p, X, X, chunk=2048))
    Ka = ad(p, Xa).block_until_ready()
    t_ad = _best_time(lambda: ad(p, Xa).block_until_ready(), repeats=1)
    err = float(jnp.max(jnp.abs(Ka - K[: autodiff_n * N, : autodiff_n * N])))
    # the seed's per-entry form: every entry of M its own lengthscales (same Σ_T, same potential)
    pe = p.replace(kinetic=PerEntryKineticEnergyKernel(p.kinetic.factor,
                                                       rng.uniform(0.8, 2.0, (N * (N + 1) // 2, N))))
    gram(pe, X).block_until_ready()
    t_pe = _best_time(lambda: gram(pe, X).block_until_ready(), repeats=5)
    cpu_pe = _best_time(lambda: gram(pe, X).block_until_ready(), repeats=3, clock=time.process_time)
    n_ad_pe = min(autodiff_n, 100)  # the autodiff reference of the per-entry form, on fewer pairs
    Xp = tuple(x[:n_ad_pe] for x in X)
    err_pe = float(jnp.max(jnp.abs(ad(pe, Xp) - gram(pe, Xp))))
    return {f"gram_s_n{N}_n{n}": t_gram, f"cholesky_s_n{N}_n{n}": t_chol, f"cholesky_jax_s_n{N}_n{n}": t_chol_jax,
            f"cholesky_numpy_s_n{N}_n{n}": t_chol_np, f"gram_over_cholesky_n{N}_n{n}": t_gram / t_chol,
            f"gram_over_cholesky_cpu_time_n{N}_n{n}": cpu_gram / cpu_chol,
            f"autodiff_gram_s_n{N}_n{autodiff_n}": t_ad, f"autodiff_over_closed_form_max_abs_diff_n{autodiff_n}": err,
            f"gram_s_n{N}_n{n}_per_entry": t_pe, f"gram_over_cholesky_n{N}_n{n}_per_entry": t_pe / t_chol,
            f"gram_over_cholesky_cpu_time_n{N}_n{n}_per_entry": cpu_pe / cpu_chol,
            f"autodiff_over_closed_form_max_abs_diff_n{n_ad_pe}_per_entry": err_pe}


# --- speed: compiled query vs the plant ------------------------------------------------------------
def query_speed(n=500, max_fit_samples=60, seed=0, calls=2000):
    from drake_pigp.plants import MultibodyModel, make_iiwa14_plant

    plant = make_iiwa14_plant(friction=False)
    true = MultibodyModel(plant)
    N = true.num_dof
    rng = np.random.default_rng(seed)
    data = _samples(true, n, rng)
    t0 = time.perf_counter()
    model = LagrangianGP.fit(*data, seed=seed, restarts=1, maxiter=40, max_fit_samples=max_fit_samples)
    t_fit = time.perf_counter() - t0
    test = _samples(true, 200, rng)
    rms = _rms(model.inverse_dynamics(*test[:3])[0], test[3])
    fast = model.compile()
    states = rng.uniform(-1, 1, (calls, 2, N))
    t_q, t_q_mean = _per_call(fast.dynamics_terms, states)

    ctx = plant.CreateDefaultContext()

    def plant_call(q, v):
        plant.SetPositions(ctx, q)
        plant.SetVelocities(ctx, v)
        return plant.CalcMassMatrix(ctx), plant.CalcBiasTerm(ctx), plant.CalcGravityGeneralizedForces(ctx)

    t_p, t_p_mean = _per_call(plant_call, states)
    return {f"fit_s_n{N}_n{n}": t_fit, f"fit_subsample_n{N}": max_fit_samples, f"query_us_n{N}_n{n}": 1e6 * t_q,
            f"plant_query_us_n{N}": 1e6 * t_p, f"query_over_plant_n{N}": t_q / t_p,
            f"query_mean_us_n{N}_n{n}": 1e6 * t_q_mean, f"plant_query_mean_us_n{N}": 1e6 * t_p_mean,
            f"iiwa_test_rms_n{n}": rms, f"iiwa_test_tau_std": float(np.std(test[3]))}


# --- accuracy: the seed's two-link with dissipation ------------------------------------------------
def two_link_study(seed=0, num_samples=34, grid=4, blackbox_restarts=3, lgp_restarts=3, kernel_form="shared",
                   blackbox=True):
    """Seed 001 "Two-link: Additional Dissipation": D = 34, σ_τ = 0.1 N·m, σ_α = π/180 rad/s², prior ±50 %.

    ``kernel_form``: the L-GP's energy kernels (``"shared"`` or the seed's ``"per_entry"``); the keys
    of a ``"per_entry"`` study carry the suffix ``_per_entry`` (same data, same held-out grid).
    ``blackbox=False`` skips the black-box GP."""
    from drake_pigp.gp import GaussianProcess, SquaredExponential
    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    true = MultibodyModel(make_two_link_plant(masses=(1.0, 1.0), lengths=(1.0, 1.0), gravity=10.0, damping=(1.0, 1.0)))
    # every parameter off by ±50 % (gravity known)
    prior = MultibodyModel(make_two_link_plant(masses=(1.5, 0.5), lengths=(1.5, 0.5), gravity=10.0, damping=(1.5, 0.5)))
    sig_tau, sig_acc = 0.1, np.pi / 180
    rng = np.random.default_rng(seed)
    q, v, a, tau = _samples(true, num_samples, rng)
    tau_meas = tau + sig_tau * rng.standard_normal(tau.shape)
    a_meas = a + sig_acc * rng.standard_normal(a.shape)

    t0 = time.perf_counter()
    lgp = LagrangianGP.fit(q, v, a_meas, tau_meas, prior=prior, dissipation="viscous", seed=seed,
                           restarts=lgp_restarts, torque_noise=sig_tau, accel_noise=sig_acc, kernel_form=kernel_form)
    t_fit = time.perf_counter() - t0

    g1 = np.linspace(-1, 1, grid)
    G = np.stack(np.meshgrid(*([g1] * 6), indexing="ij"), axis=-1).reshape(-1, 6)
    qg, vg, ag = G[:, :2], G[:, 2:4], G[:, 4:]
    tau_true = np.stack([true.inverse_dynamics(*x)[0] for x in zip(qg, vg, ag)])
    tau_prior = np.stack([prior.inverse_dynamics(*x)[0] for x in zip(qg, vg, ag)])
    tau_lgp = lgp.inverse_dynamics(qg, vg, ag)[0]

    lgp_keys = {"two_link_rms_lgp": _rms(tau_lgp, tau_true), "fit_s_two_link": t_fit}
    qu = np.unique(qg, axis=0)
    M_true = true.mass_matrix(qu)
    g_true = true.gravity(qu)
    vu = rng.uniform(-1, 1, qu.shape)
    f_true = true.dissipation(qu, vu)
    lgp_keys.update({"two_link_mass_rms_lgp": _rms(lgp.mass_matrix(qu), M_true),
                     "two_link_gravity_rms_lgp": _rms(lgp.gravity(qu), g_true),
                     "two_link_dissipation_rms_lgp": _rms(lgp.dissipation(qu, vu), f_true)})
    if kernel_form != "shared":
        return {f"{k}_{kernel_form}": val for k, val in lgp_keys.items()}
    if not blackbox:
        return lgp_keys
    X = np.hstack([q, v, a_meas])
    bb = []
    t0 = time.perf_counter()
    for j in range(2):
        gp = GaussianProcess(SquaredExponential(lengthscale=np.ones(6), variance=float(np.var(tau_meas[:, j]))),
                             noise=sig_tau)
        bb.append(gp.fit(X, tau_meas[:, j], restarts=blackbox_restarts, seed=seed).condition(X, tau_meas[:, j]))
    t_bb = time.perf_counter() - t0
    tau_bb = np.stack([np.asarray(post.predict(G)[0]) for post in bb], axis=1)

    return {
        **lgp_keys, "two_link_rms_prior": _rms(tau_prior, tau_true),
        "two_link_rms_blackbox": _rms(tau_bb, tau_true), "two_link_tau_std": float(np.std(tau_true)),
        "two_link_mass_rms_prior": _rms(prior.mass_matrix(qu), M_true),
        "two_link_gravity_rms_prior": _rms(prior.gravity(qu), g_true),
        "two_link_dissipation_rms_prior": _rms(prior.dissipation(qu, vu), f_true),
        "two_link_grid_points": int(G.shape[0]), "fit_s_two_link_blackbox": t_bb,
    }


# --- accuracy: DeLaN character set ----------------------------------------------------------------------
def delan_study(path=DELAN_PATH, every=1, seed=0, max_fit_samples=250, restarts=2):
    """Train on the 17 characters (every ``every``-th sample), test on 'e', 'q', 'v'.

    ``equilibrium=False``: ``q = 0`` is not an equilibrium of this arm (``g`` is ~3.6 N·m near it), so
    only the gauge ``V(0) = 0`` is imposed; ``prior=None``; no dissipation (the data is ``m + c + g``).
    """
    split = load_delan_character(path)
    train, test = split.train.subsample(every), split.test
    t0 = time.perf_counter()
    model = LagrangianGP.fit(*train.arrays(), seed=seed, restarts=restarts, maxiter=150, equilibrium=False,
                             max_fit_samples=max_fit_samples)
    t_fit = time.perf_counter() - t0
    tau = model.compile().torque_mean(test.q, test.v, test.vdot)
    x = test.extras
    return {"rms": _rms(tau, test.tau), "mass_rms": _rms(model.mass_matrix(test.q), x["mass_matrix"]),
            "gravity_rms": _rms(model.gravity(test.q), x["g"]), "fit_s": t_fit, "num_train": train.num_samples,
            "num_test": test.num_samples, "arrays": {"tau": test.tau, "tau_hat": tau}}


def _plots(figures, delan_arrays, out):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6))
    names = ["L-GP", "prior (±50 %)", "black-box GP"]
    for ax, key, title in zip(axes, ["rms", "mass_rms", "gravity_rms"],
                              ["torque RMS [N·m]", "M entries RMS [kg·m²]", "g RMS [N·m]"]):
        vals = [figures.get(f"two_link_{key}_lgp"), figures.get(f"two_link_{key}_prior"),
                figures.get(f"two_link_{key}_blackbox")]
        keep = [(n, v) for n, v in zip(names, vals) if v is not None]
        ax.bar([n for n, _ in keep], [v for _, v in keep], color=["C0", "C1", "C2"][: len(keep)])
        ax.set_yscale("log")
        ax.set_title(f"two-link, D = 34: {title}")
    fig.tight_layout()
    fig.savefig(out / "lgp_two_link.png", dpi=110)
    plt.close(fig)
    if delan_arrays is not None:
        tau, tau_hat = delan_arrays["tau"], delan_arrays["tau_hat"]
        fig, axes = plt.subplots(2, 1, figsize=(10, 5), sharex=True)
        for j, ax in enumerate(axes):
            ax.plot(tau[:, j], "k", lw=2, label="measured τ")
            ax.plot(tau_hat[:, j], "C0--", lw=1.2, label="L-GP τ̂")
            ax2 = ax.twinx()
            ax2.plot(tau_hat[:, j] - tau[:, j], "C3", lw=0.8)
            ax2.set_ylabel("error [N·m]", color="C3")
            ax.set_ylabel(f"τ_{j + 1} [N·m]")
        axes[0].legend(loc="upper right")
        axes[0].set_title(f"DeLaN test characters e, q, v (concatenated): RMS {figures['delan_test_rms']:.2e} N·m "
                          f"vs DeLaN {DELAN_REFERENCE_RMS}")
        axes[1].set_xlabel("test sample")
        fig.tight_layout()
        fig.savefig(out / "lgp_delan.png", dpi=110)
        plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=pathlib.Path, default=None, help="write DIR/lgp.json")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="smaller sizes (smoke test)")
    parser.add_argument("--delan", type=pathlib.Path, default=DELAN_PATH)
    parser.add_argument("--only", nargs="+", default=None, metavar="STAGE",
                        help="run only these stages (gram, query, two_link, two_link_per_entry, delan)")
    args = parser.parse_args(argv)
    figures = {}
    delan_arrays = {}
    stages = [
        ("gram", lambda: gram_speed(n=100 if args.quick else 500, autodiff_n=50 if args.quick else 500, seed=args.seed)),
        ("query", lambda: query_speed(n=100 if args.quick else 500, seed=args.seed, calls=300 if args.quick else 2000)),
        ("two_link", lambda: two_link_study(seed=args.seed, grid=3 if args.quick else 4,
                                            lgp_restarts=1 if args.quick else 3, blackbox_restarts=1 if args.quick else 3)),
        ("two_link_per_entry", lambda: two_link_study(seed=args.seed, grid=3 if args.quick else 4,
                                                      lgp_restarts=1 if args.quick else 3, kernel_form="per_entry")),
    ]
    if args.delan.exists():
        def delan():
            full = delan_study(args.delan, every=10 if args.quick else 1, seed=args.seed)
            tenth = delan_study(args.delan, every=10 if not args.quick else 40, seed=args.seed)
            delan_arrays.update(full.pop("arrays"))
            tenth.pop("arrays")
            out = {"delan_test_rms": full["rms"], "delan_test_rms_tenth": tenth["rms"],
                   "delan_reference_rms": DELAN_REFERENCE_RMS, "delan_mass_rms": full["mass_rms"],
                   "delan_gravity_rms": full["gravity_rms"], "delan_mass_rms_tenth": tenth["mass_rms"],
                   "delan_gravity_rms_tenth": tenth["gravity_rms"], "fit_s_delan": full["fit_s"],
                   "fit_s_delan_tenth": tenth["fit_s"], "delan_num_train": full["num_train"],
                   "delan_num_train_tenth": tenth["num_train"], "delan_num_test": full["num_test"]}
            return out
        stages.append(("delan", delan))
    if args.only is not None:
        unknown = set(args.only) - {name for name, _ in stages}
        if unknown:
            raise ValueError(f"--only: expected stages among {[name for name, _ in stages]}, found {sorted(unknown)}")
        stages = [(name, fn) for name, fn in stages if name in args.only]
    for name, fn in stages:
        t0 = time.perf_counter()
        print(f"[lgp benchmark] {name} ...", flush=True)
        figures.update(fn())
        print(f"[lgp benchmark] {name} done in {time.perf_counter() - t0:.1f} s", flush=True)
    width = max(len(k) for k in figures)
    print("\n" + "figure".ljust(width) + "  value")
    for k, val in figures.items():
        print(f"{k.ljust(width)}  {val:.6g}" if isinstance(val, float) else f"{k.ljust(width)}  {val}")
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "lgp.json").write_text(json.dumps(figures, indent=2, sort_keys=True))
        if "two_link_rms_lgp" in figures:
            _plots(figures, delan_arrays or None, args.out)
        print(f"wrote {args.out / 'lgp.json'} and PNG plots beside it")
    return figures


if __name__ == "__main__":
    main()
