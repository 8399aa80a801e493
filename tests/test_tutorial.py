"""The Drake-user tutorial ``examples/tutorial_lgp_in_drake.py`` runs and its figures hold.

The tutorial is executed as a user runs it (``main(["--quick", "--out", DIR])``, imported by path:
``examples/`` is not a package) so that it cannot rot. Its figures are checked against the ground
truth it carries: the true arm's ``MultibodyPlant``.
"""

import importlib.util
import json
import math
import pathlib

import numpy as np
import pytest

TUTORIAL = pathlib.Path(__file__).resolve().parents[1] / "examples" / "tutorial_lgp_in_drake.py"


def _load_tutorial():
    spec = importlib.util.spec_from_file_location("tutorial_lgp_in_drake", TUTORIAL)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("tutorial")
    figures = _load_tutorial().main(["--quick", "--out", str(out)])
    return figures, out


def test_tutorial_lgp_beats_the_wrong_prior(quick_run):
    figures, _ = quick_run
    for key, value in figures.items():
        if isinstance(value, float):
            assert math.isfinite(value), key
    # Ground truth first: the logged torque is exactly the true plant's inverse dynamics at the
    # logged (q, v, vdot), so the data and the sign conventions are right; and the exact model's
    # closed loop stays on the reference to within the integrator's accuracy (1e-4).
    assert figures["torque_rms_exact"] < 1e-9
    assert figures["tracking_rms_exact"] < 1e-3
    # The L-GP corrects the wrong prior on held-out data and in the closed loop: at least halves
    # its error (measured: about a sixth of the torque error and a tenth of the tracking error).
    assert figures["torque_rms_lgp"] < 0.5 * figures["torque_rms_parametric"]
    assert figures["tracking_rms_lgp"] < 0.5 * figures["tracking_rms_parametric"]
    # The wrong prior is wrong well above the torque noise, so the comparison means something
    # (measured: about 6.5 sigma_tau).
    assert figures["torque_rms_parametric"] > 3 * figures["sigma_tau"]
    assert figures["quick"] is True and figures["num_train_samples"] >= 20


def test_tutorial_writes_figures_plot_and_a_loadable_model(quick_run):
    figures, out = quick_run
    written = json.loads((out / "tutorial_lgp_in_drake.json").read_text())
    assert written == pytest.approx(figures)
    assert (out / "tutorial_lgp_in_drake.png").stat().st_size > 0
    tutorial = _load_tutorial()
    from drake_pigp.models import LagrangianGP

    _, parametric_model = tutorial.make_models()
    lgp = LagrangianGP.load(out / "lgp_arm.npz", prior=parametric_model)
    assert lgp.num_samples == figures["num_train_samples"]
    tau, _ = lgp.inverse_dynamics(np.zeros(2), np.zeros(2), np.zeros(2))
    assert np.all(np.isfinite(tau))


def test_tutorial_is_a_percent_format_notebook():
    """Jupyter (jupytext) and VS Code split the script at ``# %%``; markdown cells are comments only."""
    cells = TUTORIAL.read_text().split("\n# %%")
    markdown = [c for c in cells if c.startswith(" [markdown]")]
    assert len(markdown) >= 6 and len(cells) - len(markdown) >= 6
    for cell in markdown:
        body = [line for line in cell.splitlines()[1:] if line.strip()]
        assert all(line.startswith("#") for line in body), cell[:80]
