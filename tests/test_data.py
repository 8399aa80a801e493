"""Dataset validation, exact npz/CSV round trips and the DeLaN character split."""

import numpy as np
import pytest

from drake_pigp.data import DELAN_TEST_CHARACTERS, Dataset, load_delan_character


def _random_dataset(n=13, N=3, seed=0):
    rng = np.random.default_rng(seed)
    return Dataset(*(rng.standard_normal((n, N)) * 10.0 ** rng.uniform(-8, 8) for _ in range(4)))


def test_validation_names_the_argument():
    good = np.zeros((4, 2))
    with pytest.raises(ValueError, match="vdot"):
        Dataset(good, good, np.zeros((4, 3)), good)
    with pytest.raises(ValueError, match="tau"):
        Dataset(good, good, good, np.zeros((5, 2)))
    bad = good.copy()
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="v: expected finite"):
        Dataset(good, bad, good, good)
    with pytest.raises(ValueError, match="q: expected a 2-D"):
        Dataset(np.zeros(4), good, good, good)
    with pytest.raises(TypeError, match="q"):
        Dataset("abc", good, good, good)
    with pytest.raises(ValueError, match="extras"):
        Dataset(good, good, good, good, {"m": np.zeros(3)})


def test_does_not_freeze_the_callers_arrays():
    q = np.zeros((3, 2))
    ds = Dataset(q, q, q, q)
    assert q.flags.writeable
    q[0, 0] = 1.0  # the caller's array stays writable ...
    assert ds.q[0, 0] == 0.0  # ... and the dataset holds its own copy


def test_npz_round_trip_is_exact(tmp_path):
    ds = _random_dataset()
    ds = Dataset(*ds.arrays(), {"mass_matrix": np.random.default_rng(1).standard_normal((13, 3, 3))})
    ds.save_npz(tmp_path / "d.npz")
    back = Dataset.load_npz(tmp_path / "d.npz")
    assert back == ds
    assert all(np.array_equal(a, b) for a, b in zip(back.arrays(), ds.arrays()))


def test_csv_round_trip_is_exact(tmp_path):
    ds = _random_dataset(N=2)
    ds.save_csv(tmp_path / "d.csv")
    back = Dataset.load_csv(tmp_path / "d.csv")
    assert all(np.array_equal(a, b) for a, b in zip(back.arrays(), ds.arrays()))


def test_corrupt_and_foreign_files_are_rejected(tmp_path):
    (tmp_path / "junk.npz").write_bytes(b"not a zip file at all")
    with pytest.raises(ValueError, match="corrupt|could not read"):
        Dataset.load_npz(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", x=np.zeros(3))
    with pytest.raises(ValueError, match="not a drake_pigp Dataset"):
        Dataset.load_npz(tmp_path / "other.npz")
    (tmp_path / "bad.csv").write_text("a,b,c\n1,2,3\n")
    with pytest.raises(ValueError, match="header"):
        Dataset.load_csv(tmp_path / "bad.csv")


def test_delan_split(delan_path):
    split = load_delan_character(delan_path)
    raw = np.load(delan_path)
    labels = [str(s) for s in raw["labels"]]
    assert len(labels) == 20 and split.test_characters == DELAN_TEST_CHARACTERS
    test_n = sum(split.characters[c].num_samples for c in DELAN_TEST_CHARACTERS)
    assert split.test.num_samples == test_n
    assert split.train.num_samples + split.test.num_samples == raw["qp"].shape[0] == 2913
    assert set(split.train.extras["label"]) == set(labels) - set(DELAN_TEST_CHARACTERS)
    assert set(split.test.extras["label"]) == set(DELAN_TEST_CHARACTERS)
    # per-character slices by offsets
    i = labels.index("e")
    e = split.characters["e"]
    np.testing.assert_array_equal(e.q, raw["qp"][raw["offsets"][i]:raw["offsets"][i + 1]])
    # ground-truth decomposition tau = m + c + g carried through (exact up to rounding)
    for part in (split.train, split.test):
        x = part.extras
        assert np.max(np.abs(part.tau - x["m"] - x["c"] - x["g"])) < 1e-12
        np.testing.assert_allclose(np.einsum("nij,nj->ni", x["mass_matrix"], part.vdot), x["m"], atol=1e-9)


def test_from_logs_matches_the_plant_it_logged():
    """A Drake simulation's VectorLogs become a Dataset whose torques satisfy the plant's own
    inverse dynamics (M vdot + C v - tau_g = tau, no damping) to round-off."""
    from pydrake.systems.analysis import Simulator
    from pydrake.systems.framework import DiagramBuilder
    from pydrake.systems.primitives import ConstantVectorSource, LogVectorOutput

    from drake_pigp.plants import MultibodyModel, make_two_link_plant

    plant = make_two_link_plant()
    builder = DiagramBuilder()
    builder.AddSystem(plant)
    tau = builder.AddSystem(ConstantVectorSource([0.3, -0.2]))
    builder.Connect(tau.get_output_port(), plant.get_actuation_input_port())
    loggers = [LogVectorOutput(port, builder, publish_period=0.01) for port in
               (plant.get_state_output_port(), plant.get_generalized_acceleration_output_port(),
                tau.get_output_port())]
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant.SetPositions(plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()), [0.4, -0.3])
    simulator.AdvanceTo(1.0)
    logs = [lg.FindLog(simulator.get_context()) for lg in loggers]
    data = Dataset.from_logs(*logs, skip=0.1, every=2)
    assert data.num_dof == 2 and data.num_samples == (101 - 10 + 1) // 2
    np.testing.assert_array_equal(data.tau, np.tile([0.3, -0.2], (data.num_samples, 1)))
    model = MultibodyModel(make_two_link_plant())
    worst = max(np.max(np.abs(model.inverse_dynamics(q, v, a)[0] - t))
                for q, v, a, t in zip(*data.arrays()))
    assert worst < 1e-9


def test_from_logs_names_the_bad_log():
    class Log:
        def __init__(self, rows, times):
            self._d, self._t = np.zeros((rows, len(times))), np.asarray(times, dtype=float)

        def data(self):
            return self._d

        def sample_times(self):
            return self._t

    t = [0.0, 0.1, 0.2]
    with pytest.raises(TypeError, match="vdot_log"):
        Dataset.from_logs(Log(4, t), np.zeros((2, 3)), Log(2, t))
    with pytest.raises(ValueError, match="tau_log: expected the sample times"):
        Dataset.from_logs(Log(4, t), Log(2, t), Log(2, [0.0, 0.1]))
    with pytest.raises(ValueError, match="2N = 4"):
        Dataset.from_logs(Log(3, t), Log(2, t), Log(2, t))
    assert Dataset.from_logs(Log(4, t), Log(2, t), Log(2, t)).num_samples == 3
