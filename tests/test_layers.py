"""DESIGN.md's layers: ``gp/``, ``models/`` and ``data.py`` import without pydrake.

A user trains on a laptop without Drake and deploys into Drake later, so these packages must
never pull pydrake in, directly or through a dependency. Checked in a fresh interpreter, since
this test session has pydrake loaded already.
"""

import subprocess
import sys

import pytest

MODULES = ["drake_pigp.gp", "drake_pigp.models", "drake_pigp.data", "drake_pigp.studies"]


@pytest.mark.parametrize("module", MODULES)
def test_module_imports_without_pydrake(module):
    code = (
        "import sys\n"
        f"import {module}\n"
        "loaded = sorted(m for m in sys.modules if m == 'pydrake' or m.startswith('pydrake.'))\n"
        "print(len(loaded), loaded[:5])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    count = int(out.stdout.split()[0])
    assert count == 0, f"{module} loaded pydrake modules: {out.stdout.strip()}"


def test_control_imports_without_the_systems_framework():
    """``drake_pigp.control`` (the OCP and its strategies) uses ``pydrake.solvers`` only, so a
    strategy can be tested and used without Drake's systems framework."""
    code = (
        "import sys\n"
        "import drake_pigp.control\n"
        "loaded = sorted(m for m in sys.modules if m.startswith('pydrake.systems'))\n"
        "print(len(loaded), loaded[:5])\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert int(out.stdout.split()[0]) == 0, f"drake_pigp.control loaded {out.stdout.strip()}"
