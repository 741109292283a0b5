"""The faster kernel computes what the kernel at issue 14's start computed (issue 14, item 1).

The baseline is rebuilt from git, not read from stored arrays: its ``gear_vibration`` and
``config`` are exported from BASELINE_REV into a temporary folder, and the same scenario
script (test/support/kernel_runs.py) runs once against that tree and once against this
checkout, each in its own process. Stored arrays would only show that the kernel still
matches numbers someone once saved; rebuilding shows it against the old source itself, for
every scenario the script holds now. The revision is pinned (not ``main``): once this work
is merged, ``main`` is the new kernel, and comparing it with itself could not fail.

Both kernels step from the same start states (computed once, by this checkout): each side's
own static equilibrium is a root found to brentq's tolerance, and two kernels that round
differently find roots some 7e-16 rad apart, a different initial condition whose free
vibration alone reaches ~5e-12 of a rate's range (test/support/kernel_runs.py).

Tolerances (issue 14): states over 10 000 RK4 steps within 1e-12 of each component's range
(a rounding-level difference: one ulp on every start component moves the states by
1.1e-13 of their range over these runs, and a kernel that rounds each product differently
(fused multiply-adds) by up to 7e-13; anything the physics changes is far larger), the
sampled outputs likewise, and steady-state summaries within 1e-9 relative.

One output divides by a state function: the secant mesh stiffness k~ = F_el / f. Where the
deflection f is small (flanks about to part) a difference of f at the 1e-12 of its range
allowed here becomes a difference of k~ larger by f_max / f, since dk~/df = (k_t - k~) / f
and |k_t - k~| <= k~'s range (k_t the tangent stiffness). k~ is held to 1e-12 f_max / f
there (measured: 2e-12 of its range at f = 3.6 % of f_max, 5000 r/min, long relief, where
f itself agrees to 4.8e-13 of its range).
"""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
RUNS = ROOT / "test" / "support" / "kernel_runs.py"
BASELINE_REV = "edeacf252a447c6f55e732fd6e6f585c4550f4c5"  # main when issue 14's kernel work began
STATE_TOLERANCE = 1e-12  # of each state component's (output channel's) largest magnitude
SUMMARY_TOLERANCE = 1e-9  # relative
OUT_STIFFNESS, OUT_DEFLECTION = 2, 7  # output columns (core/layout.py at BASELINE_REV and now)


def _start_recording(tree: Path, out: Path, starts: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(tree) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, str(RUNS), str(out), "--starts", str(starts)], cwd=tree, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _recorded(run: subprocess.Popen, tree: Path, out: Path) -> dict:
    _, stderr = run.communicate(timeout=900)
    assert run.returncode == 0, stderr[-3000:]
    data = dict(np.load(out))
    assert str(data.pop("module")).startswith(str(tree.resolve())), "the run imported another gear_vibration"
    return data


@pytest.fixture(scope="module")
def old_and_new(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("kernel-equivalence")
    have = subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{BASELINE_REV}^{{commit}}"],
                          capture_output=True)
    if have.returncode:
        pytest.skip(f"git history with the baseline revision {BASELINE_REV[:12]} is not available")
    baseline = tmp / "baseline"
    baseline.mkdir()
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", BASELINE_REV, "gear_vibration", "config", "package.xml", "setup.py"],
                             capture_output=True, check=True).stdout
    subprocess.run(["tar", "-x", "-C", str(baseline)], input=archive, check=True)
    starts = tmp / "starts.npz"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    made = subprocess.run([sys.executable, str(RUNS), str(starts), "--write-starts"], cwd=ROOT, env=env,
                          capture_output=True, text=True)
    assert made.returncode == 0, made.stderr[-3000:]
    # The two runs are independent processes (each single-threaded, the old one mostly
    # compiling its kernel from an empty numba cache): run them side by side.
    old = _start_recording(baseline, tmp / "old.npz", starts)
    new = _start_recording(ROOT, tmp / "new.npz", starts)
    try:
        return _recorded(old, baseline, tmp / "old.npz"), _recorded(new, ROOT, tmp / "new.npz")
    finally:
        for run in (old, new):
            if run.poll() is None:
                run.kill()
                run.wait()


def _worst_deviation(old: np.ndarray, new: np.ndarray) -> float:
    """Largest |new - old| over each column's largest |old| (columns that stay 0 must stay 0)."""
    assert old.shape == new.shape
    scale = np.abs(old).max(axis=0)
    scale = np.where(scale > 0.0, scale, 1.0)
    return float((np.abs(new - old) / scale).max())


@pytest.mark.slow
def test_states_and_outputs_agree_over_10000_steps(old_and_new):
    old, new = old_and_new
    names = sorted(k for k in old if k.startswith("states_"))
    assert len(names) >= 7 and set(names) == {k for k in new if k.startswith("states_")}
    for name in names:
        assert old[name].shape == (100, 20)
        assert np.all(np.isfinite(old[name]))
        assert _worst_deviation(old[name], new[name]) <= STATE_TOLERANCE, name
        outputs = "outputs_" + name[len("states_"):]
        a, b = old[outputs], new[outputs]
        assert a.shape[0] == 500
        others = [c for c in range(a.shape[1]) if c != OUT_STIFFNESS]
        assert _worst_deviation(a[:, others], b[:, others]) <= STATE_TOLERANCE, outputs
        # k~ = F_el / f, conditioned by f_max / f (module docstring); in the gap (f = 0) it
        # is the small-deflection stiffness, which does not divide by f
        f = np.abs(a[:, OUT_DEFLECTION])
        amplification = np.where(f > 0.0, f.max() / np.where(f > 0.0, f, 1.0), 1.0)
        deviation = np.abs(b[:, OUT_STIFFNESS] - a[:, OUT_STIFFNESS]) / np.abs(a[:, OUT_STIFFNESS]).max()
        assert np.all(deviation <= STATE_TOLERANCE * np.maximum(amplification, 1.0)), outputs


@pytest.mark.slow
def test_steady_state_summaries_agree_at_1000_and_2500_rpm(old_and_new):
    old, new = old_and_new
    keys = sorted(k for k in old if k.startswith("summary_"))
    assert any(k.startswith("summary_1000_") for k in keys) and any(k.startswith("summary_2500_") for k in keys)
    assert keys == sorted(k for k in new if k.startswith("summary_"))
    for key in keys:
        assert abs(float(new[key]) - float(old[key])) <= SUMMARY_TOLERANCE * abs(float(old[key])), key
