"""The momentum-observer study: excitation, identification, observers against Drake ground truth."""

import json
import pathlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drake_pigp.models.excitation import FourierTrajectory, random_fourier_trajectory
from drake_pigp.models.identification import fit_linear_parameters, friction_regressor


# --- excitation (closed forms, checked by central differences in the test only) ------------------
@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.0, 20.0))
def test_fourier_derivatives_are_consistent(seed, t):
    traj = random_fourier_trajectory(3, num_harmonics=4, base_frequency=0.7, rng=seed)
    h = 1e-5
    q_p, v_p, _ = traj(t + h)
    q_m, v_m, _ = traj(t - h)
    q, v, vdot = traj(t)
    # central differences: truncation O(h^2 * |q'''|) ~ 1e-9, round-off ~ 1e-16 / h ~ 1e-11
    np.testing.assert_allclose((q_p - q_m) / (2 * h), v, atol=1e-7)
    np.testing.assert_allclose((v_p - v_m) / (2 * h), vdot, atol=1e-7)


def test_fourier_is_periodic_and_scaled():
    traj = random_fourier_trajectory(7, num_harmonics=5, base_frequency=0.6, q0=np.arange(7.0),
                                     position_amplitude=0.5, velocity_limit=0.8, rng=1)
    a = traj(np.array([0.3, 1.1]))
    b = traj(np.array([0.3, 1.1]) + traj.period)
    for x, y in zip(a, b):
        np.testing.assert_allclose(x, y, atol=1e-10)
    q_range, v_range, _ = traj.bounds(20_000)
    # the scaling samples 2000 points per period: a smooth maximum is then missed by at most
    # 1/2 |f''| h^2 ~ 1/2 * 3 * (2 pi / 0.6 / 2000)^2 ~ 4e-5 (relative to amplitudes ~ 1)
    assert np.all(q_range <= 0.5 * (1 + 1e-4)) and np.all(v_range <= 0.8 * (1 + 1e-4))
    assert np.all((np.isclose(q_range, 0.5, rtol=1e-3)) | (np.isclose(v_range, 0.8, rtol=1e-3)))


def test_fourier_rejects_bad_input():
    with pytest.raises(ValueError, match="a, b"):
        FourierTrajectory(np.zeros(2), np.zeros((3, 2)), np.zeros((3, 2)), 1.0)
    with pytest.raises(ValueError, match="base_frequency"):
        FourierTrajectory(np.zeros(2), np.zeros((2, 2)), np.zeros((2, 2)), -1.0)


def test_nearby_trajectory_is_the_scaled_offset_series_a_phase_later():
    from drake_pigp.models.excitation import ShiftedTrajectory, nearby_trajectory

    traj = random_fourier_trajectory(3, num_harmonics=4, base_frequency=0.7, q0=[0.1, 0.2, 0.3], rng=4)
    near = nearby_trajectory(traj, amplitude_scale=0.9, offset=0.05, phase=0.25)
    assert isinstance(near, ShiftedTrajectory) and near.shift == pytest.approx(0.25 * traj.period)
    t = np.array([0.0, 0.4, 3.0])
    q, v, vdot = traj(t + 0.25 * traj.period)
    q_n, v_n, vdot_n = near(t)
    # the series is linear in its coefficients: q - q0 and its derivatives scale by 0.9
    np.testing.assert_allclose(q_n, 0.9 * (q - traj.q0) + traj.q0 + 0.05, atol=1e-12)
    np.testing.assert_allclose(v_n, 0.9 * v, atol=1e-12)
    np.testing.assert_allclose(vdot_n, 0.9 * vdot, atol=1e-12)
    with pytest.raises(TypeError, match="trajectory"):
        nearby_trajectory(lambda t: t)


def test_contact_pulses_are_seeded_and_refuse_bad_input():
    from drake_pigp.models.excitation import contact_pulses

    t = np.arange(0.0, 6.0, 1e-3)
    np.testing.assert_array_equal(contact_pulses(t, [1.0, 2.0], rng=5), contact_pulses(t, [1.0, 2.0], rng=5))
    assert not np.array_equal(contact_pulses(t, [1.0, 2.0], rng=5), contact_pulses(t, [1.0, 2.0], rng=6))
    with pytest.raises(ValueError, match="peak"):
        contact_pulses(t, [[1.0]], rng=0)
    with pytest.raises(ValueError, match="ramp"):
        contact_pulses(t, [1.0], rng=0, ramp=0.0)


# --- identification ------------------------------------------------------------------------------
def test_linear_identification_recovers_known_parameters():
    rng = np.random.default_rng(0)
    n, N = 400, 3
    Y = rng.standard_normal((n, N, 4))
    v = rng.standard_normal((n, N))
    F = friction_regressor(v, 0.02)
    theta = np.array([0.5, -0.2, 1.0, 0.3])
    fric = np.r_[0.8, 0.5, 0.2, 1.5, 1.0, 0.4]
    A = np.concatenate([Y, F], axis=2)
    y = A @ np.r_[theta, fric] + 0.01 * rng.standard_normal((n, N))
    fit = fit_linear_parameters(A, y, lower=np.r_[np.full(4, -np.inf), np.zeros(6)])
    # noise 0.01 on 1200 equations: parameter std ~ 0.01 / sqrt(400) = 5e-4; 5e-3 is 10 sigma.
    np.testing.assert_allclose(fit.params, np.r_[theta, fric], atol=5e-3)
    assert fit.rms == pytest.approx(0.01, rel=0.1)


def test_identification_respects_bounds_and_rejects_bad_shapes():
    rng = np.random.default_rng(1)
    Y = rng.standard_normal((50, 2, 2))
    y = Y @ np.array([-1.0, 2.0])
    fit = fit_linear_parameters(Y, y, lower=np.zeros(2))
    assert fit.params[0] >= 0.0
    with pytest.raises(ValueError, match="target"):
        fit_linear_parameters(Y, y[:, :1])
    with pytest.raises(ValueError, match="regressor"):
        fit_linear_parameters(Y[:, :, 0], y)


# --- the study's machinery on the Drake ground truth --------------------------------------------
@pytest.fixture(scope="module")
def exact_study():
    """A short study of the default truth (armature, Stribeck friction) without the L-GP fit: the
    exact model carries the armature through ``MultibodyModel(plant, context)``."""
    from diagrams import momentum_observer as mo

    results = mo.run(mo.make_scenario(0), duration=2.5, train_duration=4.0, include_lgp=False, include_exact=True)
    return mo.report(results), results


def test_exact_model_observer_beats_nominal_and_tracks_pulses(exact_study):
    figures, results = exact_study
    # the exact model is the simulated arm (armature from the plant context, Stribeck friction):
    # its inverse dynamics reproduce the logged motor torque to round-off
    assert figures["torque_rms_exact"] < 1e-9 and figures["mass_matrix_error_exact"] < 1e-12
    assert figures["torque_rms_parametric"] < figures["torque_rms_nominal"]
    # the exact model leaves only measurement noise (K_O * sigma_v * M ~ 0.05 N m) in r
    assert figures["std_exact"] < 0.25 * figures["std_nominal"]
    assert figures["std_exact_ext"] < figures["std_nominal_ext"]
    assert figures["std_exact"] < 0.15
    # with pulses, the exact observer is the first-order low pass dr/dt = K_O (tau_ext - r):
    # compare with that filter applied to the true tau_ext (exact discretisation at 1 ms).
    val = results.validations["_ext"]
    tau_ext, r = val.measured["tau_ext"], val.estimates
    assert np.abs(tau_ext).max() > 1.0  # there are pulses to see
    k_o, dt = figures["observer_gain"], 1e-3
    decay = np.exp(-k_o * dt)
    lag = np.zeros_like(tau_ext)
    for k in range(1, len(lag)):
        lag[k] = decay * lag[k - 1] + (1 - decay) * tau_ext[k - 1]
    err = r["exact"][: len(lag)] - lag[: len(r["exact"])]
    keep = val.measured["t"][: len(err)] >= 0.5
    # what is left is measurement noise through K_O (~0.05 N m) and the 1 ms hold of tau_m
    assert np.sqrt(np.mean(err[keep] ** 2)) < 0.15


def test_parametric_identification_improves_on_nominal(exact_study):
    figures, _ = exact_study
    # link scales + viscous/Coulomb friction absorb most of the armature and Stribeck effects
    assert figures["std_parametric"] < figures["std_nominal"]
    assert figures["identification_residual_rms"] < 0.5


def test_contact_pulses_are_smooth_and_bounded():
    from drake_pigp.models.excitation import contact_pulses

    t = np.arange(0.0, 10.0, 1e-3)
    tau = contact_pulses(t, [12, 12, 8, 8, 4, 2.5, 1.5], rng=3)
    assert tau.shape == (t.size, 7)
    assert np.all(np.abs(tau) <= np.array([12, 12, 8, 8, 4, 2.5, 1.5]) + 1e-12)
    assert np.all(tau[t < 1.5] == 0.0)
    # smooth onsets: the largest step between 1 ms samples is bounded by peak * pi / (2 ramp) * dt
    assert np.abs(np.diff(tau, axis=0)).max() < 12 * np.pi / (2 * 0.06) * 1e-3 + 1e-9


@pytest.mark.slow  # ~35 s, the L-GP fit and compilation; fast twins: exact_study, test_sparse_rows_replay_*
def test_diagram_smoke(tmp_path, quick_sparse_model):
    from diagrams import momentum_observer as mo

    mo.main(["--duration", "1.5", "--train-duration", "3", "--samples", "60", "--fit-samples", "40",
             "--restarts", "1", "--maxiter", "15", "--sparse-model", str(quick_sparse_model), "--out", str(tmp_path)])
    data = json.loads((tmp_path / "momentum_observer.json").read_text())
    for key in ("std_nominal", "std_parametric", "std_lgp_static", "std_lgp_adaptive", "std_lgp_median_gain",
                "std_lgp_sparse_log_static", "std_lgp_sparse_log_adaptive"):
        for suffix in ("", "_ext"):
            assert np.isfinite(data[key + suffix]) and data[key + suffix] >= 0
    # the control row holds, per joint, the adaptive gain's median outside contacts as a constant
    for suffix in ("", "_ext"):
        for j in range(1, 8):
            adaptive = data[f"adaptive_free_gain_median_joint{j}{suffix}"]
            assert 0 < adaptive <= data["observer_gain"]
            assert data[f"lgp_median_gain_free_gain_median_joint{j}{suffix}"] == pytest.approx(adaptive, rel=1e-9)
    assert data["adaptive_contact_gain"] == 80.0
    assert data["torque_z_rms_lgp_static"] > 0 and 0 < data["torque_error_slow_share_lgp_static"] <= 1
    assert np.isfinite(data["fit_time_s"])
    assert (tmp_path / "momentum_observer_free.png").exists()
    assert (tmp_path / "momentum_observer_ext.png").exists()


def test_discrepancy_validation_is_another_nearby_motion_with_its_own_noise():
    """The record the L-GP's δ is chosen on: the training series at 1.1x amplitude, q0 - 0.05 rad,
    half a period later; neither the training nor the reported validation, its own noise seed."""
    from diagrams.momentum_observer.scenario import make_scenario
    from drake_pigp.models.excitation import nearby_trajectory

    scenario = make_scenario(3)
    t = np.linspace(0.0, 8.0, 50)
    q_d = scenario.discrepancy_validation(t)[0]
    expected = nearby_trajectory(scenario.training, amplitude_scale=1.1, offset=-0.05, phase=0.5)(t)[0]
    np.testing.assert_array_equal(q_d, expected)
    for other in (scenario.training, scenario.validation, scenario.calibration):
        assert np.sqrt(np.mean((other(t)[0] - q_d) ** 2)) > 0.04
    seeds = scenario.measurement_seeds
    assert len(set(seeds.values())) == len(seeds)


def test_tuning_chooses_the_lowest_mean_relative_error_std():
    from diagrams.momentum_observer.tuning import grid_variants, select_settings, variant_scores

    variants = grid_variants({"reference_std": (0.05, 0.1), "contact_gain": (80.0,),
                              "acceleration_time_constant": (0.05,)})
    a, b = sorted(variants)  # sigma0.05, sigma0.1
    assert variants[a]["reference_std"] == 0.05 and len(variants) == 2
    base = {"std_lgp_static": 0.1, "std_lgp_static_ext": 1.0}
    seed1 = {**base, f"std_{a}": 0.05, f"std_{a}_ext": 0.6, f"std_{b}": 0.06, f"std_{b}_ext": 0.5}
    seed2 = {**base, f"std_{a}": 0.05, f"std_{a}_ext": 0.7, f"std_{b}": 0.04, f"std_{b}_ext": 0.8}
    assert variant_scores(seed1, variants)[a] == pytest.approx(0.5 + 0.6)
    # scores: a 1.1 and 1.2 (mean 1.15), b 1.1 and 1.25 (mean 1.175): a, though b wins on neither seed's free run
    seed2[f"std_{b}_ext"] = 0.85
    setting, table = select_settings([seed1, seed2], variants)
    assert setting == variants[a]
    assert table[b]["mean"] == pytest.approx((1.1 + 1.25) / 2)
    with pytest.raises(ValueError, match="grid"):
        grid_variants({"reference_std": (0.1,)})
    with pytest.raises(ValueError, match="per_seed_figures"):
        select_settings([], variants)


# --- the tuning's settings, the report's seeds, the robot-log sparse L-GP rows ------------------
def test_tuning_settings_round_trip_and_refuse_the_reported_seeds(tmp_path):
    from diagrams import momentum_observer as mo
    from diagrams.momentum_observer.tuning import (GRID, REPORTED_SEEDS, grid_edges, grid_variants, load_settings,
                                                   save_settings, select_settings, tune)

    variants = grid_variants({"reference_std": (0.05, 0.1), "contact_gain": (80.0,),
                              "acceleration_time_constant": (0.05,)})
    a, b = sorted(variants)
    figures = {"std_lgp_static": 0.1, "std_lgp_static_ext": 1.0,
               f"std_{a}": 0.05, f"std_{a}_ext": 0.6, f"std_{b}": 0.07, f"std_{b}_ext": 0.7}
    setting, table = select_settings([figures], variants)
    study = {"duration": 8.0, "train_duration": 15.0, "num_samples": 300, "gain": 20.0}
    path = tmp_path / "momentum_observer_tuning.json"
    written = save_settings(path, setting, table, [100, 101], study)
    assert written[f"score_{a}"] == pytest.approx(0.5 + 0.6)
    loaded, seeds, loaded_study = load_settings(path)
    assert loaded == {"reference_std": 0.05, "contact_gain": 80.0, "acceleration_time_constant": 0.05}
    assert seeds == [100, 101] and loaded_study == study
    assert grid_edges(loaded, GRID) == [] and grid_edges({**loaded, "contact_gain": 160.0}, GRID) == ["contact_gain"]
    # the report refuses a seed the settings were chosen on, before simulating anything
    with pytest.raises(ValueError, match="tuned on"):
        mo.main(["--settings", str(path), "--seeds", "3", "101", "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="reported"):
        tune(seeds=(100, REPORTED_SEEDS[0]))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"chosen_reference_std": 0.05}))
    with pytest.raises(ValueError, match="bad.json"):
        load_settings(bad)
    with pytest.raises(ValueError, match="could not read"):
        load_settings(tmp_path / "missing.json")


def test_seeds_are_space_or_comma_separated_and_dropped_from_the_per_seed_argv():
    from diagrams.momentum_observer import _drop_option
    from diagrams.momentum_observer.tuning import parse_seeds

    assert parse_seeds(["3", "4,5", "6, 7"]) == [3, 4, 5, 6, 7]
    with pytest.raises(ValueError, match="seeds"):
        parse_seeds(["3", "x"])
    argv = ["--seeds", "3", "4", "--out", "d", "--settings", "f.json", "--seed=2", "--gain", "20"]
    assert _drop_option(_drop_option(_drop_option(argv, "--seeds", nargs="+"), "--out"), "--seed") == \
        ["--settings", "f.json", "--gain", "20"]


def test_table_and_statement_report_means_spreads_and_paired_ratios():
    from diagrams.momentum_observer import adaptive_statement, aggregate, markdown_table

    per_seed = {}
    for seed, (static, adaptive, control) in {3: (0.12, 0.06, 0.061), 4: (0.13, 0.07, 0.069),
                                              5: (0.11, 0.05, 0.051)}.items():
        figures = {"seed": seed, "validation": "nearby"}
        for suffix in ("", "_ext"):
            figures.update({f"std_lgp_static{suffix}": static, f"std_lgp_adaptive{suffix}": adaptive,
                            f"std_lgp_median_gain{suffix}": control,
                            f"ratio_lgp_adaptive_over_lgp_static{suffix}": adaptive / static,
                            f"ratio_lgp_adaptive_over_lgp_median_gain{suffix}": adaptive / control,
                            f"ratio_lgp_median_gain_over_lgp_static{suffix}": control / static})
        per_seed[seed] = figures
    figures = aggregate(per_seed)
    assert figures["std_lgp_static"] == pytest.approx(0.12)
    assert figures["std_lgp_static_spread"] == pytest.approx(0.01)  # ddof 1
    table = markdown_table(figures)
    assert "| static L-GP-MO | 0.120 ± 0.010 | 0.120 ± 0.010 |" in table and "seeds 3,4,5" in table
    text = adaptive_statement(figures)
    # adaptive / static ~ 0.5 on every seed: lower; adaptive / control = 0.98, 1.01, 0.98: within 2 SE of 1
    lines = text.splitlines()
    assert "(lower by 5" in lines[0] and "no clear difference" in lines[2]
    # a consistent but tiny change is called immaterial
    for seed in per_seed:
        per_seed[seed]["ratio_lgp_adaptive_over_lgp_median_gain"] = 0.995 + 0.0005 * (seed - 4)
    assert "immaterial" in adaptive_statement(aggregate(per_seed)).splitlines()[2]
    assert "sparse" not in text  # no sparse rows, no sentence about them


def test_robot_log_arm_is_the_study_truth():
    """The sparse L-GP of the robot log (drake_pigp.plants.robot_log) models the study's "real" arm:
    the same damping, rotor inertia and drive friction on the same plant."""
    from diagrams.momentum_observer.scenario import RobotTruth
    from drake_pigp.plants import robot_log

    truth = RobotTruth()
    np.testing.assert_array_equal(truth.viscous, robot_log.DRIVE_VISCOUS)
    np.testing.assert_array_equal(truth.armature, robot_log.DRIVE_ROTOR_INERTIA)
    ours, log = truth.drive_friction(), robot_log.drive_friction()
    for name in ("coulomb", "stribeck", "width", "stribeck_velocity"):
        np.testing.assert_array_equal(getattr(ours, name), getattr(log, name))


def test_default_sparse_model_is_where_lgp_scale_saves_it():
    from benchmarks import lgp_scale
    from diagrams.momentum_observer import DEFAULT_SPARSE_MODEL

    results = pathlib.Path(lgp_scale.__file__).parent / "results" / "lgp_scale" / "models"
    assert DEFAULT_SPARSE_MODEL == lgp_scale.sparse_model_path(results, max(lgp_scale.SPARSE_SIZES))


@pytest.fixture(scope="module")
def quick_sparse_model(tmp_path_factory):
    """A tiny SparseLagrangianGP of a short robot log (initial hyperparameters, 12 inducing states;
    no training), saved like benchmarks.lgp_scale's."""
    from drake_pigp.models import LagrangianGP, SparseLagrangianGP
    from drake_pigp.plants.robot_log import simulate_robot_log

    log = simulate_robot_log(0.3, seed=0)
    hp = LagrangianGP.initial_hyperparameters(*log.arrays(), None, "viscous_coulomb", coulomb_width=0.02)
    model = SparseLagrangianGP.condition(hp, *log.arrays(), num_inducing=12)
    path = tmp_path_factory.mktemp("sparse") / "sparse_n301.npz"
    model.save(path)
    return path


def test_sparse_rows_replay_the_same_records_with_the_same_gains():
    """The sparse-model rows with a stand-in of known behaviour, the manufacturer model with a
    constant ``Σ_τ = σ_ref^2 I``: its static row is the nominal row, and its Σ-adaptive gain outside
    contacts is the gain law's ``K_0 / 2``."""
    from diagrams import momentum_observer as mo
    from diagrams.momentum_observer.models import nominal_model
    from drake_pigp.systems.evaluators import FrozenVariance

    scenario = mo.make_scenario(0)
    stand_in = FrozenVariance(nominal_model(scenario.nominal_scale), np.full(7, 0.05**2))
    results = mo.run(scenario, duration=0.5, train_duration=1.0, include_lgp=False, include_exact=False,
                     sparse_model=stand_in, reference_std=0.05)
    figures = mo.report(results)
    for suffix in ("", "_ext"):
        assert figures[f"std_lgp_sparse_log_static{suffix}"] == pytest.approx(figures[f"std_nominal{suffix}"],
                                                                              rel=1e-12)
        for j in range(1, 8):
            assert figures[f"lgp_sparse_log_adaptive_free_gain_median_joint{j}{suffix}"] == pytest.approx(
                figures["observer_gain"] / 2, rel=1e-9)
        assert figures[f"ratio_lgp_sparse_log_adaptive_over_lgp_sparse_log_static{suffix}"] == pytest.approx(
            figures[f"std_lgp_sparse_log_adaptive{suffix}"] / figures[f"std_lgp_sparse_log_static{suffix}"])
    assert all(figures[f"contact_free_residual_rms_lgp_sparse_log_joint{j}"] > 0 for j in range(1, 8))
    assert "std_lgp_static" not in figures and "torque_rms_lgp_sparse_log_adaptive" not in figures
    assert figures["torque_rms_lgp_sparse_log_static"] == pytest.approx(figures["torque_rms_nominal"], rel=1e-12)
    assert "static sparse L-GP-MO (log)" in mo.markdown_table(figures)
    with pytest.raises(ValueError, match="no file"):
        mo.load_sparse_model("/nonexistent/sparse_n100000.npz")
