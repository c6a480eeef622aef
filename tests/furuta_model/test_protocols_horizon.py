"""The twin's own criterion (protocols.HorizonPrediction): y(t | t - H) from the streaming predictor's
moving-horizon estimate, batch. It is the horizon predictor's figure (the streaming predictor's
predictions on the same run), exact on the model's own data, and its least-squares fit recovers a
planted parameter set from a perturbed start."""
from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
from scipy import signal

from furuta_model import protocols as P
from furuta_model.controller import PDController
from furuta_model.errors import InvalidInputError
from furuta_model.experiment import Experiment
from furuta_model.io.results import IdentifiedModel
from furuta_model.streaming import HorizonPredictor

CTRL = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
TS = 0.002
EFFECTS = ["arm_acceleration_coupling", "pendulum_reaction_on_arm", "input_delay", "gravity_offset"]
TRUTH = {"a": -3.0, "b": 24.0, "gl": 128.0, "d": 0.27, "k_acc": 1.02, "r_react": 0.24, "delay": 0.003,
         "grav_off": 0.003}


def _structure() -> P.PhysicalStructure:
    return P.PhysicalStructure(effects=EFFECTS)


def _planted(seed: int, n: int, truth: dict[str, float] = TRUTH) -> Experiment:
    """A closed-loop run of the physical model with the QUBE controller (slow target ramps, a smoothed
    random feed-forward), as test_protocols plants them."""
    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    ff = signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])
    extras = {"target_theta": np.cumsum(slopes) * TS, "target_alpha": np.zeros(n), "feedforward": ff}
    src = {"controller": CTRL.as_dict()}
    dummy = Experiment("dummy", TS, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0, structure=_structure())
    th, be, ub, ok = sim.simulate(sim.x_init(truth), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment(f"planted{seed}", TS, ub, th, be, source=src, extras=extras)


def _protocol(**kw) -> P.HorizonPrediction:
    return P.HorizonPrediction(structure=_structure(), start_time=0.3, **kw)


def test_on_the_models_own_data_every_prediction_is_exact() -> None:
    exp = _planted(1, 2000)
    for drive in P.horizon.WINDOW_DRIVES:
        hp = _protocol(window_drive=drive)
        th, be, xs, ok = hp.horizon_predict(hp.x_init(TRUTH), exp)
        m = hp._scored_mask(exp)
        assert ok and m.sum() > 1500  # the windows tile the run from start_time + 1 sample on
        assert np.max(np.abs(th[m] - exp.theta[m])) < 1e-8 and np.max(np.abs(be[m] - exp.beta[m])) < 1e-8, drive
        assert np.max(np.abs(hp.residuals(hp.x_init(TRUTH), [exp]))) < 1e-7


def test_it_is_the_streaming_horizon_predictors_figure() -> None:
    """A wrong model (gl, d, delay off): every y(t | t - H) equals the streaming predictor's (warm-started
    Gauss-Newton, converged: the same estimate), so the fit optimises what the twin scores."""
    exp = _planted(2, 1200)
    wrong = dict(TRUTH, gl=120.0, d=0.4, delay=0.002)
    hp = _protocol(stride=1, scored="end", iterations=4)
    x = hp.x_init(wrong)
    th, be, _, ok = hp.horizon_predict(x, exp)
    model = IdentifiedModel("physical", dict(zip(P.PHYS_NAMES, map(float, hp.full_vector(x)))), tuple(EFFECTS), TS,
                            None)
    pr = HorizonPredictor(model, horizon=50, window=100, controller=CTRL, iterations=4)
    pr.jacobian_every = 1
    x_ = exp.extras
    sth, sbe = np.empty(exp.n), np.empty(exp.n)
    for k in range(exp.n):
        p = pr.update(k * TS, exp.u[k], theta=exp.theta[k], beta=exp.beta[k], target_theta=x_["target_theta"][k],
                      target_alpha=x_["target_alpha"][k], feedforward=x_["feedforward"][k])
        sth[k], sbe[k] = p.theta, p.beta
    ends = np.array(list(hp.ends(exp)))
    assert ok and ends[0] == 200
    err = np.abs(be[ends] - exp.beta[ends])
    assert np.median(err) > 1e-4  # the model is wrong: a real comparison
    np.testing.assert_allclose(th[ends], sth[ends], rtol=0, atol=2e-6)
    np.testing.assert_allclose(be[ends], sbe[ends], rtol=0, atol=2e-6)


def test_fit_recovers_planted_parameters() -> None:
    exps = [_planted(3, 3000), _planted(4, 3000)]
    hp = _protocol(iterations=2)
    rng = np.random.default_rng(5)
    start = hp.x_init({k: v * rng.uniform(0.93, 1.07) for k, v in TRUTH.items()})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        f = P.fit(hp, exps, start, max_nfev=25)
    for k in ("a", "b", "gl", "k_acc", "r_react", "delay"):
        assert f.params[k] == pytest.approx(TRUTH[k], rel=0.01), k
    assert f.fun < 1e-8 * float(np.sum(hp.residuals(start, exps) ** 2)) + 1e-10


def test_joint_cost_appends_the_weighted_closed_loop() -> None:
    exp = _planted(6, 1500)
    x = _protocol().x_init(dict(TRUTH, gl=125.0))
    h = _protocol().residuals(x, [exp])
    j = _protocol(closed_loop_weight=0.25).residuals(x, [exp])
    cl = P.ClosedLoop(structure=_structure(), start_time=0.3).residuals(x, [exp])
    np.testing.assert_array_equal(j[: h.size], h)
    np.testing.assert_allclose(j[h.size:], 0.5 * cl, rtol=0, atol=0)


def test_bad_options_are_refused() -> None:
    with pytest.raises(InvalidInputError, match="stride >= horizon"):
        _protocol(stride=10, scored="window")
    with pytest.raises(InvalidInputError, match="window_drive"):
        _protocol(window_drive="measured")
    with pytest.raises(InvalidInputError, match="scored"):
        _protocol(scored="all")
    with pytest.raises(InvalidInputError, match="closed_loop_weight"):
        _protocol(closed_loop_weight=-1.0)


def test_identify_runs_it_as_a_stage() -> None:
    """identify_real's last stage (``closed_loop.horizon_stage``): identify() without search, the
    least-squares fit of this protocol from the previous stage's values."""
    from furuta_model.protocols.pipeline import _stage_config
    from furuta_model.identification import identify

    exps = [_planted(7, 2500)]
    hp = _protocol()
    start = hp.x_init(dict(TRUTH, gl=124.0, a=-2.9))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(exps, (), _stage_config(12), structure=hp, x_init=start)
    assert r.fit.params["gl"] == pytest.approx(TRUTH["gl"], rel=2e-3)
    assert r.fit.params["a"] == pytest.approx(TRUTH["a"], rel=2e-2)


def test_config_key_horizon_stage() -> None:
    from furuta_model.errors import ConfigError

    base = {"closed_loop": {"horizon_stage": {"horizon": 50, "window": 100, "max_nfev": 5}}}
    cfg = P.RealDataConfig.from_mapping(base)
    hp = cfg.horizon_protocol(cfg.structures()[2])
    assert isinstance(hp, P.HorizonPrediction) and hp.k_ahead == 50 and hp.mhe_window == 100 and hp.stride == 50
    assert cfg.as_dict()["horizon_stage"] == {"horizon": 50, "window": 100, "max_nfev": 5}
    assert "horizon_stage" not in P.RealDataConfig.from_mapping({}).as_dict()  # unchanged without the key
    for bad in ({"horizon_stage": {"horizn": 50}}, {"horizon_stage": {"stride": 10, "scored": "window"}},
                {"horizon_stage": {"max_nfev": 0}}, {"horizon_stage": {}, "per_run": ["u_off"]}):
        with pytest.raises(ConfigError, match="horizon_stage"):
            P.RealDataConfig.from_mapping({"closed_loop": bad})


def test_identify_real_ends_with_the_horizon_stage() -> None:
    """``closed_loop.horizon_stage`` in a config: identify_real's last closed-loop stage, whose fit is the
    closed-loop result a result.json carries (and ``--stage`` reads back)."""
    from furuta_model.io.results import model_from_dict, real_result_to_dict

    exps = [_planted(10, 1500)]
    cfg = P.RealDataConfig(effects=tuple(EFFECTS), curriculum=(None,), max_nfev=2, start_time=0.3,
                           controller=CTRL, horizon_stage={"max_nfev": 2, "stride": 100, "scored": "window"})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = P.identify_real(exps, [], cfg)
    stages = r.fits["closed_loop_stages"]
    assert len(stages) == 2 and stages[-1] is r.fits["closed_loop"]
    assert stages[-1].structure["k_ahead"] == 50 and stages[-1].structure["stride"] == 100
    d = real_result_to_dict(r, train=exps, test=[])
    assert d["params"] == pytest.approx(stages[-1].params)
    assert d["config"]["horizon_stage"]["max_nfev"] == 2
    assert model_from_dict(d).params["gl"] == pytest.approx(stages[-1].params["gl"])
