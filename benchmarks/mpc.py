"""MPC per-step solve time and accuracy: ours (Drake MathematicalProgram) vs CasADi (issue 5).

1. Breathing MPC (the seed's shape: 6 task-space double integrators, horizon 30 at 4 ms, boxes
   on positions, velocities and accelerations) in closed loop with the exact model, starting
   on the breathing reference (amplitudes x 1.2) so that the z velocity box is active
   at the deep-breath peaks. Per step we time the controller's whole periodic update (port
   reads, linear-cost and bound updates, the six per-axis condensed OSQP solves through Drake,
   fallback logic) from its ``"status"`` port. The previous default (one sparse (x, u) program,
   Clarabel) runs in the same process for comparison (``breathing_sparse_clarabel_*``).
   Accuracy: every visited OCP is re-solved on the SPARSE formulation by Clarabel at tolerance
   1e-11 (the "tight solve", independent of the condensed fast path); ``breathing_u0_err`` is
   the largest first-input deviation over the run, and the closed-loop constraint violations
   are measured on every step.
2. The same OCPs (same initial states and references) in CasADi: IPOPT on the sparse
   multiple-shooting NLP (exact Hessian, warm-started from the previous solution) and CasADi's
   QP interfaces -- qpOASES on the condensed (input-only) QP, the same split into the six
   decoupled per-axis QPs, and OSQP (eps 1e-6, polished, warm-started) on the sparse QP. Each
   CasADi answer is checked against the tight solve (so that it is the same OCP);
   ``casadi_qp_over_ours``'s numerator is the fastest QP formulation whose first input is within
   the issue's 1e-4 of the tight solve (``casadi_qp_best`` names it).
3. Unicycle RTI MPC (horizon 20 at 50 ms, seed model ``x1' = u1 sin x3, x2' = u1 cos x3,
   x3' = u2``, RK4), tracking a periodic path in closed loop; against CasADi + IPOPT on the
   same NLP.

Run: ``python -m benchmarks.mpc --out out/bench`` (default < 2 min on 2 cores).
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

from drake_pigp.models.breathing import DEFAULT_PATIENT, lujan, lujan_derivative  # noqa: E402
from drake_pigp.control import CondensedQP  # noqa: E402
from drake_pigp.systems.mpc import MpcStatus  # noqa: E402
from diagrams.breathing_compensation import (  # noqa: E402
    A_MAX, HORIZON, P_BOX, PERIOD, V_MAX, make_breathing_mpc, task_space_model)

TIGHT = {"tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11, "tol_ktratio": 1e-9}


DEEP_BREATH = 1.2  # amplitude factor: the z velocity box is active at the breathing peaks


def breathing_reference(t0, N=HORIZON, h=PERIOD):
    """Noise-free Lujan motion of the default patient breathing deeply (amplitudes x 1.2, no
    drift) and its velocity (closed form), shifted so that the motion at t = 0 is the origin."""
    t = t0 + np.arange(N + 1) * h
    tau, axes, k = DEFAULT_PATIENT.tau, DEFAULT_PATIENT.axes, DEEP_BREATH
    p = np.stack([lujan(t, ax.z0, k * ax.b, tau, ax.n, ax.phi)
                  - lujan(0.0, ax.z0, k * ax.b, tau, ax.n, ax.phi) for ax in axes], 1)
    v = np.stack([lujan_derivative(t, k * ax.b, tau, ax.n, ax.phi) for ax in axes], 1)
    return np.hstack([p, v])  # (N+1, 12)


def solve_floor_ms(repeats=300):
    """Drake's per-``Solve`` overhead floor: OSQP on a 1-variable box QP, pre-created solver."""
    from pydrake.solvers import MathematicalProgram, OsqpSolver, SolverOptions

    prog = MathematicalProgram()
    z = prog.NewContinuousVariables(1)
    prog.AddQuadraticCost(np.eye(1), np.zeros(1), z, is_convex=True)
    prog.AddBoundingBoxConstraint(-1.0, 1.0, z)
    solver, options = OsqpSolver(), SolverOptions()
    options.SetOption(solver.solver_id(), "polishing", 0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        solver.Solve(prog, None, options)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


def shifted(sol):
    """A solution's plan shifted by one stage (last stage repeated): the next step's guess."""
    return (np.vstack([sol.states[1:], sol.states[-1:]]),
            np.vstack([sol.inputs[1:], sol.inputs[-1:]]))


def stats(ms):
    ms = np.asarray(ms)
    return float(np.median(ms)), float(np.percentile(ms, 99)), float(ms.max())


def run_ours(mpc, steps, x0):
    """Closed loop through the Drake system's periodic update; returns times and the OCPs seen."""
    A, B = task_space_model()
    ctx = mpc.CreateDefaultContext()
    x = x0.copy()
    times, xs, refs, us, codes, fallbacks, iters, qps = [], [], [], [], [], [], [], []
    for k in range(steps):
        ref = breathing_reference(k * PERIOD)
        mpc.GetInputPort("state").FixValue(ctx, x)
        mpc.GetInputPort("reference").FixValue(ctx, ref.ravel())
        values = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
        ctx.SetDiscreteState(values)
        status = values.get_vector(1).value()
        u = values.get_vector(0).value().copy()
        times.append(status[MpcStatus.SOLVE_TIME] * 1e3)
        codes.append(status[MpcStatus.CODE])
        iters.append(status[MpcStatus.ITERATIONS])
        fallbacks.append(status[MpcStatus.FALLBACK])
        qps.append(status[MpcStatus.QP_SOLVES])
        xs.append(x.copy()), refs.append(ref), us.append(u)
        x = A @ x + B @ u
    xs.append(x)
    return dict(ms=np.array(times), x=np.array(xs), ref=np.array(refs), u=np.array(us),
                codes=np.array(codes), fallbacks=np.array(fallbacks), iters=np.array(iters),
                qp_solves=np.array(qps))


def violations(x, u):
    """Largest closed-loop excess over the boxes (centre 0): states at steps 1.., inputs."""
    bound = np.concatenate([P_BOX, V_MAX])
    state_v = np.abs(x[1:]) - bound
    input_v = np.abs(u) - A_MAX
    return float(state_v.max()), float(input_v.max())


# ------------------------------------------------------------------ CasADi formulations
def casadi_breathing(run, subset, warm=True):
    import casadi as ca

    A, B = task_space_model()
    ocp = make_breathing_mpc().ocp
    N, nx, nu = HORIZON, 12, 6
    Qd, Rd, P = np.diag(ocp.Q), np.diag(ocp.R), np.asarray(ocp.P)
    x_lo, x_hi = np.concatenate([-P_BOX, -V_MAX]), np.concatenate([P_BOX, V_MAX])
    out = {}

    # (a) IPOPT on the sparse multiple-shooting NLP
    opti = ca.Opti()
    X = opti.variable(nx, N + 1)
    U = opti.variable(nu, N)
    x0p = opti.parameter(nx)
    refp = opti.parameter(nx, N + 1)
    J = 0
    for i in range(N):
        e = X[:, i] - refp[:, i]
        J += ca.sumsqr(ca.sqrt(Qd) * e) + ca.sumsqr(ca.sqrt(Rd) * U[:, i])
        opti.subject_to(X[:, i + 1] == ca.DM(A) @ X[:, i] + ca.DM(B) @ U[:, i])
        opti.subject_to(opti.bounded(x_lo, X[:, i + 1], x_hi))
        opti.subject_to(opti.bounded(-A_MAX, U[:, i], A_MAX))
    eN = X[:, N] - refp[:, N]
    J += ca.bilin(ca.DM(P), eN, eN)
    opti.subject_to(X[:, 0] == x0p)
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "tol": 1e-8, "sb": "yes", "warm_start_init_point": "yes"})
    times, u0 = [], []
    for k in subset:
        opti.set_value(x0p, run["x"][k])
        opti.set_value(refp, run["ref"][k].T)
        t0 = time.perf_counter()
        sol = opti.solve()
        times.append((time.perf_counter() - t0) * 1e3)
        u0.append(np.asarray(sol.value(U[:, 0])).ravel())
        if warm:
            opti.set_initial(X, sol.value(X))
            opti.set_initial(U, sol.value(U))
    out["ipopt"] = (np.array(times), np.array(u0))

    # (b) condensed QP, qpOASES: X_{1..N} = Phi x0 + Gam U
    Phi = np.zeros((N * nx, nx))
    Gam = np.zeros((N * nx, N * nu))
    Ak = np.eye(nx)
    for i in range(N):
        Ak = A @ Ak
        Phi[i * nx:(i + 1) * nx] = Ak
        for j in range(i + 1):
            Gam[i * nx:(i + 1) * nx, j * nu:(j + 1) * nu] = np.linalg.matrix_power(A, i - j) @ B
    Qbar = np.zeros((N * nx, N * nx))
    for i in range(N - 1):
        Qbar[i * nx:(i + 1) * nx, i * nx:(i + 1) * nx] = np.diag(Qd)
    Qbar[(N - 1) * nx:, (N - 1) * nx:] = P
    H = 2 * (Gam.T @ Qbar @ Gam + np.kron(np.eye(N), np.diag(Rd)))
    H = 0.5 * (H + H.T)
    H[np.abs(H) < 1e-14 * np.abs(H).max()] = 0.0
    Gam_s = Gam.copy()
    Gam_s[np.abs(Gam_s) < 1e-16] = 0.0
    Hs, As = ca.DM(H).sparsity(), ca.DM(Gam_s).sparsity()
    # (qpOASES' dense mode was ~7x slower than its sparse mode here; not repeated)
    for name, plugin, opts in [("qpoases", "qpoases", {"printLevel": "none", "sparse": True,
                                                     "error_on_fail": False})]:
        solver = ca.conic("qp", plugin, {"h": Hs, "a": As}, opts)
        times, u0 = [], []
        Hdm, Adm = ca.DM(H), ca.DM(Gam_s)
        for k in subset:
            x0, ref = run["x"][k], run["ref"][k]
            t0 = time.perf_counter()
            free = Phi @ x0 - ref[1:].ravel()
            g = 2 * Gam.T @ (Qbar @ free)
            r = solver(h=Hdm, g=g, a=Adm, lba=np.tile(x_lo, N) - Phi @ x0,
                       uba=np.tile(x_hi, N) - Phi @ x0, lbx=np.tile(-A_MAX, N),
                       ubx=np.tile(A_MAX, N))
            u = np.asarray(r["x"]).ravel()[:nu]
            times.append((time.perf_counter() - t0) * 1e3)
            u0.append(u)
        out[name] = (np.array(times), np.array(u0))

    # (b') the same condensed QP split per axis (the six axes are decoupled: 6 dense QPs of 30
    # inputs each, one qpOASES instance per axis), the structure-exploiting formulation
    axis_solvers = []
    for a in range(6):
        idx = np.concatenate([np.arange(i * nx, (i + 1) * nx)[[a, 6 + a]] for i in range(N)])
        cols = np.arange(N) * nu + a
        Ga = Gam[np.ix_(idx, cols)]
        Qa = Qbar[np.ix_(idx, idx)]
        Ha = 2 * (Ga.T @ Qa @ Ga + Rd[a] * np.eye(N))
        Ha = 0.5 * (Ha + Ha.T)
        solver_a = ca.conic("qp", "qpoases", {"h": ca.DM(Ha).sparsity(), "a": ca.DM(Ga).sparsity()},
                            {"printLevel": "none", "error_on_fail": False})
        axis_solvers.append((idx, cols, Ga, Qa, ca.DM(Ha), ca.DM(Ga), solver_a))
    times, u0 = [], []
    for k in subset:
        x0, ref = run["x"][k], run["ref"][k]
        t0 = time.perf_counter()
        free = Phi @ x0 - ref[1:].ravel()
        lo_all, hi_all = np.tile(x_lo, N) - Phi @ x0, np.tile(x_hi, N) - Phi @ x0
        u = np.zeros(nu)
        for a, (idx, cols, Ga, Qa, Hdm_a, Gdm_a, solver_a) in enumerate(axis_solvers):
            g = 2 * Ga.T @ (Qa @ free[idx])
            r = solver_a(h=Hdm_a, g=g, a=Gdm_a, lba=lo_all[idx], uba=hi_all[idx],
                         lbx=np.full(N, -A_MAX[a]), ubx=np.full(N, A_MAX[a]))
            u[a] = float(r["x"][0])
        times.append((time.perf_counter() - t0) * 1e3)
        u0.append(u)
    out["qpoases_per_axis"] = (np.array(times), np.array(u0))

    # (c) sparse QP in (x, u), OSQP through CasADi's conic (tolerances as ours)
    nz = (N + 1) * nx + N * nu
    Hq = np.zeros((nz, nz))
    for i in range(N + 1):
        Hq[i * nx:(i + 1) * nx, i * nx:(i + 1) * nx] = 2 * (P if i == N else np.diag(Qd))
    for i in range(N):
        o = (N + 1) * nx + i * nu
        Hq[o:o + nu, o:o + nu] = 2 * np.diag(Rd)
    Aeq = np.zeros((N * nx, nz))
    for i in range(N):
        Aeq[i * nx:(i + 1) * nx, i * nx:(i + 1) * nx] = A
        Aeq[i * nx:(i + 1) * nx, (i + 1) * nx:(i + 2) * nx] = -np.eye(nx)
        Aeq[i * nx:(i + 1) * nx, (N + 1) * nx + i * nu:(N + 1) * nx + (i + 1) * nu] = B
    Aq = np.vstack([Aeq, np.eye(nz)])
    Hq_s, Aq_s = ca.DM(Hq).sparsity(), ca.DM(Aq).sparsity()
    # sparse DMs (dense ones made CasADi's OSQP interface take seconds per call)
    import scipy.sparse as sps

    Hq_dm, Aq_dm = ca.DM(sps.csc_matrix(np.triu(Hq) + np.tril(Hq, -1))), ca.DM(sps.csc_matrix(Aq))
    Hq_s, Aq_s = Hq_dm.sparsity(), Aq_dm.sparsity()
    solver = ca.conic("qp", "osqp", {"h": Hq_s, "a": Aq_s},
                      {"osqp": {"verbose": False, "eps_abs": 1e-6, "eps_rel": 1e-6,
                                "polishing": True, "max_iter": 20000},
                       "error_on_fail": False, "warm_start_primal": True})
    times, u0 = [], []
    lbz = np.concatenate([np.zeros(nx), np.tile(x_lo, N), np.tile(-A_MAX, N)])
    ubz = np.concatenate([np.zeros(nx), np.tile(x_hi, N), np.tile(A_MAX, N)])
    for k in subset:
        x0, ref = run["x"][k], run["ref"][k]
        t0 = time.perf_counter()
        g = np.zeros(nz)
        for i in range(N + 1):
            W = P if i == N else np.diag(Qd)
            g[i * nx:(i + 1) * nx] = -2 * W @ ref[i]
        lbz[:nx] = x0
        ubz[:nx] = x0
        lba = np.concatenate([np.zeros(N * nx), lbz])
        uba = np.concatenate([np.zeros(N * nx), ubz])
        r = solver(h=Hq_dm, g=g, a=Aq_dm, lba=lba, uba=uba)
        z = np.asarray(r["x"]).ravel()
        times.append((time.perf_counter() - t0) * 1e3)
        u0.append(z[(N + 1) * nx:(N + 1) * nx + nu])
    out["osqp"] = (np.array(times), np.array(u0))
    return out


def unicycle(x, u):
    return jnp.array([u[0] * jnp.sin(x[2]), u[0] * jnp.cos(x[2]), u[1]])


def unicycle_path(t):
    """A periodic target path (figure eight, period 2 pi / 0.4 s)."""
    w = 0.4
    return np.stack([np.sin(w * t), 0.5 * np.sin(2 * w * t)], -1)


def run_unicycle(steps, N=20, h=0.05):
    from drake_pigp.systems.mpc import ModelPredictiveController

    mpc = ModelPredictiveController.from_dynamics(
        unicycle, 3, 2, N, h, np.eye(2) * 10.0, np.eye(2) * 0.05, output_map=lambda x: x[:2],
        u_bounds=([0.0, -2.0], [1.5, 2.0]), continuous=True, rk4_substeps=1)
    ctx = mpc.CreateDefaultContext()
    x = np.array([0.0, -0.1, 0.8])
    times, errs, xs, refs, fall = [], [], [], [], []
    for k in range(steps):
        ref = unicycle_path(k * h + np.arange(N + 1) * h)
        mpc.GetInputPort("state").FixValue(ctx, x)
        mpc.GetInputPort("reference").FixValue(ctx, ref.ravel())
        values = mpc.EvalUniquePeriodicDiscreteUpdate(ctx)
        ctx.SetDiscreteState(values)
        status = values.get_vector(1).value()
        if k > 0:  # the first step runs the initial SQP iterations (no plan to shift yet)
            times.append(status[MpcStatus.SOLVE_TIME] * 1e3)
        fall.append(status[MpcStatus.FALLBACK])
        xs.append(x.copy()), refs.append(ref)
        u = values.get_vector(0).value()
        for _ in range(10):
            x = x + h / 10 * np.asarray(unicycle(x, u))
        errs.append(np.linalg.norm(x[:2] - ref[1]))
    return dict(ms=np.array(times), err=np.array(errs), x=np.array(xs), ref=np.array(refs),
                fallbacks=np.array(fall), mpc=mpc, h=h, N=N)


def casadi_unicycle(run, subset):
    import casadi as ca

    N, h = run["N"], run["h"]
    opti = ca.Opti()
    X = opti.variable(3, N + 1)
    U = opti.variable(2, N)
    x0p, refp = opti.parameter(3), opti.parameter(2, N + 1)

    def f(x, u):
        return ca.vertcat(u[0] * ca.sin(x[2]), u[0] * ca.cos(x[2]), u[1])

    J = 0
    for i in range(N):
        x, u = X[:, i], U[:, i]
        k1 = f(x, u)
        k2 = f(x + h / 2 * k1, u)
        k3 = f(x + h / 2 * k2, u)
        k4 = f(x + h * k3, u)
        opti.subject_to(X[:, i + 1] == x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
        J += 10 * ca.sumsqr(X[:2, i] - refp[:, i]) + 0.05 * ca.sumsqr(U[:, i])
        opti.subject_to(opti.bounded(ca.DM([0.0, -2.0]), U[:, i], ca.DM([1.5, 2.0])))
    J += 10 * ca.sumsqr(X[:2, N] - refp[:, N])
    opti.subject_to(X[:, 0] == x0p)
    opti.minimize(J)
    opti.solver("ipopt", {"print_time": False},
                {"print_level": 0, "tol": 1e-8, "sb": "yes", "warm_start_init_point": "yes"})
    times = []
    for k in subset:
        opti.set_value(x0p, run["x"][k])
        opti.set_value(refp, run["ref"][k].T)
        t0 = time.perf_counter()
        sol = opti.solve()
        times.append((time.perf_counter() - t0) * 1e3)
        opti.set_initial(X, sol.value(X))
        opti.set_initial(U, sol.value(U))
    return np.array(times)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=1000, help="breathing MPC steps (4 ms)")
    parser.add_argument("--sparse-steps", type=int, default=300,
                        help="breathing MPC steps with the sparse Clarabel program (the old "
                             "default) for comparison")
    parser.add_argument("--peer-steps", type=int, default=100,
                        help="steps (besides the first 50) re-solved by the tight solver")
    parser.add_argument("--casadi-steps", type=int, default=60,
                        help="OCPs (from the tight-solve subset) re-solved by each CasADi solver")
    parser.add_argument("--unicycle-steps", type=int, default=200)
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)

    t_start = time.perf_counter()
    x0 = breathing_reference(0.0)[0].copy()  # the needle starts on the patient
    def say(msg):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    run_ours(make_breathing_mpc(), 20, x0)  # JIT/first-solve warm-up outside the timed run
    mpc = make_breathing_mpc()
    say(f"breathing MPC ({type(mpc.strategy).__name__}, {len(mpc.strategy.blocks)} blocks, "
        f"{mpc.strategy.solver}, the "
        f"default), {args.steps} steps ...")
    run = run_ours(mpc, args.steps, x0)
    say(f"breathing MPC, OSQP on every block (unconstrained_first=False), {args.steps} steps ...")
    run_ours(make_breathing_mpc(unconstrained_first=False), 20, x0)
    run_osqp = run_ours(make_breathing_mpc(unconstrained_first=False), args.steps, x0)
    say(f"breathing MPC, sparse program with Clarabel, {args.sparse_steps} steps ...")
    run_ours(make_breathing_mpc(solver="clarabel", formulation="sparse"), 20, x0)
    run_sparse = run_ours(make_breathing_mpc(solver="clarabel", formulation="sparse"),
                          args.sparse_steps, x0)
    # profile of the same steps (a separate pass, so that the timed run carries no probes):
    # where one step's time goes
    strategy = mpc.strategy
    prof_strategy = CondensedQP(strategy.ocp, strategy.solver, strategy.solver_options,
                                record_profile=True)
    prof, guess = [], None
    for k in range(min(300, args.steps)):
        t0 = time.perf_counter()
        sol = prof_strategy.solve(run["x"][k], run["ref"][k], guess=guess)
        prof.append([time.perf_counter() - t0, sol.profile["solve_wall_s"],
                     sol.profile["solver_own_s"], sol.profile["solver_setup_s"]])
        guess = shifted(sol)  # the warm start the controller passes
    prof = np.median(np.array(prof), 0) * 1e3  # [step, Solve wall, solver own, solver setup]
    sv, iv = violations(run["x"], run["u"])
    med, p99, mx = stats(run["ms"])
    # the transient (first 100 steps) and evenly spread steps: where errors are largest
    subset = np.unique(np.concatenate([np.arange(min(50, args.steps)),
                                       np.linspace(0, args.steps - 1, args.peer_steps).astype(int)]))
    sparse_subset = subset[subset < args.sparse_steps]
    say(f"tight re-solves of {len(subset)} visited OCPs ...")
    tight = make_breathing_mpc(solver="clarabel", solver_options=TIGHT, formulation="sparse")
    u_tight, t_clar = [], []  # noqa: F841
    for k in subset:
        sol = tight.strategy.solve(run["x"][k], run["ref"][k])
        assert sol.success, f"tight solve failed at step {k}: {sol.code}"
        u_tight.append(sol.inputs[0])
    u_tight = np.array(u_tight)
    u0_err = float(np.abs(run["u"][subset] - u_tight).max())
    # the sparse program's first inputs on the OCPs its own loop visited, against the tight solve
    u_tight_sparse = np.array([tight.strategy.solve(run_sparse["x"][k],
                                                     run_sparse["ref"][k]).inputs[0]
                               for k in sparse_subset])
    sparse_u0_err = float(np.abs(run_sparse["u"][sparse_subset] - u_tight_sparse).max())
    del t_clar
    try:
        import casadi  # noqa: F401
        have_casadi = True
    except ImportError:
        have_casadi = False
    cas_idx = np.linspace(0, len(subset) - 1, min(args.casadi_steps, len(subset))).astype(int)
    cas_subset = subset[cas_idx]
    if have_casadi:
        say("CasADi: IPOPT, qpOASES (condensed), OSQP (sparse) on the same OCPs ...")
        peers = casadi_breathing(run, cas_subset)
    else:
        say("CasADi is not installed: the casadi_* figures are skipped")
        peers = {}
    figures = {
        "breathing_median_ms": med, "breathing_p99_ms": p99, "breathing_max_ms": mx,
        "breathing_steps": int(args.steps), "breathing_period_ms": PERIOD * 1e3,
        "breathing_u0_err": u0_err,
        "breathing_state_violation": sv, "breathing_input_violation": iv,
        "breathing_fallback_steps": int(np.sum(run["fallbacks"] > 0)),
        "breathing_solver": mpc.strategy.solver,
        "breathing_formulation": type(mpc.strategy).__name__,
        "breathing_blocks": len(mpc.strategy.blocks),
        "breathing_iterations_median": float(np.median(run["iters"])),
        # steps where some axis had an active constraint (its QP went to OSQP), and the
        # per-step number of such axes
        "breathing_constrained_steps_fraction": float(np.mean(run["qp_solves"] > 0)),
        "breathing_qp_solves_mean": float(np.mean(run["qp_solves"])),
        "breathing_osqp_only_median_ms": stats(run_osqp["ms"])[0],
        "breathing_osqp_only_p99_ms": stats(run_osqp["ms"])[1],
        "breathing_osqp_only_over_ours": stats(run_osqp["ms"])[0] / med,
        # medians per step, summed over the step's Solves: the six unconstrained-minimiser
        # solves (no solver details: their whole call counts as the solver's own time) and the
        # OSQP solves of the axes with an active bound
        "profile_step_ms": float(prof[0]),
        "profile_drake_solve_ms": float(prof[1]),
        "profile_osqp_own_ms": float(prof[2]),
        "profile_osqp_setup_ms": float(prof[3]),
        "profile_drake_conversion_ms": float(prof[1] - prof[2]),
        "profile_python_updates_ms": float(prof[0] - prof[1]),
        "profile_solve_floor_ms": float(solve_floor_ms()),
        "breathing_sparse_clarabel_median_ms": stats(run_sparse["ms"])[0],
        "breathing_sparse_clarabel_p99_ms": stats(run_sparse["ms"])[1],
        "breathing_sparse_clarabel_u0_err": sparse_u0_err,
        "breathing_sparse_clarabel_state_violation": violations(run_sparse["x"],
                                                                run_sparse["u"])[0],
        "breathing_velocity_box_use": float(np.max(np.abs(run["x"][:, 6:]) / V_MAX)),
    }
    qp_best = None
    for name, (ms, u0) in peers.items():
        figures[f"casadi_{name}_median_ms"] = float(np.median(ms))
        figures[f"casadi_{name}_u0_err"] = float(np.abs(u0 - u_tight[cas_idx]).max())
        accurate = np.abs(u0 - u_tight[cas_idx]).max() <= 1e-4  # the accuracy bar
        if name != "ipopt" and accurate and (qp_best is None
                                             or np.median(ms) < np.median(peers[qp_best][0])):
            qp_best = name
    if have_casadi:
        ours_sub = np.median(run["ms"][cas_subset])
        figures["casadi_over_ours"] = float(np.median(peers["ipopt"][0]) / ours_sub)
        figures["casadi_qp_best"] = qp_best
        figures["casadi_qp_over_ours"] = float(np.median(peers[qp_best][0]) / ours_sub)

    say(f"unicycle RTI, {args.unicycle_steps} steps, and CasADi + IPOPT ...")
    run_unicycle(3)  # warm-up (JIT)
    uni = run_unicycle(args.unicycle_steps)
    umed, up99, umax = stats(uni["ms"])
    ipopt_uni = (casadi_unicycle(uni, np.arange(1, min(args.unicycle_steps, 60)))
                 if have_casadi else None)
    figures.update({
        "unicycle_median_ms": umed, "unicycle_p99_ms": up99, "unicycle_max_ms": umax,
        "unicycle_period_ms": uni["h"] * 1e3, "unicycle_horizon": uni["N"],
        "unicycle_tracking_err_final_m": float(np.mean(uni["err"][-50:])),
        "unicycle_fallback_steps": int(np.sum(uni["fallbacks"] > 0)),
        "wall_s": time.perf_counter() - t_start,
    })
    if have_casadi:
        figures.update({
            "unicycle_casadi_ipopt_median_ms": float(np.median(ipopt_uni)),
            "unicycle_casadi_over_ours": float(np.median(ipopt_uni) / umed),
        })
    width = max(len(k) for k in figures)
    print("\nbenchmarks.mpc")
    print("-" * (width + 16))
    for key, value in figures.items():
        text = f"{value:.4g}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {text}")
    print("-" * (width + 16))
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "mpc.json").write_text(json.dumps(figures, indent=2) + "\n")
        print(f"wrote {args.out / 'mpc.json'}")
    return figures


if __name__ == "__main__":
    main()
