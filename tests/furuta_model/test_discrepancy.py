"""Proof of the discrepancy workflow: planted effects are named, clean data gets no name."""
from __future__ import annotations

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, FurutaParams, InvalidInputError
from furuta_model.discrepancy import (EFFECTS, PLANT_RANGES, analyse_residuals, discover, draw_magnitude,
                                      planted_experiments)

N_EXP, DUR = 6, 12.0  # 4 train + 2 test experiments of 12 s (fast subset)


def _params(rng: np.random.Generator) -> FurutaParams:
    p = PAPER_PARAMS.to_array() * rng.uniform(0.9, 1.1, 6)
    p[0] = rng.uniform(0.86, 0.96)
    return FurutaParams.from_array(p)


def _run(effects: dict[str, float], seed: int, n: int = N_EXP, dur: float = DUR, **kw):
    base = _params(np.random.default_rng(seed))
    ex = planted_experiments(base, effects, n_experiments=n, duration=dur, seed=seed)
    return discover(ex[:-2], ex[-2:], seed=seed, **kw)


def _gap_shrinks(r) -> None:
    b, f = r.base.test, r.final.test
    assert f["theta_fit"] + f["beta_fit"] > b["theta_fit"] + b["beta_fit"]
    assert r.final.test_cost < r.base.test_cost


def test_clean_data_names_nothing():
    r = _run({}, seed=11)
    assert r.named_effects == ()
    assert r.unexplained == ()
    # plain BIC alone would often let something through; the held-out check is what rejects it
    for s in r.steps:
        assert not s.kept


@pytest.mark.parametrize("ident,seed", [("arm_coulomb_friction", 21), ("input_dead_zone", 22)])
def test_dead_zone_and_coulomb_friction_are_told_apart(ident, seed):
    v = draw_magnitude(ident, np.random.default_rng(seed))
    r = _run({ident: v}, seed)
    assert r.named_effects == (ident,)
    _gap_shrinks(r)
    got = r.final.params[EFFECTS[ident].param]
    assert got == pytest.approx(v, rel=0.2)


def test_delay_is_not_mistaken_for_a_slower_servo():
    seed = 23
    v = draw_magnitude("input_delay", np.random.default_rng(seed))
    r = _run({"input_delay": v}, seed)
    assert r.named_effects == ("input_delay",)
    _gap_shrinks(r)
    assert r.final.params["delay"] == pytest.approx(v, rel=0.25)


def test_pendulum_side_effect_named():
    seed = 24
    v = draw_magnitude("pendulum_coulomb_friction", np.random.default_rng(seed))
    r = _run({"pendulum_coulomb_friction": v}, seed)
    assert r.named_effects == ("pendulum_coulomb_friction",)
    _gap_shrinks(r)
    d = r.as_dict()
    assert set(d) >= {"base", "steps", "named_effects", "unexplained", "final_params", "final"}
    assert {"theta_fit", "beta_fit"} <= set(d["base"]["test"]) and {"theta_fit", "beta_fit"} <= set(d["final"]["test"])
    kept = [s for s in d["steps"] if s["kept"]]
    assert kept[0]["effect"] == "pendulum_coulomb_friction"
    assert set(kept[0]) >= {"effect", "evidence", "score", "added_params", "test_before", "test_after", "kept"}


def test_two_effects_at_once():
    r = _run({"arm_coulomb_friction": 0.06, "beta_sensor_offset": -0.012}, seed=25, max_effects=3)
    assert set(r.named_effects) == {"arm_coulomb_friction", "beta_sensor_offset"}
    _gap_shrinks(r)


def test_structure_outside_the_library_is_unexplained_not_misnamed():
    # pendulum friction planted, only servo/input candidates offered: nothing may be named, and the
    # pendulum residual must be reported as unexplained
    servo_only = ["arm_coulomb_friction", "input_dead_zone", "input_delay", "voltage_saturation", "input_offset"]
    r = _run({"pendulum_coulomb_friction": 0.3}, seed=27, candidates=servo_only)
    assert r.named_effects == ()
    assert [u["channel"] for u in r.unexplained] == ["pendulum (beta)"]


def test_max_effects_zero_only_analyses():
    r = _run({"arm_coulomb_friction": 0.06}, seed=26, max_effects=0)
    assert r.named_effects == () and r.steps == ()
    a = r.analysis_base
    assert set(a["subsystems"]) == {"servo (theta)", "pendulum (beta)"}
    assert a["regression"]["servo"]["terms"]  # the servo equation error is explained by some term
    assert len(a["segments"]) == 3


def test_bad_inputs():
    ex = planted_experiments(PAPER_PARAMS, {}, n_experiments=2, duration=2.0, seed=0)
    with pytest.raises(InvalidInputError, match="test is empty"):
        discover(ex[:1], [], base_x=PAPER_PARAMS.to_array())
    with pytest.raises(InvalidInputError, match="max_effects"):
        discover(ex[:1], ex[1:], max_effects=-1)
    with pytest.raises(InvalidInputError, match="unknown effect"):
        discover(ex[:1], ex[1:], candidates=["friction_of_the_universe"], base_x=PAPER_PARAMS.to_array())
    with pytest.raises(InvalidInputError, match="unknown effect"):
        planted_experiments(PAPER_PARAMS, {"nope": 1.0}, n_experiments=1, duration=1.0)


def test_planted_generator_is_seeded_and_quantised():
    a = planted_experiments(PAPER_PARAMS, {"input_delay": 0.01}, n_experiments=2, duration=3.0, seed=5)
    b = planted_experiments(PAPER_PARAMS, {"input_delay": 0.01}, n_experiments=2, duration=3.0, seed=5)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x.theta, y.theta)
        np.testing.assert_array_equal(x.u, y.u)
    q = 2 * np.pi / 2048
    np.testing.assert_allclose(np.round(a[0].theta / q) * q, a[0].theta, atol=1e-12)
    assert a[0].source["true_effects"] == {"input_delay": 0.01}


@pytest.mark.slow
@pytest.mark.parametrize("ident", sorted(EFFECTS))
def test_every_library_effect_is_named(ident):
    seed = 300 + sorted(EFFECTS).index(ident)
    rng = np.random.default_rng(seed)
    v = draw_magnitude(ident, rng, amplitude=0.35)
    r = _run({ident: v}, seed, n=6, dur=15.0)
    assert r.named_effects == (ident,)
    _gap_shrinks(r)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
def test_no_false_names_on_clean_data(seed):
    r = _run({}, 500 + seed, n=6, dur=15.0)
    assert r.named_effects == ()


def test_plant_ranges_cover_the_library():
    assert set(PLANT_RANGES) == set(EFFECTS)


def test_analysis_is_json_friendly():
    import json

    ex = planted_experiments(PAPER_PARAMS, {}, n_experiments=2, duration=4.0, seed=3)
    r = discover(ex[:1], ex[1:], base_x=PAPER_PARAMS.to_array(), max_effects=0)
    a = analyse_residuals(r.base, ex[:1], ex[1:])
    a.pop("_plot")
    json.dumps(a)


@pytest.mark.slow
@pytest.mark.parametrize("start", ["input", "moving"])
def test_clean_data_of_any_start_names_nothing(start):
    """Nothing is missing, whatever state the records start in: the initial-state error is estimated,
    not soaked up by candidate terms (before: arm_acceleration_coupling and centrifugal_term named)."""
    seed = 12
    base = _params(np.random.default_rng(seed))
    ex = planted_experiments(base, {}, n_experiments=N_EXP, duration=DUR, seed=seed, start=start)
    r = discover(ex[:-2], ex[-2:], seed=seed)
    assert r.named_effects == ()


@pytest.mark.slow
def test_planted_effect_named_on_records_that_start_mid_motion():
    seed = 21
    v = draw_magnitude("arm_coulomb_friction", np.random.default_rng(seed))
    base = _params(np.random.default_rng(seed))
    ex = planted_experiments(base, {"arm_coulomb_friction": v}, n_experiments=N_EXP, duration=DUR, seed=seed,
                             start="mixed")
    r = discover(ex[:-2], ex[-2:], seed=seed)
    assert r.named_effects == ("arm_coulomb_friction",)
    _gap_shrinks(r)


@pytest.mark.slow
def test_kept_effect_restates_mid_motion_records():
    """Planted Coulomb friction (0.096) on records of mixed starts (bench_discover --start mixed, its first
    case): with the first-sample states left as the base model estimated them, the arm-acceleration
    coupling was named beside the friction to soak up their error; re-fitted under the model that has
    the friction, nothing else is named and the final model reaches the true one's held-out fit."""
    rng = np.random.default_rng(0)
    p = PAPER_PARAMS.to_array() * rng.uniform(0.85, 1.15, 6)
    p[0] = rng.uniform(0.85, 0.97)
    v = draw_magnitude("arm_coulomb_friction", rng, amplitude=0.35)
    ex = planted_experiments(FurutaParams.from_array(p), {"arm_coulomb_friction": v}, n_experiments=6,
                             duration=15.0, seed=100, start="mixed")
    r = discover(ex[:-2], ex[-2:], seed=100)
    assert r.named_effects == ("arm_coulomb_friction",)
    assert r.final.test["theta_fit"] > 99.0 and r.final.test["beta_fit"] > 98.5, r.final.test


def test_free_run_data_is_the_identifications_prepared_data() -> None:
    """discover's data container is a PreparedData: the same packed arrays, plus its residual layout."""
    from furuta_model.discrepancy import _Data
    from furuta_model.experiment import Experiment
    from furuta_model.structure import PreparedData

    ex = planted_experiments(PAPER_PARAMS, {}, n_experiments=2, duration=2.0, seed=0)
    d = _Data.pack(ex, 50, 0.5, 1.0, 3.0)
    p = PreparedData.from_experiments(ex, memory=50, transient=0.5, w_theta=1.0, w_beta=3.0)
    assert isinstance(d, PreparedData)
    for f in ("U", "Yth", "Ybe", "X0", "lengths", "start"):
        assert np.array_equal(getattr(d, f), getattr(p, f)), f
    assert (d.ts, d.memory, d.w_theta, d.w_beta, d.transient) == (p.ts, p.memory, p.w_theta, p.w_beta, p.transient)
    assert d.n_res == 2 * int(p.n_counted.sum())
    k0 = int(d.start[0])
    assert np.array_equal(d.yth, np.concatenate([e.theta[k0:] for e in ex]))
    assert np.array_equal(d.seg_start, [0, ex[0].n - k0])
    e = ex[0]
    n = k0 + 10
    short = Experiment(e.name, e.ts, e.u[:n], e.theta[:n], e.beta[:n], x0=e.x0)
    with pytest.raises(InvalidInputError, match="too short"):
        _Data.pack([short], 50, 0.5, 1.0, 3.0)
