"""The identifier node's prediction modes, model swaps, reset, lag handling and per-topic gates (in-process),
and identification with the real-data configuration."""
from __future__ import annotations

import dataclasses
import json
import math
import pathlib

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from furuta_identifier.identifier_node import REFERENCE_TOPICS, STREAM, IdentifierNode  # noqa: E402
from furuta_model.io.results import load_model, model_to_dict, write_result  # noqa: E402
from furuta_model.streaming import HorizonPredictor  # noqa: E402
from furuta_sim_node.testing import RosHarness, free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros
HERE = pathlib.Path(__file__).resolve().parent
REPO = HERE.parents[1]


def _core():
    import importlib.util

    spec = importlib.util.spec_from_file_location("modes", REPO / "tests/furuta_model/test_streaming_modes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


CORE = _core()


def _physical_result(tmp_path) -> pathlib.Path:
    m = CORE.physical_model()
    d = {"params": dict(m.params), "cost": 0.0, "experiments": [], "summary": {}, "ts": 0.002,
         "structure": {"name": "physical", "effects": list(m.effects), "values": dict(m.params)},
         "controller": CORE.CTRL.as_dict()}
    return write_result(d, tmp_path / "model")


def _node(h: RosHarness, **overrides) -> IdentifierNode:
    return h.add(IdentifierNode(context=h.context,
                                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))


def _call(h, client_node, srv: str):
    cli = client_node.create_client(Trigger, srv)
    assert cli.wait_for_service(timeout_sec=5.0)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 10.0)
    return fut.result()


class Feeder:
    """Publishes a run as a replay does: references, the applied voltage, then the JointState of each sample."""

    def __init__(self, h: RosHarness, exp, outputs=("/furuta/prediction", "/furuta/prediction_error")) -> None:
        self.h, self.exp = h, exp
        c = self.c = h.node("feeder")
        self.pu = c.create_publisher(Float64, "/furuta/applied_voltage", STREAM)
        self.pr = [c.create_publisher(Float64, t, STREAM) for t in REFERENCE_TOPICS]
        self.pj = c.create_publisher(JointState, "/joint_states", STREAM)
        self.got: dict[str, list[JointState]] = {t: [] for t in outputs}
        for t in outputs:
            c.create_subscription(JointState, t, self.got[t].append, STREAM)

    def ready(self, node) -> None:
        assert self.h.spin_until(lambda: self.pj.get_subscription_count() > 0 and self.pu.get_subscription_count() > 0
                                 and all(p.get_subscription_count() > 0 for p in self.pr if node._needs_refs())
                                 and all(self.c.count_publishers(t) > 0 for t in self.got), 10.0)
        self.h.spin_for(0.3)

    def send(self, k0: int, k1: int, every: int = 5) -> None:
        e, x = self.exp, self.exp.extras
        for k in range(k0, k1):
            for p, name in zip(self.pr, ("target_theta", "target_alpha", "feedforward")):
                p.publish(Float64(data=float(x[name][k])))
            self.pu.publish(Float64(data=float(e.u[k])))
            m = JointState(name=["arm_joint", "pendulum_joint"], position=[float(e.theta[k]), float(e.beta[k])])
            m.header.stamp.sec, m.header.stamp.nanosec = int(k * 0.002), int(round((k * 0.002 % 1) * 1e9))
            self.pj.publish(m)
            if k % every == 0:
                self.h.spin_for(0.002)


def test_horizon_mode_publishes_one_prediction_and_its_error_per_measurement(tmp_path) -> None:
    exp = CORE.closed_loop_run(n=600)
    res = _physical_result(tmp_path)
    with RosHarness(free_domain_id(41)) as h:
        node = _node(h, model=str(res), mode="horizon", horizon=50, on_lag="hold_order")
        assert node.model.structure == "physical" and node._needs_refs()
        f = Feeder(h, exp)
        f.ready(node)
        f.send(0, exp.n)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction_error"]) >= exp.n, 30.0)
        h.spin_for(0.2)
        pred, err = f.got["/furuta/prediction"], f.got["/furuta/prediction_error"]
        assert len(pred) == len(err) == exp.n == node.n_predictions  # exactly one per measurement
        assert node.n_reanchors == 0  # the re-anchor guard is silent on the model's own data
        # the node is the core's HorizonPredictor, sample for sample
        hp = HorizonPredictor(load_model(res), horizon=50, controller=CORE.CTRL)
        ref = CORE.stream(hp, exp)
        np.testing.assert_allclose([m.position[1] for m in pred], [r.beta for r in ref], rtol=0, atol=1e-12)
        np.testing.assert_allclose([m.position[1] for m in err], exp.beta - [m.position[1] for m in pred], atol=1e-12)
        assert [m.header.stamp.nanosec for m in pred[:3]] == [0, 2_000_000, 4_000_000]  # the measurement's stamps
        assert np.max(np.abs([m.position[1] for m in err[200:]])) < 1e-5  # exact model, noise-free data

        # ~/reset: the next measurement starts afresh (horizon 0: predicted = measured)
        r = _call(h, f.c, "/furuta_identifier/reset")
        assert r.success
        f.send(exp.n - 5, exp.n, every=1)  # a stamp jump back too, but the reset comes first
        assert h.spin_until(lambda: len(err) >= exp.n + 5, 10.0)
        assert err[exp.n].position[1] == 0.0


def test_horizon_re_anchors_are_counted_by_the_node(tmp_path) -> None:
    """A warm start planted a pendulum turn off mid-stream: the predictor's guard re-anchors the window
    from the cold start, and the node counts it (``n_reanchors``), still one prediction per measurement."""
    exp = CORE.closed_loop_run(n=600)
    res = _physical_result(tmp_path)
    with RosHarness(free_domain_id(76)) as h:
        node = _node(h, model=str(res), mode="horizon", horizon=50, on_lag="hold_order")
        f = Feeder(h, exp)
        f.ready(node)
        f.send(0, 400)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction_error"]) >= 400, 30.0)
        node.predictor._guess = node.predictor._guess + np.array([0.0, 0.0, 2 * math.pi, 0.0])
        f.send(400, exp.n)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction_error"]) >= exp.n, 30.0)
        h.spin_for(0.2)
        err = f.got["/furuta/prediction_error"]
        assert len(err) == exp.n == node.n_predictions
        assert node.n_reanchors == 1 == node.predictor.n_reanchors
        assert np.max(np.abs([m.position[1] for m in err[200:]])) < 1e-5  # no sample lost the measurement


def test_reanchor_tol_parameter_reaches_the_horizon_predictor(tmp_path) -> None:
    """``reanchor_tol`` sets the guard's threshold (counts RMS); a negative value switches it off, and
    the default is the predictor's."""
    from furuta_model.streaming import DEFAULT_REANCHOR_TOL

    res = _physical_result(tmp_path)
    with RosHarness(free_domain_id(77)) as h:
        tols = [_node(h, model=str(res), mode="horizon", **kw).predictor.reanchor_tol
                for kw in ({}, {"reanchor_tol": 3.5}, {"reanchor_tol": -1.0})]
    assert tols == [DEFAULT_REANCHOR_TOL, 3.5, None]


def test_the_noise_model_a_result_carries_reaches_the_horizon_predictor(tmp_path) -> None:
    """A result.json with a noise model (furuta_model.noise_model): horizon mode publishes the plant model's
    prediction plus its correction, as the core's predictor does sample for sample; ``noise_model`` false,
    another horizon or another controller leave the plant model alone."""
    from furuta_model.noise_model import NoiseModel

    exp = CORE.closed_loop_run(n=700)
    rng = np.random.default_rng(5)
    nm = NoiseModel(50, (0, 10, 25), rng.normal(scale=0.3, size=(2, 6)), 0.002, start=100,
                    controller=CORE.CTRL.as_dict())
    with_nm = dataclasses.replace(load_model(_physical_result(tmp_path)), noise_models=(nm,))
    res = write_result(model_to_dict(with_nm), tmp_path / "with-nm")
    ctrl2 = tmp_path / "other.toml"
    ctrl2.write_text("kp_theta = 2.0\nkd_theta = 1.8\nkp_alpha = 30.0\nkd_alpha = 2.5\ntau = 50.0\n")
    with RosHarness(free_domain_id(79)) as h:
        used = [_node(h, model=str(res), mode="horizon", **kw).predictor.noise_model is not None
                for kw in ({}, {"noise_model": False}, {"horizon": 30}, {"controller_file": str(ctrl2)})]
    assert used == [True, False, False, False]
    with RosHarness(free_domain_id(78)) as h:
        node = _node(h, model=str(res), mode="horizon", horizon=50, on_lag="hold_order")
        f = Feeder(h, exp, outputs=("/furuta/prediction", "/furuta/prediction_error", "/furuta/prediction_model"))
        f.ready(node)
        f.send(0, exp.n)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction_error"]) >= exp.n, 30.0)
        h.spin_for(0.2)
        pred = f.got["/furuta/prediction"]
        ref = CORE.stream(HorizonPredictor(load_model(res), horizon=50, controller=CORE.CTRL), exp)
        assert any(r.noise_beta != 0.0 for r in ref)
        np.testing.assert_allclose([m.position[1] for m in pred], [r.beta for r in ref], rtol=0, atol=1e-12)
        # beside it, the plant model's own prediction (the residual that shows a model going stale)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction_model"]) >= exp.n, 10.0)
        alone = CORE.stream(HorizonPredictor(load_model(res), horizon=50, controller=CORE.CTRL, noise_model=None), exp)
        np.testing.assert_allclose([m.position[0] for m in f.got["/furuta/prediction_model"]], [r.theta for r in alone],
                                   rtol=0, atol=1e-12)


def _lead_in_core():
    import importlib.util

    spec = importlib.util.spec_from_file_location("lead_in", REPO / "tests/furuta_model/test_streaming_lead_in.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_a_lead_in_model_takes_each_runs_zero_and_reset_restarts_it(tmp_path) -> None:
    LI = _lead_in_core()
    m = LI.model()
    res = write_result({**model_to_dict(m), "controller": CORE.CTRL.as_dict()}, tmp_path / "lead")
    exp = LI.lead_in_run(n=LI.T_B + 100)
    with RosHarness(free_domain_id(48)) as h:
        node = _node(h, model=str(res), mode="horizon", horizon=20, window=20, on_lag="hold_order")
        assert node.model.lead_in == (1.0, 4.0) and node.predictor.lead_in == (1.0, 4.0)
        f = Feeder(h, exp)
        f.ready(node)
        f.send(0, exp.n)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= exp.n, 60.0)
        pred = f.got["/furuta/prediction"]
        assert node.predictor.n_lead_in_swaps == 1 and node.predictor.notes == []  # swapped once, logged
        assert node.predictor.lead_in_values["grav_off"] == pytest.approx(LI.ZERO, abs=3e-4)
        ref = LI.stream(LI.HorizonPredictor(load_model(res), horizon=20, window=20, controller=CORE.CTRL), exp)
        np.testing.assert_allclose([p.position[1] for p in pred], [r.beta for r in ref], rtol=0, atol=1e-12)
        # ~/reset: a new run, whose lead-in starts again (the fitted zero until its t_b)
        assert _call(h, f.c, "/furuta_identifier/reset").success
        f.send(0, 10, every=1)
        assert h.spin_until(lambda: len(pred) >= exp.n + 10, 10.0)
        assert node.predictor.lead_in_values == {} and node.predictor.plant is node.predictor._fitted_plant
    with RosHarness(free_domain_id(49)) as h:  # lead_in_zero false: the fitted zero for every run
        assert _node(h, model=str(res), mode="horizon", lead_in_zero=False).predictor.lead_in is None


def test_disturbance_parameters_reach_the_predictor(tmp_path) -> None:
    res = _physical_result(tmp_path)
    with RosHarness(free_domain_id(47)) as h:
        node = _node(h, model=str(res), mode="horizon", disturbance="grav_off, u_off", disturbance_weight=0.25)
        assert isinstance(node.predictor, HorizonPredictor)
        assert node.predictor.disturbance == ("grav_off", "u_off") and node.predictor.disturbance_weight == 0.25
        plain = _node(h, model=str(res), mode="horizon")
        assert plain.predictor.disturbance == ()
        # the kernels were loaded at start-up, not by the first measurement (the model's controller in the loop)
        assert ("physical", True) in plain._warmed
        assert _node(h, model=str(res), mode="horizon", predict=False)._warmed == set()


def test_six_parameter_changes_are_one_swap_and_a_bad_value_is_refused(tmp_path) -> None:
    with RosHarness(free_domain_id(42)) as h:
        node = _node(h, on_lag="hold_order")
        swaps = []
        orig = node._swap
        node._swap = lambda m, why: (swaps.append(why), orig(m, why))
        new = {"alpha": 0.95, "a": -12.0, "b": 30.0, "gl": 20.0, "d": 0.5, "k": 4.0}
        for k, v in new.items():  # one by one, as `ros2 param set` would
            assert node.set_parameters([Parameter(k, value=v)])[0].successful
        r = node.set_parameters([Parameter("gl", value=-1.0)])[0]
        assert not r.successful and "gl" in r.reason
        assert swaps == []  # applied with the next measurement
        f = Feeder(h, CORE.closed_loop_run(n=30), outputs=("/furuta/prediction",))
        f.ready(node)
        f.send(0, 5, every=1)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= 5, 10.0)
        assert node._ref_subs == []  # the paper's model in open loop reads no references
        assert len(swaps) == 1 and node.model.paper_params().as_dict() == new
        assert not node.set_parameters([Parameter("model", value=str(tmp_path / "none.json"))])[0].successful


def test_an_unread_topic_does_not_hold_the_others_back() -> None:
    with RosHarness(free_domain_id(43)) as h:
        node = _node(h, wait_for_subscribers=1, wait_timeout=60.0, on_lag="hold_order")
        f = Feeder(h, CORE.closed_loop_run(n=200), outputs=("/furuta/prediction",))  # nobody reads the others
        f.ready(node)
        f.send(0, 200)
        ok = h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= 200, 10.0)
        assert ok, (node.n_measurements, node.n_predictions, node.n_dropped, len(f.got["/furuta/prediction"]),
                    node._out_pred.open, len(node._out_pred.held))
        assert not node._out_corr.open and len(node._out_corr.held) == 200


def test_catch_up_drops_to_the_latest_and_reinitialises() -> None:
    exp = CORE.closed_loop_run(n=1700)
    with RosHarness(free_domain_id(44)) as h:
        node = _node(h, lag_budget=0.002, on_lag="catch_up")  # 2 ms: a burst of 1500 samples runs far behind it
        f = Feeder(h, exp, outputs=("/furuta/prediction",))
        f.ready(node)
        f.send(0, 1500, every=10**9)  # all at once, then spin
        assert h.spin_until(lambda: node.n_measurements >= 1500, 20.0)
        h.spin_for(0.3)
        f.send(1500, exp.n, every=1)  # then at the node's pace again
        assert h.spin_until(lambda: node.n_measurements >= exp.n, 20.0)
        h.spin_for(0.3)
        assert node.n_dropped > 0 and node.n_predictions > 0
        assert node.n_predictions + node.n_dropped == exp.n == node.n_measurements
        assert len(f.got["/furuta/prediction"]) == node.n_predictions
        assert node.predictor.n_resets >= 1  # re-initialised from the latest after dropping
        # what it predicted left close to its measurement's arrival (the check is made before the
        # prediction is computed, and a loaded machine adds scheduling delay); holding the order
        # here, the last ones would have waited for the whole burst (seconds)
        assert node.latency_stats()["p50"] < 0.05


QUBE = REPO.parent / "shared" / "data" / "qube-servo2"
CSVS = sorted(QUBE.glob("*.csv"))


@pytest.mark.skipif(len(CSVS) < 16, reason=f"real QUBE-Servo 2 data not found at {QUBE}")
def test_real_config_identifies_like_the_cli_and_a_bad_bag_keeps_the_model(tmp_path) -> None:
    from furuta_identifier.cli_identify import main as identify_main
    from furuta_identifier.cli_import import main as import_main

    spec_mod = _load("test_real_result", HERE / "test_real_result.py")
    files = [CSVS[0], CSVS[1], CSVS[-1]]
    assert import_main(["--format", "qube", *map(str, files), "--out", str(tmp_path / "bags")]) == 0
    bags = [str(tmp_path / "bags" / f.stem) for f in files]
    cfg = spec_mod.short_config(tmp_path)
    assert identify_main(["--config", str(cfg), "--train", *bags[:2], "--test", bags[2], "--out",
                          str(tmp_path / "cli"), "--quiet"]) == 0
    cli = json.loads((tmp_path / "cli" / "result.json").read_text())
    with RosHarness(free_domain_id(45)) as h:
        node = _node(h, config=str(cfg), train_bags=bags[:2], test_bags=bags[2:], out_dir=str(tmp_path / "node"),
                     mode="horizon")
        c = h.node("client")
        progress: list[dict] = []
        from std_msgs.msg import String

        c.create_subscription(String, "/furuta_identifier/progress", lambda m: progress.append(json.loads(m.data)), 50)
        assert _call(h, c, "/furuta_identifier/identify").success
        assert h.spin_until(lambda: any(p.get("stage") in ("done", "error") for p in progress), 240.0)
        assert progress[-1]["stage"] == "done", progress[-1]
        d = json.loads((tmp_path / "node" / "result.json").read_text())
        assert d["params"] == cli["params"]  # the same pipeline: the same parameters
        assert node.model.structure == "physical" and node.model.params["gl"] == cli["params"]["gl"]
        assert node._needs_refs()  # horizon mode with the configuration's controller in the loop
        good = node.model
        # a bag that is not readable: logged, reported, the model stays
        bad = tmp_path / "bad"
        bad.mkdir()
        (bad / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        node.set_parameters([Parameter("train_bags", value=[str(bad)])])
        progress.clear()
        assert _call(h, c, "/furuta_identifier/identify").success
        assert h.spin_until(lambda: any(p.get("stage") in ("done", "error") for p in progress), 60.0)
        assert progress[-1]["stage"] == "error" and node.model is good and node.last_error


def test_a_failed_fit_is_not_installed() -> None:
    from furuta_identifier.identifier_node import _failed_fit

    ok = {"cost": 1.0, "summary": {"train": {"theta_fit": 90.0, "beta_fit": 80.0}}}
    assert _failed_fit(ok, 0.0) is None
    # the paper's free run on the real runs: training theta -38 %, beta -3588 %
    assert "theta fit" in _failed_fit({**ok, "summary": {"train": {"theta_fit": -38.0, "beta_fit": -3588.0}}}, 0.0)
    assert "beta fit" in _failed_fit({**ok, "summary": {"train": {"theta_fit": 62.0, "beta_fit": -3588.0}}}, 0.0)
    assert "non-finite" in _failed_fit({**ok, "cost": None}, 0.0)
    assert _failed_fit(ok, 85.0) is not None  # min_train_fit


def _load(name: str, path: pathlib.Path):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_without_message_info_the_arrival_comes_from_the_stamps() -> None:
    """The EventsExecutor cannot pass the message info: arrival = stamp + the smallest delay seen. A
    source that starts again from stamp 0 starts a new offset (else every later sample looks late)."""
    exp = CORE.closed_loop_run(n=300)
    with RosHarness(free_domain_id(46)) as h:
        node = h.add(IdentifierNode(message_info=False, context=h.context,
                                    parameter_overrides=[Parameter("on_lag", value="hold_order")]))
        f = Feeder(h, exp, outputs=("/furuta/prediction",))
        f.ready(node)
        f.send(0, exp.n, every=1)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= exp.n, 20.0)
        h.spin_for(1.0)
        f.send(0, 50, every=1)  # the stream restarts: stamps from 0 again, 1 s later
        assert h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= exp.n + 50, 20.0)
        lat = np.asarray(node.latencies)
        assert lat.size == exp.n + 50 and np.all(np.isfinite(lat)) and np.all(lat >= 0)
        assert lat[exp.n] < 0.5  # measured from the new stream's own start, not 1 s + 0.6 s late


def test_an_effect_model_predicts_as_the_cores_streaming_predictor(effect_result) -> None:
    """model:= a result.json of the free-run structure with effects (identify over an EffectStructure):
    the node's open-loop prediction is the core's StreamingPredictor of that file, sample for sample."""
    from furuta_model import PAPER_PARAMS
    from furuta_model.effects import simulate_with_effects
    from furuta_model.experiment import Experiment
    from furuta_model.streaming import StreamingPredictor

    n = 500
    rng = np.random.default_rng(2)
    u = np.repeat(rng.uniform(-1.5, 1.5, n // 50), 50)
    tr = simulate_with_effects(PAPER_PARAMS, {"pendulum_coulomb_friction": 0.1}, u, x0=(0.0, 0.0, 0.2, 0.0))
    z = np.zeros(n)
    exp = Experiment("eff", 0.002, u, tr.theta, tr.beta,
                     extras={"target_theta": z, "target_alpha": z, "feedforward": z})
    with RosHarness(free_domain_id(74)) as h:
        node = _node(h, model=str(effect_result), mode="open_loop", on_lag="hold_order")
        assert node.model.structure == "effects" and not node._needs_refs()
        f = Feeder(h, exp)
        f.ready(node)
        f.send(0, n)
        assert h.spin_until(lambda: len(f.got["/furuta/prediction"]) >= n, 30.0)
        pred = f.got["/furuta/prediction"]
        sp = StreamingPredictor(load_model(effect_result), ts=0.002)
        ref = [sp.update(k * 0.002, u[k], theta=tr.theta[k], beta=tr.beta[k]) for k in range(n)]
        np.testing.assert_allclose([m.position[1] for m in pred], [r.beta for r in ref], rtol=0, atol=1e-12)
        np.testing.assert_allclose([m.position[0] for m in pred], [r.theta for r in ref], rtol=0, atol=1e-12)
        assert np.max(np.abs([r.beta for r in ref] - tr.beta)) > 1e-3  # another model than the data's
