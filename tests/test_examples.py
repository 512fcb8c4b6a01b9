"""Every example runs, with a tiny budget, as a user would run it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = sorted((ROOT / "examples").glob("*.py"))
TINY_ARGS = {
    "synthetic_quickstart.py": ["--episodes", "3"],
    "hiv_sltd.py": [
        *("--cases", "I", "--grid", "small", "--samples", "4", "--bootstraps", "1", "--episodes", "4"),
        *("--model-episodes", "20", "--eval-episodes", "10", "--variants", "full", "--screen-episodes", "4"),
    ],
    "hiv_case2_diagnostics.py": ["--episodes", "20"],
    "hiv_policies.py": ["--patients", "4", "--rounds", "1", "--out", "hiv_data", "--eval-episodes", "4"],
    "online_deferral.py": ["--timesteps", "1000", "--episodes", "50", "--eval-episodes", "20"],
    # --out is relative to the test's tmp_path cwd: never overwrite the shipped files.
    "glucose_policies.py": ["--episodes", "30", "--eval-episodes", "4", "--out", "policies"],
    "glucose_sltd.py": [
        *("--grid", "small", "--samples", "5", "--bootstraps", "2", "--screen", "10"),
        *("--finalists", "1", "--eval-episodes", "20", "--no-baselines", "--no-ablations", "--variants", "full"),
    ],
    "synthetic_sltd.py": ["--episodes", "100", "--samples", "8", "--bootstraps", "2", "--eval-episodes", "20"],
    "own_env.py": ["--episodes", "200", "--samples", "3", "--bootstraps", "1", "--resamples", "50"],
    "uncertainty_decomposition.py": ["--sizes", "20", "200", "--models", "20", "--samples", "10", "--bootstraps", "1"],
}


@pytest.mark.parametrize("script", EXAMPLES, ids=lambda p: p.name)
def test_example_runs(script, tmp_path):
    out = subprocess.run(
        [sys.executable, str(script), *TINY_ARGS.get(script.name, [])],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip()


def test_quickstart_prints_exact_values():
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import synthetic_quickstart
    finally:
        sys.path.pop(0)
    values = synthetic_quickstart.main(["--episodes", "2"])
    assert values["target"] == pytest.approx(-1.793, abs=1e-3)
    assert values["expert"] == pytest.approx(5.495, abs=1e-3)
    assert values["defer in 2,3,4"] > values["expert"] > values["target"]
