"""Generated experiments: exactly the reference simulation of their recorded input, measured honestly."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, simulate
from furuta_model.errors import DataError, InvalidInputError
from furuta_model.generate import (PAPER_PLAN, generate_experiment, generate_paper_experiments, main, quantize,
                                   write_paper_bags)
from furuta_model.io.bags import read_experiment
from furuta_model.params import BOUNDS, PARAM_NAMES, FurutaParams

Q = 2 * math.pi / 2048


@pytest.fixture(scope="module")
def paper_exps():
    return generate_paper_experiments()


def test_layout(paper_exps):
    assert [e.name for e in paper_exps] == [f"exp{i}" for i in range(1, 9)]
    assert [e.source["role"] for e in paper_exps] == ["train"] * 5 + ["test"] * 3
    assert all(e.n == 15000 and e.ts == 0.002 for e in paper_exps)
    assert {e.source["kind"] for e in paper_exps} == {"energy", "multisine", "prbs", "chirp"}


def test_equals_simulation_of_recorded_input(paper_exps):
    for e in paper_exps:
        tr = simulate(PAPER_PARAMS, e.u, ts=e.ts, memory=50)
        np.testing.assert_array_equal(quantize(tr.theta, 2048), e.theta)
        np.testing.assert_array_equal(quantize(tr.beta, 2048), e.beta)
        assert np.max(np.abs(e.beta - tr.beta)) <= Q / 2 + 1e-12
        np.testing.assert_array_equal(e.omega, tr.omega)
        np.testing.assert_array_equal(e.beta_dot, tr.beta_dot)
        # starts at rest, and the first sample is the true initial state
        assert e.x0 == (0.0, 0.0, 0.0, 0.0) and np.all(e.u[:50] == 0)


def test_quantisation_step(paper_exps):
    for e in paper_exps:
        for y in (e.theta, e.beta):
            k = y / Q
            np.testing.assert_allclose(k, np.rint(k), atol=1e-9)
            steps = np.diff(np.unique(y))
            assert steps.min() == pytest.approx(Q, rel=1e-9)


def test_swings_mixed_and_bounded(paper_exps):
    peaks = {e.name: np.degrees(np.max(np.abs(e.beta))) for e in paper_exps}
    big = [p for e, p in zip(paper_exps, peaks.values()) if e.source["kind"] == "energy"]
    small = [p for e, p in zip(paper_exps, peaks.values()) if e.source["kind"] != "energy"]
    assert max(big) >= 130 and min(big) >= 90 and max(big) <= 150.5
    assert max(small) <= 30.5 and min(small) >= 5
    assert all(np.max(np.abs(e.u)) <= 10 for e in paper_exps)


def test_same_seed_same_arrays_other_seed_differs():
    a = generate_paper_experiments(duration=3.0, seed=4, noise_std=1e-3, drift=0.01)
    b = generate_paper_experiments(duration=3.0, seed=4, noise_std=1e-3, drift=0.01)
    c = generate_paper_experiments(duration=3.0, seed=5, noise_std=1e-3, drift=0.01)
    for x, y in zip(a, b):
        for nm in ("u", "theta", "beta", "omega", "beta_dot"):
            np.testing.assert_array_equal(getattr(x, nm), getattr(y, nm))
    assert any(not np.array_equal(x.beta, z.beta) for x, z in zip(a, c))


def test_no_quantisation_no_noise_is_exact():
    exps = generate_paper_experiments(duration=4.0, encoder_counts=0)
    for e in exps:
        tr = simulate(PAPER_PARAMS, e.u)
        np.testing.assert_array_equal(e.theta, tr.theta)
        np.testing.assert_array_equal(e.beta, tr.beta)


def test_noise_and_drift_levels():
    plan = PAPER_PLAN[1]
    e, tr = generate_experiment(plan, encoder_counts=0, noise_std=0.002, rng=1)
    r = e.theta - tr.theta
    assert np.std(r) == pytest.approx(0.002, rel=0.05)
    e, tr = generate_experiment(plan, encoder_counts=0, drift=0.02, rng=1)
    np.testing.assert_array_equal(e.theta, tr.theta)  # drift is on beta only
    d = e.beta - tr.beta
    assert 0.005 < np.max(np.abs(d)) <= 0.02 + 1e-12
    assert np.max(np.abs(np.diff(d))) < 1e-4  # slow
    e, tr = generate_experiment(plan, encoder_counts=0, drift=0.02, drift_kind="walk", rng=1)
    assert np.max(np.abs(e.beta - tr.beta)) == pytest.approx(0.02)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_random_true_parameters_stay_bounded(seed):
    g = np.random.default_rng(100 + seed)
    x = [g.uniform(0.7, 1.0) if n == "alpha" else g.uniform(*BOUNDS[n]) for n in PARAM_NAMES]
    p = FurutaParams.from_array(x)
    exps = generate_paper_experiments(p, seed=seed, duration=15.0)
    for e in exps:
        tr = simulate(p, e.u)
        assert np.max(np.abs(tr.beta)) <= math.radians(150) + 1e-9
        if e.source["kind"] != "energy":
            assert np.max(np.abs(tr.beta)) <= math.radians(30) + 1e-9
        np.testing.assert_array_equal(quantize(tr.beta, 2048), e.beta)


def test_unbounded_when_asked():
    plan = PAPER_PLAN[3]
    e, tr = generate_experiment(plan, max_angle=None, duration=10.0)
    assert e.source["target_angle"] == pytest.approx(plan.target_angle)


def test_bad_arguments():
    with pytest.raises(InvalidInputError):
        generate_paper_experiments(seed=-1)
    with pytest.raises(InvalidInputError):
        generate_paper_experiments(encoder_counts=-5, duration=1.0)
    with pytest.raises(InvalidInputError):
        generate_paper_experiments(noise_std=float("nan"), duration=1.0)
    with pytest.raises(InvalidInputError):
        generate_paper_experiments(dict(alpha=0.9, a=1.0, b=37, gl=24, d=1, k=5), duration=1.0)


def test_write_paper_bags_round_trip_and_refuse_overwrite(tmp_path):
    out = tmp_path / "paper"
    paths = write_paper_bags(out, duration=2.0, seed=3, storage="sqlite3")
    assert [p.name for p in paths] == [f"exp{i}" for i in range(1, 9)]
    gen = generate_paper_experiments(duration=2.0, seed=3)
    for p, e in zip(paths, gen):
        r = read_experiment(p)
        for nm in ("u", "theta", "beta", "omega", "beta_dot"):
            np.testing.assert_array_equal(getattr(r, nm), getattr(e, nm))
        assert r.x0 == e.x0 and r.source["storage"] == "sqlite3"
        meta = json.loads(r.source["custom_data"]["furuta.generator"])
        assert meta["role"] == e.source["role"] and meta["params"] == PAPER_PARAMS.as_dict() and meta["seed"] == 3
    mtime = (paths[0] / "metadata.yaml").stat().st_mtime_ns
    with pytest.raises(DataError, match="refusing to overwrite"):
        write_paper_bags(out, duration=2.0)
    assert (paths[0] / "metadata.yaml").stat().st_mtime_ns == mtime
    write_paper_bags(out, duration=1.0, overwrite=True)
    assert read_experiment(paths[0]).n == 500


def test_cli(tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["--out", str(out), "--duration", "1", "--seed", "2", "--noise", "0.001",
                 "--params", "0.9,-14,36,25,0.8,5.5"]) == 0
    text = capsys.readouterr().out
    assert "wrote 8 mcap bags" in text and "furuta-identify --train" in text
    r = read_experiment(out / "exp8")
    assert json.loads(r.source["custom_data"]["furuta.generator"])["params"]["gl"] == 25.0
    assert main(["--out", str(out), "--duration", "1"]) == 1
    assert "refusing to overwrite" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "c"), "--params", "1,2,3"]) == 1
    assert "--params must be 6" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "c"), "--params", "0.9,15,36,25,0.8,5.5"]) == 1
    assert "--params" in capsys.readouterr().err and not (tmp_path / "c").exists()
    pj = tmp_path / "p.json"
    pj.write_text(json.dumps({"params": PAPER_PARAMS.as_dict()}))
    assert main(["--out", str(tmp_path / "d"), "--duration", "1", "--params-json", str(pj),
                 "--storage", "sqlite3", "--encoder-counts", "0"]) == 0


def test_default_experiments_are_not_hypersensitive(paper_exps):
    from furuta_model.generate import ExperimentPlan, sensitivity

    for e in paper_exps:
        sv = sensitivity(e, rel=1e-3)
        assert sv["rmse_beta"] < 0.03, (e.name, sv)
        assert sv["fit_truth"] > 98.0
    # what the bursts avoid: pumping at 140 deg for 15 s makes a 0.01 % error ruin the fit
    long_pump = ExperimentPlan("x", "train", "energy", 2.5, target_angle=math.radians(140), bursts=((0.1, 15.0),))
    e, _ = generate_experiment(long_pump, min_fit=-math.inf)
    assert sensitivity(e, rel=1e-4)["fit_beta"] < 80.0
    # ... and what the guard does with it: shorter bursts until 0.1 % errors leave >= 97 %
    e, _ = generate_experiment(long_pump)
    assert e.source["worst_beta_fit_at_0.1pct"] >= 97.0
    assert sensitivity(e, rel=1e-3)["fit_beta"] > 96.0
    assert e.source["bursts"][0][1] < 15.0 and e.source["max_beta_deg"] > 90


@pytest.mark.parametrize("x", [[0.9, -15, 37, 80, 0.05, 5.4], [0.75, -5, 20, 60, 0.2, 15]])
def test_guard_on_lightly_damped_or_fast_pendulums(x):
    from furuta_model.generate import sensitivity

    p = FurutaParams.from_array(x)
    for e in generate_paper_experiments(p):
        if e.source["kind"] == "energy":
            assert e.source["worst_beta_fit_at_0.1pct"] >= 97.0 and e.source["sensitivity_guard_met"]
            assert sensitivity(e, p, rel=1e-3)["fit_beta"] > 96.0
            assert np.max(np.abs(e.beta)) > math.radians(60)
            assert np.max(np.abs(e.beta)) < math.radians(150.5)


def test_compiled_pump_loop_follows_energy_pump_run():
    from furuta_model import Stepper
    from furuta_model.excitation import EnergyPump
    from furuta_model.generate import _pump_loop

    p = PAPER_PARAMS
    n = 1000
    pump = EnergyPump(2.0, target_angle=2.0, gl=p.gl)
    u1 = pump.run(Stepper(p), n)
    u2 = np.zeros(n)
    _pump_loop(p.alpha, p.a, p.b, p.gl, p.d, p.k, 0.002, 50, np.ones(n, bool), np.zeros(n, bool), 2.0,
               pump.target_energy, pump.target_energy, pump.gl, pump.gain, pump.kick, u2)
    # same law, same one-sample delay; only summation rounding differs (a bang-bang law amplifies it later)
    np.testing.assert_allclose(u1, u2, atol=1e-9)


@pytest.mark.parametrize("memory", [50, 7, None])
def test_pump_loop_sees_exactly_the_states_simulate_computes(memory):
    """The pump steps the compiled step of simulate: its law applied to simulate's states of the
    recorded voltages (previous sample, rest before 0) gives back every voltage bit for bit, through
    pumping, braking and the free decay between (the old loop's own recursion missed by a few ulp)."""
    from furuta_model.excitation import EnergyPump, burst_mask
    from furuta_model.generate import _pump_loop

    p = FurutaParams(alpha=0.85, a=-9.0, b=30.0, gl=40.0, d=0.3, k=7.0)  # not the paper's
    ts, n = 0.002, 6000
    on = burst_mask(n, ts, [(0.05, 4.0), (8.0, 9.0)])
    brake = burst_mask(n, ts, [(4.0, 6.0)]) & ~on
    pump = EnergyPump(2.5, target_angle=2.2, gl=p.gl)
    stop = EnergyPump(2.5, target_angle=0.1, gl=p.gl)
    u = np.zeros(n)
    _pump_loop(p.alpha, p.a, p.b, p.gl, p.d, p.k, ts, 0 if memory is None else memory, on, brake, 2.5,
               pump.target_energy, stop.target_energy, pump.gl, pump.gain, pump.kick, u)
    tr = simulate(p, u, ts=ts, memory=memory)
    assert np.max(np.abs(tr.beta)) > 1.5 and np.any((u != 0) & (np.abs(u) < 2.5))  # swings, not only bang-bang
    want = np.zeros(n)
    for i in range(n):
        law = pump if on[i] else stop if brake[i] else None
        x = (0.0, 0.0, 0.0, 0.0) if i == 0 else (0.0, 0.0, tr.beta[i - 1], tr.beta_dot[i - 1])
        want[i] = law(x) if law is not None else 0.0
    np.testing.assert_array_equal(u, want)
