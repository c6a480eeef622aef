"""The discrepancy workflow on records that do not start at rest (issue 11): planted effects named alone."""
from __future__ import annotations

import numpy as np

from furuta_model import PAPER_PARAMS, FurutaParams
from furuta_model.discrepancy import discover, draw_magnitude, planted_experiments


def _planted(effect: str, seed: int):
    rng = np.random.default_rng(0)
    p = PAPER_PARAMS.to_array() * rng.uniform(0.85, 1.15, 6)
    p[0] = rng.uniform(0.85, 0.97)
    v = draw_magnitude(effect, rng, amplitude=0.35)
    ex = planted_experiments(FurutaParams.from_array(p), {effect: v}, n_experiments=6, duration=15.0,
                             seed=seed, start="mixed")
    return p, v, ex


def test_kept_effect_is_identified_afresh_off_the_memoryless_minimum():
    """Planted reaction of the pendulum on the arm (0.665) on records of mixed starts (bench_discover
    --start mixed --only pendulum_reaction_on_arm): the base model, lacking it, settles at alpha = 1.000
    for a true 0.923; the kept model's local refit and the state/parameter alternation stayed there
    (training cost 2.9x the true model's) and the next round named centrifugal_term to make up the rest.
    Identified afresh with the effect, the model reaches the truth and nothing else is named."""
    p, v, ex = _planted("pendulum_reaction_on_arm", 100)
    r = discover(ex[:-2], ex[-2:], seed=100)
    assert r.named_effects == ("pendulum_reaction_on_arm",)
    got = r.final.params
    assert abs(got["alpha"] - p[0]) < 0.005, got
    assert abs(got["r_react"] - v) < 0.02 * abs(v), (got["r_react"], v)
    assert r.final.test["theta_fit"] > 99.0 and r.final.test["beta_fit"] > 99.0, r.final.test
