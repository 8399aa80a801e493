"""GP core speed: log marginal likelihood + exact gradient, and prediction, side by side.

For each n (default 1000 and 4000; d = 4, squared-exponential ARD kernel, float64, CPU) this
times, in ONE run and on the SAME data and matrix:

* ``ours``     -- ``jax.jit(jax.value_and_grad(θ -> gp.from_vector(θ).log_marginal_likelihood(X, y)))``:
  the custom-JVP likelihood of :mod:`drake_pigp.gp.likelihood` (``K⁻¹`` from LAPACK dpotri);
* ``peer``     -- the same in tinygp (``tinygp.GaussianProcess(...).log_probability``), the
  established library, whose gradient is JAX's reverse-mode Cholesky;
* ``naive``    -- a plain jitted ``value_and_grad`` through ``jnp.linalg.cholesky`` (what any
  JAX GP without a custom derivative costs);
* ``cholesky`` -- the bare jitted Cholesky factorisation of the same ``K`` (the floor unit);
* ``floor``    -- SciPy LAPACK ``dpotrf`` + ``dpotri`` (the factor and the inverse the exact
  gradient needs, with no Python or XLA around them);
* ``predict``  -- posterior mean and variance at m test points including conditioning
  (ours: ``gp.condition(X, y).predict(Xs)`` as a user calls it, with its input checks;
  peer: jitted ``tinygp.GaussianProcess.predict(y, Xs, return_var=True)``).

Each figure is the median of ``--repeats`` runs after one warm-up call (compilation excluded;
every new n compiles anew; the repeats interleave the cases so a varying load hits all alike), as wall-clock seconds (``*_s_*``) and as process CPU seconds
(``*_cpu_s_*``). By default every library runs on ONE thread (``--threads 1``: OpenBLAS and
XLA's CPU backend): the 2-core machine these figures are made on is shared, and there
multi-threaded BLAS spends more time waiting for its threads to be scheduled than computing
(a 1000 x 1000 Cholesky measured 0.07-2.5 s wall with default threads under load, 0.03 s on
one thread). ``--threads 0`` keeps the libraries' defaults. The machine's CPU count and load
average go into the JSON; the ratios are what to compare across machines.

    python -m benchmarks.gp_core --out results/          # writes results/gp_core.json (+ .png)
    python -m benchmarks.gp_core --sizes 500 2000 --repeats 5
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time


def _threads_from_argv(argv) -> int:
    for i, arg in enumerate(argv):
        if arg == "--threads" and i + 1 < len(argv):
            return int(argv[i + 1])
        if arg.startswith("--threads="):
            return int(arg.split("=", 1)[1])
    return 1


# Thread counts must be set before NumPy/JAX load their BLAS and XLA backends.
THREADS = _threads_from_argv(sys.argv) if __name__ == "__main__" else 0
if THREADS > 0:
    for var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(THREADS)
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") +
                               f" --xla_cpu_multi_thread_eigen={'false' if THREADS == 1 else 'true'}"
                               f" intra_op_parallelism_threads={THREADS}").strip()

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

jax.config.update("jax_enable_x64", True)

from drake_pigp.gp import GaussianProcess, SquaredExponential  # noqa: E402
from drake_pigp.gp.likelihood import naive_gaussian_log_likelihood  # noqa: E402


def _round_robin_times(cases, repeats):
    """Median (wall, CPU) seconds per case; the repeats interleave the cases (ABC ABC ...),
    so that every case sees the same share of a loaded machine."""
    for fn in cases.values():
        jax.block_until_ready(fn())  # warm-up / compile
    walls = {k: [] for k in cases}
    cpus = {k: [] for k in cases}
    for _ in range(repeats):
        for key, fn in cases.items():
            t0, c0 = time.perf_counter(), time.process_time()
            jax.block_until_ready(fn())
            walls[key].append(time.perf_counter() - t0)
            cpus[key].append(time.process_time() - c0)
    return {k: (float(np.median(walls[k])), float(np.median(cpus[k]))) for k in cases}


def _tinygp_model(theta, X, d):
    import tinygp

    ell = jnp.exp(theta[:d])
    var = jnp.exp(theta[d])
    noise = jnp.exp(theta[d + 1])
    # ARD the way tinygp documents it: scale the inputs, then an isotropic ExpSquared.
    kernel = var * tinygp.transforms.Linear(1.0 / ell, tinygp.kernels.ExpSquared())
    return tinygp.GaussianProcess(kernel, X, diag=noise**2)


def bench_size(n, d, m, repeats, with_naive=True, seed=0):
    rng = np.random.default_rng(seed)
    X = jnp.asarray(rng.uniform(0.0, 5.0, (n, d)))
    y = jnp.asarray(np.sin(X[:, 0]) * np.cos(X[:, 1]) + 0.1 * rng.standard_normal(n))
    Xs = jnp.asarray(rng.uniform(0.0, 5.0, (m, d)))
    gp = GaussianProcess(SquaredExponential(lengthscale=np.full(d, 1.2), variance=0.9), noise=0.1)
    theta = gp.to_vector()  # [log ℓ (d), log σ², log σ_n]: the same layout as _tinygp_model's

    ours = jax.jit(jax.value_and_grad(lambda th, X, y: gp.from_vector(th).log_marginal_likelihood(X, y)))
    peer = jax.jit(jax.value_and_grad(lambda th, X, y: _tinygp_model(th, X, d).log_probability(y)))

    def naive_fn(th, X, y):
        g = gp.from_vector(th)
        return naive_gaussian_log_likelihood(g.noisy_gram(X), y)

    naive = jax.jit(jax.value_and_grad(naive_fn))
    K = gp.noisy_gram(X)
    chol = jax.jit(jnp.linalg.cholesky)
    K_np = np.asarray(K)

    def floor():
        c, info = scipy.linalg.lapack.dpotrf(K_np, lower=1)
        scipy.linalg.lapack.dpotri(c, lower=1, overwrite_c=1)

    out = {}
    v_ours, g_ours = ours(theta, X, y)
    v_peer, g_peer = peer(theta, X, y)
    out[f"lml_abs_diff_vs_peer_n{n}"] = float(abs(v_ours - v_peer))
    out[f"grad_max_rel_diff_vs_peer_n{n}"] = float(np.max(np.abs(g_ours - g_peer) / np.abs(g_peer)))
    peer_predict = jax.jit(lambda th, X, y, Xs: _tinygp_model(th, X, d).predict(y, Xs, return_var=True))
    cases = {
        "cholesky": lambda: chol(K),
        "floor_potrf_potri": floor,
        "lml_grad_ours": lambda: ours(theta, X, y),
        "lml_grad_peer": lambda: peer(theta, X, y),
        "predict_ours": lambda: gp.condition(X, y).predict(Xs),
        "predict_peer": lambda: peer_predict(theta, X, y, Xs),
    }
    if with_naive:
        cases["lml_grad_naive"] = lambda: naive(theta, X, y)
    for key, (wall, cpu) in _round_robin_times(cases, repeats).items():
        out[f"{key}_s_n{n}"], out[f"{key}_cpu_s_n{n}"] = wall, cpu
    mo, vo = gp.condition(X, y).predict(Xs)
    mp, vp = peer_predict(theta, X, y, Xs)
    out[f"predict_mean_max_abs_diff_vs_peer_n{n}"] = float(np.max(np.abs(mo - mp)))

    for unit in ("s", "cpu_s"):
        tag = "" if unit == "s" else "_cpu"
        ours_t = out[f"lml_grad_ours_{unit}_n{n}"]
        out[f"lml_grad_over_cholesky{tag}_n{n}"] = ours_t / out[f"cholesky_{unit}_n{n}"]
        out[f"lml_grad_over_peer{tag}_n{n}"] = ours_t / out[f"lml_grad_peer_{unit}_n{n}"]
        out[f"floor_over_cholesky{tag}_n{n}"] = out[f"floor_potrf_potri_{unit}_n{n}"] / out[f"cholesky_{unit}_n{n}"]
        if with_naive:
            out[f"naive_over_cholesky{tag}_n{n}"] = out[f"lml_grad_naive_{unit}_n{n}"] / out[f"cholesky_{unit}_n{n}"]
        out[f"predict_over_peer{tag}_n{n}"] = out[f"predict_ours_{unit}_n{n}"] / out[f"predict_peer_{unit}_n{n}"]
    return out


def _plot(results, sizes, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = ["cholesky", "floor_potrf_potri", "ours", "peer", "naive"]
    keys = ["cholesky_s", "floor_potrf_potri_s", "lml_grad_ours_s", "lml_grad_peer_s", "lml_grad_naive_s"]
    fig, axes = plt.subplots(1, len(sizes), figsize=(4.5 * len(sizes), 3.6), squeeze=False)
    for ax, n in zip(axes[0], sizes):
        vals = [results.get(f"{k}_n{n}", np.nan) for k in keys]
        ax.bar(labels, vals, color=["0.6", "0.4", "tab:blue", "tab:orange", "tab:red"])
        ax.set_title(f"LML + gradient, n = {n}, d = {results['d']}")
        ax.set_ylabel("seconds (median)")
        ax.tick_params(axis="x", rotation=30)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 4000], help="numbers of training points n")
    parser.add_argument("--dim", type=int, default=4, help="input dimension d")
    parser.add_argument("--test-points", type=int, default=1000, help="prediction points m")
    parser.add_argument("--repeats", type=int, default=3, help="timed repeats per figure (median)")
    parser.add_argument("--threads", type=int, default=1,
                        help="BLAS/XLA threads (read before the imports; 0 = library defaults)")
    parser.add_argument("--naive-max-n", type=int, default=2000,
                        help="time the plain-autodiff baseline only up to this n (it is the slowest)")
    parser.add_argument("--out", type=pathlib.Path, default=None, help="directory for gp_core.json and gp_core.png")
    args = parser.parse_args(argv)

    import tinygp

    results = {
        "d": args.dim,
        "test_points": args.test_points,
        "repeats": args.repeats,
        "peer": f"tinygp {tinygp.__version__}",
        "jax_version": jax.__version__,
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_start": os.getloadavg()[0],
        "machine": platform.processor() or platform.machine(),
        "threads": THREADS if THREADS > 0 else "library default",
    }
    t_start = time.perf_counter()
    for n in args.sizes:
        print(f"n = {n} ...", flush=True)
        results.update(bench_size(n, args.dim, args.test_points, args.repeats, with_naive=n <= args.naive_max_n))
    results["total_wall_s"] = time.perf_counter() - t_start
    results["load_average_1min_at_end"] = os.getloadavg()[0]

    rows = [
        ("bare Cholesky [s]", "cholesky_s"),
        ("LAPACK dpotrf+dpotri [s]", "floor_potrf_potri_s"),
        ("LML+grad ours [s]", "lml_grad_ours_s"),
        ("LML+grad tinygp [s]", "lml_grad_peer_s"),
        ("LML+grad naive autodiff [s]", "lml_grad_naive_s"),
        ("ours / Cholesky", "lml_grad_over_cholesky"),
        ("ours / tinygp", "lml_grad_over_peer"),
        ("naive / Cholesky", "naive_over_cholesky"),
        ("ours / Cholesky (CPU time)", "lml_grad_over_cholesky_cpu"),
        ("ours / tinygp (CPU time)", "lml_grad_over_peer_cpu"),
        ("predict ours [s]", "predict_ours_s"),
        ("predict tinygp [s]", "predict_peer_s"),
        ("predict ours / tinygp", "predict_over_peer"),
        ("|LML ours - tinygp|", "lml_abs_diff_vs_peer"),
        ("max rel grad diff", "grad_max_rel_diff_vs_peer"),
    ]
    header = f"{'figure':32s}" + "".join(f"{'n=' + str(n):>14s}" for n in args.sizes)
    print(header)
    print("-" * len(header))
    for label, key in rows:
        cells = []
        for n in args.sizes:
            v = results.get(f"{key}_n{n}")
            cells.append(f"{v:14.3g}" if v is not None else f"{'-':>14s}")
        print(f"{label:32s}" + "".join(cells))
    print(f"(d = {args.dim}, m = {args.test_points}, median of {args.repeats}, {results['peer']}, "
          f"{results['cpu_count']} CPUs, load {results['load_average_1min_at_start']:.1f} -> "
          f"{results['load_average_1min_at_end']:.1f}, total {results['total_wall_s']:.0f} s)")

    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "gp_core.json").write_text(json.dumps(results, indent=2, sort_keys=True))
        _plot(results, args.sizes, args.out / "gp_core.png")
        print(f"wrote {args.out / 'gp_core.json'} and {args.out / 'gp_core.png'}")
    return results


if __name__ == "__main__":
    main()
