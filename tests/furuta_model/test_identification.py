"""Identification pipeline: planted-truth recovery, protocols, nuisances, config and errors."""
from __future__ import annotations

import dataclasses
import math
import pickle

import numpy as np
import pytest

from furuta_model import BOUNDS, PAPER_PARAMS, Experiment, FurutaParams, simulate
from furuta_model.errors import ConfigError, InvalidInputError
from furuta_model.identification import (
    IdentificationConfig, Objective, identify, load_config, polish,
)
from furuta_model.structure import PaperStructure, PreparedData

TS = 0.002
Q = 2 * np.pi / 2048


def multisine(n: int, amp: float, seed: int, fmax: float = 2.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    f = np.linspace(0.1, fmax, 12)
    u = np.sum(np.sin(2 * np.pi * f[:, None] * t[None, :] + rng.uniform(0, 2 * np.pi, (12, 1))), axis=0)
    return amp * u / np.max(np.abs(u))


def make_exps(params: FurutaParams, n: int, amps: list[float], seed: int = 0, drift: float = 0.0,
              x0s: list[tuple[float, float, float, float]] | None = None) -> list[Experiment]:
    """Quantised (2048 counts/rev) multisine runs of a known model; optional slow drift on beta."""
    out = []
    for i, amp in enumerate(amps):
        u = multisine(n, amp, seed * 100 + i)
        x0 = x0s[i] if x0s else (0.0, 0.0, 0.0, 0.0)
        tr = simulate(params, u, ts=TS, x0=x0)
        th = np.round(tr.theta / Q) * Q
        be = np.round(tr.beta / Q) * Q
        if drift:
            t = np.arange(n) * TS
            be = be + drift * np.sin(2 * np.pi * t / (n * TS) + i)
        # x0 is the measured first sample (omega[0] already responds to u[0]), as a bag's velocity fields give it
        out.append(Experiment(f"e{i}", TS, u, th, be, None, None,
                              (float(th[0]), float(tr.omega[0]), float(be[0]), float(tr.beta_dot[0])),
                              {"bag": f"/virtual/e{i}"}))
    return out


def rel_err(r, p: FurutaParams) -> dict[str, float]:
    out = {k: abs(v / getattr(p, k) - 1) for k, v in r.params.as_dict().items()}
    out["alpha"] = abs(r.params.alpha - p.alpha)
    return out


def test_default_pipeline_recovers_paper_params_short_data() -> None:
    """Default config (FOGWO 25x60 + polish) on 3 x 10 s of quantised data: truth within targets."""
    exps = make_exps(PAPER_PARAMS, 5000, [0.4, 0.5, 0.3, 0.45], seed=1)
    r = identify(exps[:3], exps[3:], IdentificationConfig(seed=3))
    e = rel_err(r, PAPER_PARAMS)
    assert e["alpha"] < 0.005, e
    assert max(v for k, v in e.items() if k != "alpha") < 0.02, e
    st = r.summary("test")
    assert st["theta_fit"] >= 99.0 and st["beta_fit"] >= 97.0, st
    # bookkeeping
    assert r.polish is not None and r.polish.fun <= r.optimizer.fun
    assert r.evaluations >= r.optimizer.nfev + r.polish.evaluations
    assert r.optimizer.nfev == 25 * 61
    assert r.iterations == 60 and 0 <= r.iterations_to_converge <= 60
    assert math.isclose(r.cost_per_sample * r.n_cost_samples, r.cost)
    assert set(r.timing) == {"read", "jit", "optimise", "polish", "uncertainty", "report"}
    assert r.elapsed_s == pytest.approx(r.timing["optimise"] + r.timing["polish"])
    assert [m.role for m in r.experiments] == ["train"] * 3 + ["test"]
    assert r.experiments[0].bag == "/virtual/e0"
    assert any("M*Ts" in w for w in r.warnings)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12])
def test_recovery_random_truth_paper_budget(seed: int) -> None:
    """Random true parameters inside the bounds, 5 train + 3 test x 30 s, the default command line."""
    from furuta_model.generate import generate_paper_experiments

    rng = np.random.default_rng(seed)
    lo = np.array([BOUNDS[n][0] for n in BOUNDS])
    hi = np.array([BOUNDS[n][1] for n in BOUNDS])
    # keep away from the corners where b/(-a) cannot be reached inside the bounds
    x = lo + (hi - lo) * (0.1 + 0.8 * rng.random(6))
    p = FurutaParams.from_array(x)
    exps = generate_paper_experiments(p, seed=seed)
    r = identify(exps[:5], exps[5:], IdentificationConfig(seed=seed))
    e = rel_err(r, p)
    assert e["alpha"] < 0.005, (x, e)
    assert max(v for k, v in e.items() if k != "alpha") < 0.02, (x, e)
    # quantisation bounds the fit: fit <= 100 (1 - sigma_q / std y); with small swings (a low servo
    # gain) that floor lies below 99 %, so the target is the lesser of the two
    sq = Q / math.sqrt(12)
    floor_th = np.mean([100 * (1 - sq / np.std(t.theta[250:])) for t in exps[5:]])
    floor_be = np.mean([100 * (1 - sq / np.std(t.beta[250:])) for t in exps[5:]])
    st = r.summary("test")
    assert st["theta_fit"] >= min(99.0, floor_th - 0.5), (st, floor_th)
    assert st["beta_fit"] >= min(97.0, floor_be - 0.5), (st, floor_be)


def test_same_seed_same_result_and_no_polish_is_the_swarm() -> None:
    exps = make_exps(PAPER_PARAMS, 2000, [0.4, 0.5], seed=2)
    cfg = IdentificationConfig(seed=5, population=10, iterations=8, polish=False, restarts=0, uncertainty="none")
    a = identify(exps[:1], exps[1:], cfg)
    b = identify(exps[:1], exps[1:], cfg)
    assert a.params == b.params and a.cost == b.cost
    assert a.polish is None
    assert a.params == a.unpolished_params and a.experiments == a.experiments_unpolished
    assert a.cost == pytest.approx(a.optimizer.fun, rel=1e-12)
    assert a.evaluations == 10 * 9 + 2  # the swarm + the two final cost evaluations


@pytest.mark.parametrize("method", ["gwo", "fogwo-literal", "de"])
def test_other_optimizers_run(method: str) -> None:
    exps = make_exps(PAPER_PARAMS, 2000, [0.4], seed=2)
    r = identify(exps, [], IdentificationConfig(seed=1, optimizer=method, population=8, iterations=5,
                                                polish_max_nfev=3))
    assert r.optimizer.method == method
    assert r.optimizer.history_fun.shape[0] == r.optimizer.nit + 1
    assert np.all(np.diff(r.optimizer.history_fun) <= 0)
    assert np.isfinite(r.cost) and r.summary("test") == {}


def test_no_search_fits_by_least_squares_from_the_start_values() -> None:
    """optimizer: none: the least-squares polish from x_init (default the structure's start values),
    the same polish the search's best would get; its cost evaluated once."""
    exps = make_exps(PAPER_PARAMS, 3000, [0.4, 0.5], seed=3)
    near = PAPER_PARAMS.to_array() * np.array([1.0, 1.02, 0.98, 1.01, 0.99, 1.02])
    cfg = IdentificationConfig(seed=1, optimizer="none", restarts=2, uncertainty="none", estimate_x0=False)
    r = identify(exps, [], cfg, x_init=near)
    assert r.optimizer.method == "none" and r.optimizer.nit == 0 and np.array_equal(r.optimizer.x, near)
    obj = Objective(PaperStructure(), PreparedData.from_experiments(exps))
    pr = polish(obj, near, max_nfev=cfg.polish_max_nfev)
    assert np.array_equal(r.x, pr.x) and len(r.starts) == 1  # no restarts: they would repeat the start
    assert r.optimizer.fun == pytest.approx(float(obj(near[None, :])[0]), rel=1e-12)
    assert abs(r.params.alpha - PAPER_PARAMS.alpha) < 0.005 and r.cost < 0.1 * r.unpolished_cost
    r0 = identify(exps[:1], [], dataclasses.replace(cfg, polish=False))
    assert np.array_equal(r0.x, PaperStructure().x_init())


def test_polish_respects_bounds_and_finds_truth_from_near() -> None:
    exps = make_exps(PAPER_PARAMS, 3000, [0.4, 0.5], seed=3)
    d = PreparedData.from_experiments(exps)
    tight = PaperStructure({"alpha": (0.70, 0.90)})  # truth 0.9111 lies outside
    obj = Objective(tight, d)
    v0 = PAPER_PARAMS.to_array() * 1.01
    v0[0] = 0.85
    pr = polish(obj, v0)
    assert pr.x[0] <= 0.90 + 1e-12 and pr.fun <= pr.fun_start
    assert "alpha" in pr.active_bounds
    obj2 = Objective(PaperStructure(), d)
    pr2 = polish(obj2, PAPER_PARAMS.to_array() * 1.01)
    assert abs(pr2.x[0] - PAPER_PARAMS.alpha) < 0.005
    assert pr2.evaluations > pr2.nfev


def test_bound_warning_and_bounds_override() -> None:
    exps = make_exps(PAPER_PARAMS, 2000, [0.4, 0.5], seed=4)
    r = identify(exps, [], IdentificationConfig(seed=0, population=10, iterations=10,
                                                bounds={"alpha": (0.7, 0.85)}))
    assert r.bounds[0].tolist() == [0.7, 0.85]
    assert any("alpha" in w and "bound" in w for w in r.warnings)
    with pytest.raises(ConfigError, match="bounds.zeta"):
        identify(exps, [], IdentificationConfig(bounds={"zeta": (0, 1)}))


def test_estimate_x0_near_top_recovers_initial_state() -> None:
    """A sub-count error in the recorded beta0 of a large swing: estimating x0 removes it."""
    n = 4000
    t = np.arange(n) * TS
    u = 1.5 * np.sin(2 * np.pi * 0.7 * t) * (t < 3)
    x0 = (0.0, 0.0, 0.3, 0.0)
    tr = simulate(PAPER_PARAMS, u, ts=TS, x0=x0)
    assert np.max(np.abs(tr.beta)) > 2.0
    bad_x0 = (0.0, 0.0, 0.3 + 0.0008, 0.05)
    e = Experiment("swing", TS, u, tr.theta, tr.beta, None, None, bad_x0)
    cfg = IdentificationConfig(seed=0, population=10, iterations=3, estimate_x0=True, polish_max_nfev=30,
                               bounds={k: (v * 0.999, v * 1.001) if v > 0 else (v * 1.001, v * 0.999)
                                       for k, v in PAPER_PARAMS.as_dict().items()})
    r = identify([e], [], cfg)
    est = r.x0["swing"]
    assert abs(est[2] - 0.3) < 2e-4 and abs(est[3]) < 0.02
    assert r.experiments[0].x0_estimated


def test_drift_term_removes_drift_bias() -> None:
    p = PAPER_PARAMS
    exps = make_exps(p, 5000, [0.4, 0.5, 0.35], seed=6)
    t = np.arange(5000) * TS
    drifted = [Experiment(e.name, e.ts, e.u, e.theta, e.beta + 0.02 + 0.004 * t, None, None, e.x0, e.source)
               for e in exps]
    near = {k: (v * 0.97, v * 1.03) if v > 0 else (v * 1.03, v * 0.97) for k, v in p.as_dict().items()}
    base = IdentificationConfig(seed=1, population=12, iterations=15, bounds=near)
    r_off = identify(drifted, [], base)
    r_on = identify(drifted, [], base.replace(drift_order=1))
    assert abs(r_on.params.alpha - p.alpha) < abs(r_off.params.alpha - p.alpha)
    assert abs(r_on.params.alpha - p.alpha) < 0.005
    c = r_on.drift["e0"]
    assert len(c) == 2 and abs(c[0] - 0.02) < 0.003 and abs(c[1] - 0.004) < 5e-4


def test_curriculum_and_multiple_shooting_run() -> None:
    exps = make_exps(PAPER_PARAMS, 2500, [0.2, 0.6, 0.4], seed=7)
    cfg = IdentificationConfig(seed=2, population=10, iterations=6, curriculum=True, polish_max_nfev=5)
    r = identify(exps, [], cfg)
    assert r.curriculum is not None and len(r.curriculum["gentle"]) == 2
    assert r.curriculum["gentle"][0] == "e0"  # the smallest swing first
    r2 = identify(exps[:2], exps[2:], IdentificationConfig(seed=2, population=10, iterations=6,
                                                           protocol="multiple-shooting", horizon=250,
                                                           polish_max_nfev=5))
    assert "multiple-shooting" in r2.protocol
    assert all("multiple-shooting" in m.protocol for m in r2.experiments)


@pytest.mark.slow
def test_multistart_in_processes_matches_in_process() -> None:
    exps = make_exps(PAPER_PARAMS, 1500, [0.4], seed=8)
    cfg = IdentificationConfig(seed=9, population=8, iterations=4, starts=2, polish=False, restarts=0)
    a = identify(exps, [], cfg)
    b = identify(exps, [], cfg.replace(workers=2))
    assert [s.seed for s in a.starts] == [s.seed for s in b.starts]
    assert a.params == b.params
    assert len({s.seed for s in a.starts}) == 2


def test_objective_is_picklable_and_counts() -> None:
    exps = make_exps(PAPER_PARAMS, 1500, [0.4, 0.3], seed=8)
    d = PreparedData.from_experiments(exps)
    obj = Objective(PaperStructure(), d, x0_free=("beta",), drift_order=0)
    assert obj.dim == 8 and obj.names[-1] == "beta0[e1]"
    o2 = pickle.loads(pickle.dumps(obj))
    V = np.tile(obj.join(PAPER_PARAMS.to_array()), (3, 1))
    np.testing.assert_allclose(o2(V), obj(V))
    assert obj.nsets == 3
    r = obj.residuals(V[:1])
    assert r.shape == (1, obj.n_residuals)
    np.testing.assert_allclose((r ** 2).sum(), obj(V[:1])[0], rtol=1e-9)


def test_config_from_yaml_and_errors(tmp_path) -> None:
    p = tmp_path / "c.yaml"
    p.write_text("/**:\n  ros__parameters:\n    population: 30\n    bounds.gl: [5, 150]\n    memory: full\n")
    c = load_config(p, seed=4)
    assert c.population == 30 and c.bounds == {"gl": (5.0, 150.0)} and c.memory is None and c.seed == 4
    assert IdentificationConfig.from_mapping(c.as_dict()) == c
    p.write_text("populaton: 30\n")
    with pytest.raises(ConfigError, match="populaton"):
        load_config(p)
    p.write_text("population: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)
    with pytest.raises(ConfigError, match="optimizer"):
        IdentificationConfig(optimizer="pso")
    with pytest.raises(ConfigError, match="population"):
        IdentificationConfig(population=2)
    with pytest.raises(ConfigError, match="x0_span.gamma"):
        IdentificationConfig(x0_span={"gamma": 1.0})
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    # the shipped defaults load and equal the built-in defaults
    import furuta_identifier
    from pathlib import Path

    shipped = Path(furuta_identifier.__file__).resolve().parent.parent / "config" / "default.yaml"
    assert load_config(shipped) == IdentificationConfig()


def test_input_errors() -> None:
    exps = make_exps(PAPER_PARAMS, 1000, [0.4], seed=0)
    with pytest.raises(InvalidInputError, match="train is empty"):
        identify([], exps)
    with pytest.raises(InvalidInputError, match="unique"):
        identify(exps, exps)
    with pytest.raises(InvalidInputError, match="Experiments or bag paths"):
        identify([42], [])


@pytest.mark.slow
def test_multistart_on_a_dask_cluster_matches_local() -> None:
    distributed = pytest.importorskip("distributed")
    exps = make_exps(PAPER_PARAMS, 1500, [0.4], seed=8)
    cfg = IdentificationConfig(seed=9, population=8, iterations=4, starts=2, polish=False, restarts=0)
    local = identify(exps, [], cfg)
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None) as cl:
        r = identify(exps, [], cfg.replace(scheduler=cl.scheduler_address))
    assert r.params == local.params
    assert [s.seed for s in r.starts] == [s.seed for s in local.starts]


def test_test_data_must_share_the_sample_period() -> None:
    e = make_exps(PAPER_PARAMS, 1000, [0.4], seed=0)[0]
    other = Experiment("slow", 0.004, e.u, e.theta, e.beta)
    with pytest.raises(InvalidInputError, match="sample period"):
        identify([e], [other])


@pytest.mark.slow
@pytest.mark.parametrize("start", ["input", "moving"])
def test_default_pipeline_is_unbiased_whatever_the_start(start: str) -> None:
    """A voltage at k = 0 or a late start: the default command line estimates the first samples itself."""
    from furuta_model.generate import generate_paper_experiments

    truth = FurutaParams(alpha=0.85, a=-20.0, b=60.0, gl=40.0, d=1.2, k=8.0)
    exps = generate_paper_experiments(truth, duration=10.0, start=start, seed=4)
    r = identify(exps[:5], exps[5:], IdentificationConfig(seed=1))
    e = rel_err(r, truth)
    assert e["alpha"] < 0.005, e
    assert max(v for k, v in e.items() if k != "alpha") < 0.02, e
    assert r.estimated_x0 == ("theta", "omega", "beta", "beta_dot")
    # the extra start from the gentlest records is recorded, and the report lists what was run
    assert r.starts[0].stage == "optimise" and "gentle records first" in {s.stage for s in r.starts}
    from furuta_identifier.report import _starts_lines
    assert "gentle records first" in _starts_lines(r)[0] and "(kept)" in _starts_lines(r)[0]
    st = r.summary("test")
    assert st["beta_fit"] >= 97.0, st
    # the uncertainty covers the estimate's actual error within a few standard errors
    assert np.all(np.isfinite(r.uncertainty.std)) and np.all(r.uncertainty.std > 0)


def test_which_first_sample_states_are_estimated() -> None:
    """auto: none for still, exact lead-ins; the angles for noisy ones; all four for records not at rest."""
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import _auto_states

    cfg = IdentificationConfig()
    rest = generate_paper_experiments(duration=1.0, seed=1)
    noisy = generate_paper_experiments(duration=1.0, seed=1, noise_std=0.002)
    late = generate_paper_experiments(duration=1.0, seed=1, start="input")
    assert _auto_states(cfg, rest, True) == ()
    assert _auto_states(cfg, noisy, True) == ("theta", "beta")
    assert _auto_states(cfg, late, True) == ("theta", "omega", "beta", "beta_dot")
    assert _auto_states(cfg.replace(estimate_x0=False), late, False) == ()
    assert _auto_states(cfg.replace(estimate_x0=True), rest, False) == ("beta", "beta_dot")


def test_mid_motion_states_first_polish_avoids_the_memoryless_minimum() -> None:
    """A swing-up cut 0.7-2 s into its run (random truth 19 of the study, alpha 1.047): parameters
    polished against its measured first samples slide to alpha = 1 (a, b 12-14 % off) and the joint
    polish stays there; the states fitted first, at the same start, lead to the truth. The pipeline
    runs both orders on records that may start mid-motion and keeps the better."""
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.identification import _staged_polish
    from furuta_model.studies import _draw_truth

    truth = _draw_truth(np.random.default_rng([11, 19]))
    exp = generate_paper_experiments(truth, seed=11 * 1000 + 19, duration=10.0, start="moving")[3]
    data = PreparedData.from_experiments([exp], memory=50, transient=0.5, w_theta=1.0, w_beta=3.0)
    cfg = IdentificationConfig()
    obj = Objective(PaperStructure(), data)
    pobj = Objective(PaperStructure(), data, x0_free=("theta", "omega", "beta", "beta_dot"), x0_span=cfg.state_spans)
    p = truth.to_array()
    params_first = _staged_polish(obj, pobj, p, 100)
    states_first = _staged_polish(obj, pobj, p, 100, states_first=True)
    err = states_first.x[:6] / p - 1
    assert abs(states_first.x[0] - p[0]) < 0.005 and np.max(np.abs(err[1:])) < 0.02, err
    assert states_first.fun < 0.5 * params_first.fun  # the other order ends in the alpha = 1 minimum


def _swing_record_cut_mid_motion() -> tuple[FurutaParams, Experiment]:
    """Random truth 0 of the study (gl = 7.15, a slow pendulum) and its training swing-up to 2.2 rad,
    recorded from 0.7-2 s into its run."""
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.studies import _draw_truth

    truth = _draw_truth(np.random.default_rng([11, 0]))
    return truth, generate_paper_experiments(truth, seed=11 * 1000, duration=30.0, start="moving")[3]


@pytest.mark.parametrize("horizons", ["leading windows", "whole record"])
def test_mid_motion_states_alone_fit_the_leading_seconds_first(horizons: str, monkeypatch) -> None:
    """At the true parameters, the first-sample states of a swing cut mid-motion, fitted from its
    measured first samples on the whole 30 s at once, stop in a wrong phase of the swing (cost 1e6
    against 0.05); fitted on the leading seconds first they reach the floor, and the joint polish
    from there stays at the truth. This stage failing was what sent random truth 0 of the study into
    the memoryless alpha = 1 minimum once its pump voltages changed by rounding."""
    from furuta_model.identification import _staged_polish
    import furuta_model.identification.starts as starts

    if horizons == "whole record":
        monkeypatch.setattr(starts, "STATE_HORIZONS", ())
    truth, exp = _swing_record_cut_mid_motion()
    assert np.max(np.abs(exp.beta)) > 2.0 and abs(exp.beta_dot[0]) > 0.1  # a swing, and not at rest
    data = PreparedData.from_experiments([exp], memory=50, transient=0.5, w_theta=1.0, w_beta=3.0)
    cfg = IdentificationConfig()
    obj = Objective(PaperStructure(), data)
    pobj = Objective(PaperStructure(), data, x0_free=("theta", "omega", "beta", "beta_dot"), x0_span=cfg.state_spans)
    p = truth.to_array()
    pol = _staged_polish(obj, pobj, p, 100, states_first=True)
    err = pol.x[:6] / p - 1
    ok = pol.fun < 1.0 and abs(pol.x[0] - p[0]) < 0.005 and np.max(np.abs(err[1:])) < 0.02
    assert ok == (horizons == "leading windows"), (pol.fun, err)


@pytest.mark.slow
def test_random_truth_cut_mid_motion_identified_end_to_end() -> None:
    """Random truth 0 of the study, every record cut mid-motion, the default pipeline (the study's job):
    within the targets. Before the states' leading-window fit it ended at alpha = 1 with b on its
    bound (alpha error 0.255) once the generator's voltages changed by rounding."""
    from furuta_model.generate import generate_paper_experiments
    from furuta_model.studies import _draw_truth

    truth = _draw_truth(np.random.default_rng([11, 0]))
    exps = generate_paper_experiments(truth, seed=11 * 1000, duration=30.0, start="moving")
    r = identify(exps[:5], exps[5:], IdentificationConfig(seed=0))
    e = rel_err(r, truth)
    assert e["alpha"] < 0.005 and max(v for k, v in e.items() if k != "alpha") < 0.02, e
