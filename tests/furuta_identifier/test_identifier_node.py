"""The identifier node in-process: service errors, identification from bags, latched result, prediction."""
from __future__ import annotations

import json
import math
import struct

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64, Float64MultiArray, String  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from furuta_identifier.identifier_node import LATCHED, STREAM, IdentifierNode, float64_value  # noqa: E402
from furuta_model import PAPER_PARAMS, FurutaParams, correct_offline, simulate  # noqa: E402
from furuta_model.experiment import Experiment  # noqa: E402
from furuta_model.initial_state import pre_sample_state  # noqa: E402
from furuta_model.io.bags import write_experiment_bag  # noqa: E402
from furuta_sim_node.testing import RosHarness, free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros
TS = 0.002


def _node(h: RosHarness, **overrides) -> IdentifierNode:
    return h.add(IdentifierNode(context=h.context,
                                parameter_overrides=[Parameter(k, value=v) for k, v in overrides.items()]))


def _call(h: RosHarness, client_node, srv: str):
    cli = client_node.create_client(Trigger, srv)
    assert cli.wait_for_service(timeout_sec=5.0)
    fut = cli.call_async(Trigger.Request())
    assert h.spin_until(fut.done, 10.0)
    return fut.result()


def _bag(tmp_path, name: str, truth: FurutaParams, seed: int, n: int = 1500):
    rng = np.random.default_rng(seed)
    t = np.arange(n) * TS
    u = sum(0.15 * np.sin(2 * np.pi * f * t + rng.uniform(0, 6.3)) for f in (0.4, 0.9, 1.7, 2.6))
    tr = simulate(truth, u, ts=TS, memory=50)
    e = Experiment(name, TS, u, tr.theta, tr.beta, tr.omega, tr.beta_dot, x0=(0.0, 0.0, 0.0, 0.0))
    path = tmp_path / name
    write_experiment_bag(path, e)
    return path


def test_identify_service_errors_keep_the_node_alive(tmp_path) -> None:
    with RosHarness(free_domain_id(21)) as h:
        node = _node(h, predict=False)
        c = h.node("client")
        r = _call(h, c, "/furuta_identifier/identify")
        assert not r.success and "no training bags" in r.message
        node.set_parameters([Parameter("train_bags", value=[str(tmp_path / "nope")])])
        r = _call(h, c, "/furuta_identifier/identify")
        assert not r.success and "does not exist" in r.message and "nope" in r.message
        (tmp_path / "notabag").mkdir()
        node.set_parameters([Parameter("train_bags", value=[str(tmp_path / "notabag")])])
        r = _call(h, c, "/furuta_identifier/identify")
        assert not r.success and "metadata.yaml" in r.message
        assert not node.busy()


def test_identify_publishes_latched_params_writes_result_and_refuses_second_call(tmp_path) -> None:
    truth = FurutaParams(alpha=0.88, a=-12.0, b=30.0, gl=30.0, d=0.6, k=6.0)
    train = [str(_bag(tmp_path, f"tr{i}", truth, i)) for i in range(2)]
    test = [str(_bag(tmp_path, "te0", truth, 9))]
    out = tmp_path / "out"
    with RosHarness(free_domain_id(22)) as h:
        node = _node(h, train_bags=train, test_bags=test, population=10, iterations=8, seed=1,
                     out_dir=str(out), predict=False)
        c = h.node("client")
        progress: list[dict] = []
        c.create_subscription(String, "/furuta_identifier/progress", lambda m: progress.append(json.loads(m.data)), 50)
        r = _call(h, c, "/furuta_identifier/identify")
        assert r.success, r.message
        r2 = _call(h, c, "/furuta_identifier/identify")
        assert not r2.success and "already running" in r2.message
        assert h.spin_until(lambda: any(p.get("stage") in ("done", "error") for p in progress), 150.0)
        final = progress[-1]
        assert final["stage"] == "done", final
        assert any(p.get("stage") not in ("done", "read") for p in progress), "search progress expected"
        # a subscriber that arrives late still gets the parameters (transient local)
        got: list[Float64MultiArray] = []
        late = h.node("late")
        late.create_subscription(Float64MultiArray, "/furuta/identified_params", got.append, LATCHED)
        assert h.spin_until(lambda: bool(got), 10.0)
        msg = got[0]
        assert msg.layout.dim[0].label == "alpha,a,b,gl,d,k"
        est = FurutaParams.from_array(msg.data)
        assert est == node.last_result.params
        assert node.get_parameter("gl").value == pytest.approx(est.gl)
        # polished estimate recovers the planted truth (noise-free data)
        assert est.gl == pytest.approx(truth.gl, rel=0.02)
        from furuta_model.io.bags import read_experiment
        from furuta_model.metrics import fit_percent
        e = read_experiment(test[0])
        sim = simulate(est, e.u, ts=TS, memory=50, x0=e.x0)
        assert fit_percent(e.beta, sim.beta) > 95.0
        assert fit_percent(e.theta, sim.theta) > 95.0
        res = json.loads((out / "result.json").read_text())
        assert "params" in json.dumps(res)


def test_prediction_matches_offline_and_gap_reinitialises() -> None:
    rng = np.random.default_rng(4)
    n = 600
    u = 0.4 * np.sin(2 * np.pi * 0.8 * np.arange(n) * TS) + 0.1 * rng.standard_normal(n)
    truth = FurutaParams(alpha=0.9, a=-14.0, b=35.0, gl=26.0, d=0.9, k=5.0)
    tr = simulate(truth, u, ts=TS, memory=50)
    beta_meas = tr.beta + 0.02  # a constant offset the bias correction removes
    with RosHarness(free_domain_id(23)) as h:
        node = _node(h, pairing="order", on_lag="hold_order")  # the burst below runs far behind: keep every sample
        c = h.node("feeder")
        pu = c.create_publisher(Float64, "/furuta/applied_voltage", STREAM)  # the default input
        pj = c.create_publisher(JointState, "/joint_states", STREAM)
        pred: list[JointState] = []
        corr: list[JointState] = []
        c.create_subscription(JointState, "/furuta/prediction", pred.append, STREAM)
        c.create_subscription(JointState, "/furuta/prediction_corrected", corr.append, STREAM)
        assert h.spin_until(lambda: pu.get_subscription_count() > 0 and pj.get_subscription_count() > 0
                            and c.count_publishers("/furuta/prediction_corrected") > 0, 10.0)
        h.spin_for(0.3)

        def js(k: int, stamp: float) -> JointState:
            m = JointState()
            m.header.stamp.sec = int(stamp)
            m.header.stamp.nanosec = int(round((stamp - int(stamp)) * 1e9))
            m.name = ["arm_joint", "pendulum_joint"]
            m.position = [float(tr.theta[k]), float(beta_meas[k])]
            m.velocity = [float(tr.omega[k]), float(tr.beta_dot[k])]
            return m

        cut = 400
        for k in range(n):
            stamp = k * TS + (0.5 if k >= cut else 0.0)  # a 0.5 s gap at sample 400
            pj.publish(js(k, stamp))  # JointState before its input: order pairing waits for it
            pu.publish(Float64(data=float(u[k])))
            if k % 50 == 0:
                h.spin_for(0.01)
        assert h.spin_until(lambda: len(corr) >= n, 20.0), (len(pred), len(corr))
        ph = np.array([m.position for m in pred])
        # started from the measured sample, i.e. the model's pre-sample state (furuta_model.initial_state)
        P = PAPER_PARAMS
        ref = simulate(P, u[:cut], ts=TS, memory=50, x0=pre_sample_state(
            P.alpha, P.a, P.b, (tr.theta[0], tr.omega[0], beta_meas[0], tr.beta_dot[0]), u[0], TS))
        np.testing.assert_allclose(ph[:cut, 0], ref.theta, atol=1e-12)
        np.testing.assert_allclose(ph[:cut, 1], ref.beta, atol=1e-12)
        bc = np.array([m.position[0] for m in corr])
        np.testing.assert_allclose(bc[:cut], correct_offline(beta_meas[:cut], ref.beta, ts=TS, mode="causal"),
                                   atol=1e-10)
        # after the gap the predictor restarts from the measured state
        ref2 = simulate(P, u[cut:], ts=TS, memory=50, x0=pre_sample_state(
            P.alpha, P.a, P.b, (tr.theta[cut], tr.omega[cut], beta_meas[cut], tr.beta_dot[cut]), u[cut], TS))
        np.testing.assert_allclose(ph[cut:, 1], ref2.beta, atol=1e-12)
        assert node.predictor.n_resets == 1
        s = node.latency_stats()
        assert s["n"] == n and node.n_dropped == 0  # latency from arrival includes the burst's queueing here

        # a live model change is validated and applied
        cli = c.create_client(SetParameters, "/furuta_identifier/set_parameters")
        assert cli.wait_for_service(timeout_sec=5.0)
        fut = cli.call_async(SetParameters.Request(parameters=[Parameter("a", value=3.0).to_parameter_msg()]))
        assert h.spin_until(fut.done, 5.0)
        assert not fut.result().results[0].successful and "a must be negative" in fut.result().results[0].reason


def test_raw_float64_inputs_decode_as_rclpy_does() -> None:
    """The inputs are taken raw (serialized): the value read from the CDR bytes is rclpy's, for either
    byte order; an encapsulation the fast path does not know goes through rclpy's deserialisation."""
    from rclpy.serialization import serialize_message

    rng = np.random.default_rng(5)
    for v in [0.0, -0.0, 1.5, -25.8, 1e300, -1e-300, math.inf, *rng.normal(0, 10, 20)]:
        data = serialize_message(Float64(data=float(v)))
        assert float64_value(data) == v and math.copysign(1, float64_value(data)) == math.copysign(1, v)
        assert float64_value(b"\x00\x00\x00\x00" + struct.pack(">d", v)) == v  # big-endian CDR
    assert math.isnan(float64_value(serialize_message(Float64(data=math.nan))))
    with pytest.raises(Exception):  # not a Float64 at all: rclpy's own error, not a silent number
        float64_value(b"\x00\x03\x00")
