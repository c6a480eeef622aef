"""Golden values of the compiled kernels (_kernels.py), frozen from the serial kernel before the rewrite
that vectorises across parameter sets (issue 12, "faster").

The kernel may reorder sums, so the costs are compared at rtol 1e-9, not bit for bit; invalid and
diverging sets must stay exactly ``inf``. The kernels' inputs (five records of ``furuta-generate``'s
mixed starts, seed 7, 4 s, two cut short) are frozen beside the values, in ``golden/kernels_inputs.npz``,
so a change of the generator does not move them: the pump's voltages moved by up to 5e-10 V when the
generator's pump loop came to step the compiled step (issue 12), which the outside and stiff sets
amplify beyond rtol 1e-9. The demo's identification (``furuta-demo --offline``: seed 1, FOGWO + polish
on exp1-5, scored on exp6-8) must keep the figures the README quotes; it does run the generator.

Regenerate (only on purpose, and say why in the commit)::

    ./run python tests/furuta_model/test_golden.py            # kernels.json from the frozen inputs
    ./run python tests/furuta_model/test_golden.py --inputs   # also re-draw the inputs from the generator
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from furuta_model import BOUNDS, PAPER_PARAMS, PARAM_NAMES, batch_cost, simulate_batch
from furuta_model.generate import generate_paper_experiments

GOLDEN = Path(__file__).with_name("golden") / "kernels.json"
INPUTS = GOLDEN.with_name("kernels_inputs.npz")
RTOL = 1e-9
STRIDE = 97  # trajectory samples kept in the file (every 97th), to keep it small


def _param_sets() -> np.ndarray:
    """25 sets: 18 drawn in the Table I bounds, 4 outside them but physical, one invalid, one diverging."""
    rng = np.random.default_rng(20261217)
    lo = np.array([BOUNDS[n][0] for n in PARAM_NAMES])
    hi = np.array([BOUNDS[n][1] for n in PARAM_NAMES])
    inside = lo + (hi - lo) * rng.random((18, 6))
    paper = PAPER_PARAMS.to_array()
    near = paper * (1 + 0.02 * rng.standard_normal((1, 6)))
    outside = np.array([
        [1.60, -3.0, 12.0, 150.0, 0.0, 30.0],    # alpha, gl, k over the bounds, no damping
        [0.30, -90.0, 400.0, 2.0, 8.0, 0.02],    # alpha, a, b, gl, d, k under/over
        [2.00, -0.1, 0.5, 90.0, 0.001, -4.0],    # alpha at its physical limit, negative k
        [0.95, -5.0, 100.0, 1500.0, 0.05, 400.0],  # stiff, strongly driven: |Ts*beta_dot| > 0.05, libm path
    ])
    invalid = np.array([[0.9, 5.0, 30.0, 25.0, 0.8, 5.0]])  # a > 0: unphysical, costs inf
    diverging = np.array([[1.0, -1.0, 1e13, 25.0, 0.8, 5.0]])  # huge gain: theta runs past 1e12
    return np.vstack([inside[:10], near, outside[:2], inside[10:], outside[2:], invalid, diverging])


def _generated_inputs() -> dict[str, np.ndarray]:
    """The inputs as drawn from the generator (what ``kernels_inputs.npz`` froze)."""
    # 4 s each; "mixed" starts: exp1 at rest, exp2 with the voltage on at k = 0 (u[0] != 0), exp3
    # mid-motion (nonzero initial state), and so on
    exps = generate_paper_experiments(PAPER_PARAMS, seed=7, duration=4.0, start="mixed")[:5]
    out = {"x0": np.array([e.x0 for e in exps])}
    for i, e in enumerate(exps):
        # lengths differ: cut two of them
        n = {1: 1500, 4: 1777}.get(i, e.n)
        out[f"u{i}"], out[f"theta{i}"], out[f"beta{i}"] = e.u[:n], e.theta[:n], e.beta[:n]
    return out


def _experiments():
    with np.load(INPUTS) as f:
        d = {k: f[k] for k in f.files}
    n_e = d["x0"].shape[0]
    us = [d[f"u{i}"] for i in range(n_e)]
    ths = [d[f"theta{i}"] for i in range(n_e)]
    bes = [d[f"beta{i}"] for i in range(n_e)]
    return us, ths, bes, d["x0"]


def compute() -> dict:
    P = _param_sets()
    us, ths, bes, x0 = _experiments()
    assert us[1][0] != 0.0 and np.any(x0[2] != 0.0)
    out: dict = {"params": P.tolist(), "lengths": [len(u) for u in us], "x0": x0.tolist()}
    costs = {}
    for label, kw in (("M50", dict(memory=50, start=250)),
                      ("M7_start0", dict(memory=7, start=0)),
                      ("M1", dict(memory=1, start=[10, 0, 30, 0, 5])),
                      ("full", dict(memory=None, start=100, w_theta=2.0, w_beta=0.5))):
        J = batch_cost(P, us, ths, bes, x0=x0, **kw)
        costs[label] = [[None if not math.isfinite(v) else float(v) for v in row] for row in J]
    out["costs"] = costs
    # per-set x0 (n_sets, n_exp, 4) and no x0 at all
    X0 = x0[None] * (1 + 0.1 * np.arange(P.shape[0]))[:, None, None]
    J = batch_cost(P, us, ths, bes, x0=X0, memory=50)
    out["costs"]["M50_per_set_x0"] = [[None if not math.isfinite(v) else float(v) for v in row] for row in J]
    J = batch_cost(P, us, ths, bes, memory=50)
    out["costs"]["M50_rest"] = [[None if not math.isfinite(v) else float(v) for v in row] for row in J]
    # trajectories of a few sets (batch_simulate), every STRIDE-th sample
    pick = [0, 10, 11, 22, 23]  # in bounds, near the paper, outside, stiff, invalid
    bt = simulate_batch(P[pick], us, x0=x0, memory=50)
    traj = {}
    for name in ("theta", "omega", "beta", "beta_dot"):
        arr = getattr(bt, name)
        traj[name] = [[[None if not math.isfinite(v) else float(v) for v in arr[i, e, : len(us[e]) : STRIDE]]
                       for e in range(len(us))] for i in range(len(pick))]
    out["trajectories"] = {"sets": pick, "stride": STRIDE, **traj}
    return out


def _as_array(rows) -> np.ndarray:
    return np.array([[np.inf if v is None else v for v in r] for r in rows], dtype=np.float64)


@pytest.fixture(scope="module")
def golden() -> dict:
    return json.loads(GOLDEN.read_text())


@pytest.fixture(scope="module")
def current() -> dict:
    return compute()


def test_golden_file_is_small() -> None:
    assert GOLDEN.stat().st_size < 100_000 and INPUTS.stat().st_size < 100_000


def test_frozen_inputs_cover_the_starts() -> None:
    us, _, _, x0 = _experiments()
    assert [u.size for u in us] == json.loads(GOLDEN.read_text())["lengths"]
    assert np.array_equal(x0, np.array(json.loads(GOLDEN.read_text())["x0"]))
    assert us[1][0] != 0.0 and np.any(x0[2] != 0.0) and np.all(x0[0] == 0.0)  # input, moving, rest


def test_cases_cover_invalid_diverging_and_finite(golden: dict) -> None:
    J = _as_array(golden["costs"]["M50"])
    assert np.all(np.isinf(J[-2])) and np.all(np.isinf(J[-1]))  # invalid, diverging
    assert np.isfinite(J[:-2]).sum() >= 20 * 5


@pytest.mark.parametrize("label", ["M50", "M7_start0", "M1", "full", "M50_per_set_x0", "M50_rest"])
def test_batch_costs_match_golden(golden: dict, current: dict, label: str) -> None:
    want = _as_array(golden["costs"][label])
    got = _as_array(current["costs"][label])
    assert np.array_equal(np.isinf(got), np.isinf(want)), label
    fin = np.isfinite(want)
    np.testing.assert_allclose(got[fin], want[fin], rtol=RTOL, atol=0)


def test_trajectories_match_golden(golden: dict, current: dict) -> None:
    g, c = golden["trajectories"], current["trajectories"]
    assert g["sets"] == c["sets"] and g["stride"] == c["stride"]
    for name in ("theta", "omega", "beta", "beta_dot"):
        for ge, ce in zip(g[name], c[name]):
            for a, b in zip(ge, ce):
                a = np.array([np.nan if v is None else v for v in a])
                b = np.array([np.nan if v is None else v for v in b])
                np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-12, equal_nan=True, err_msg=name)


# The demo's identification: ./run furuta-demo --offline (seed 1) reproduces these; the README quotes
# alpha 0.91135, held-out fits theta 99.60 %, beta 99.45 %. Re-frozen on purpose when the generator's
# pump loop came to step the compiled step (issue 12): a rounding difference the bang-bang law turns
# into a 4 V change at one sample of exp1 moved alpha 0.9113692 -> 0.9113512 (0.16 of its standard
# error, 1.1e-4), the same 1807 evaluations and 60 iterations, fits 99.59676 -> 99.59674, 99.44670.
DEMO = {
    "params": {"alpha": 0.9113511890671316, "a": -15.01451620108061, "b": 37.13060255090742,
               "gl": 24.82998936325948, "d": 0.8320203189085492, "k": 5.4198805288314595},
    "evaluations": 1807,
    "iterations": 60,
    "theta_fit": 99.59673503484551,
    "beta_fit": 99.4466970918025,
}


def test_demo_identification_matches_golden() -> None:
    from furuta_model.identification import IdentificationConfig, identify

    exps = generate_paper_experiments(PAPER_PARAMS, seed=1)
    r = identify(exps[:5], exps[5:], IdentificationConfig(seed=1))
    for n, v in DEMO["params"].items():
        assert getattr(r.params, n) == pytest.approx(v, rel=1e-6), n
    assert r.evaluations == DEMO["evaluations"]
    assert r.iterations == DEMO["iterations"]
    s = r.summary("test")
    assert s["theta_fit"] == pytest.approx(DEMO["theta_fit"], abs=5e-4)
    assert s["beta_fit"] == pytest.approx(DEMO["beta_fit"], abs=5e-4)


if __name__ == "__main__":
    import sys

    GOLDEN.parent.mkdir(exist_ok=True)
    if "--inputs" in sys.argv[1:] or not INPUTS.exists():
        np.savez_compressed(INPUTS, **_generated_inputs())
        print(f"wrote {INPUTS} ({INPUTS.stat().st_size} bytes)")
    GOLDEN.write_text(json.dumps(compute(), separators=(",", ":")) + "\n")
    print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size} bytes)")


_ORDER_SCRIPT = """
import json, sys
import numpy as np
sys.path.insert(0, {tests!r})
import test_golden as tg
from furuta_model import PAPER_PARAMS, batch_cost
from furuta_model.hybrid import Stepper
if {first!r} == "stepper":
    s = Stepper(PAPER_PARAMS)
    for _ in range(10):
        s.step(0.1)
elif {first!r} == "gl_weights":  # called from Python, as structure.py and discrepancy/residuals.py do
    from furuta_model import _kernels
    _kernels.gl_weights_nb(0.9, 50)
P = tg._param_sets()
us, ths, bes, x0 = tg._experiments()
J = batch_cost(P, us, ths, bes, x0=x0, memory=50, start=250)
want = tg._as_array(json.loads(tg.GOLDEN.read_text())["costs"]["M50"])
fin = np.isfinite(want)
print(float(np.max(np.abs(J[fin] / want[fin] - 1))))
"""


@pytest.mark.parametrize("first", ["stepper", "gl_weights", "costs"])
def test_costs_do_not_depend_on_what_a_fresh_process_compiles_first(tmp_path, first: str) -> None:
    """On an empty numba cache, a process that builds a Stepper (the nodes' stepper, compiled from
    Python) or computes GL weights from Python before its first cost gets the golden costs, as one
    that starts with the costs does: a shared callee compiled under different flags once made them
    differ by 1.6e-6."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    code = _ORDER_SCRIPT.format(tests=str(Path(__file__).parent), first=first)
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-2000:]
    assert float(out.stdout.strip().splitlines()[-1]) <= RTOL
