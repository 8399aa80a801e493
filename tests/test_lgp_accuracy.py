"""Long accuracy studies of the Lagrangian GP against ground truth (``python -m pytest -m slow``).

The studies live in ``benchmarks/lgp.py`` (which also reports them); here they are asserted.
"""

import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))  # the repo root, for `benchmarks`

pytest.importorskip("drake_pigp.plants")
from benchmarks.lgp import DELAN_REFERENCE_RMS, delan_study, two_link_study  # noqa: E402

pytestmark = pytest.mark.slow


def test_two_link_with_dissipation_beats_prior_and_black_box():
    """Seed 001: unit two-link, D = 34 noisy samples, prior off by ±50 % (Drake plants as truth)."""
    f = two_link_study(seed=0)
    print({k: round(v, 5) if isinstance(v, float) else v for k, v in f.items()})
    assert f["two_link_rms_lgp"] < f["two_link_rms_prior"]
    assert f["two_link_rms_lgp"] < f["two_link_rms_blackbox"]
    # the components are learned too, not only their sum
    assert f["two_link_mass_rms_lgp"] < f["two_link_mass_rms_prior"]
    assert f["two_link_gravity_rms_lgp"] < f["two_link_gravity_rms_prior"]
    assert f["two_link_dissipation_rms_lgp"] < f["two_link_dissipation_rms_prior"]


@pytest.mark.parametrize("every", [1, 10])
def test_delan_character_set_beats_delan(delan_path, every):
    """Test on 'e', 'q', 'v' after training on the other 17 (all samples, then one tenth)."""
    f = delan_study(delan_path, every=every)
    print(f)
    assert f["rms"] < DELAN_REFERENCE_RMS
    assert np.isfinite(f["mass_rms"]) and f["mass_rms"] < 0.01
