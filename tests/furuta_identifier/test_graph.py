"""furuta-graph: argument plumbing, refusals, and the graph end to end with the predictor and the
identifier node in their own processes."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rosbags.highlevel import AnyReader  # noqa: E402

from furuta_identifier import graph  # noqa: E402
from furuta_model import PAPER_PARAMS, correct_offline, simulate  # noqa: E402
from furuta_model.io.bags import read_experiment  # noqa: E402
from furuta_sim_node.testing import free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros


def test_ros_args_and_params_file(tmp_path) -> None:
    assert graph.ros_args({"mode": "lockstep", "a": -15.0, "lockstep": True, "topics": ["/x", "/y"]}) == [
        "--ros-args", "-p", "mode:=lockstep", "-p", "a:=-15.0", "-p", "lockstep:=true", "-p", 'topics:=["/x","/y"]']
    f = tmp_path / "p.yaml"
    f.write_text("/**:\n  ros__parameters:\n" + "".join(f"    {k}: {v}\n" for k, v in PAPER_PARAMS.as_dict().items()))
    assert graph.load_params_file(f) == PAPER_PARAMS.as_dict()
    j = tmp_path / "r.json"
    j.write_text(json.dumps({"params": PAPER_PARAMS.as_dict(), "other": 1}))
    assert graph.load_params_file(j) == PAPER_PARAMS.as_dict()
    with pytest.raises(graph.GraphError, match="does not exist"):
        graph.load_params_file(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("alpha: 1\n")
    with pytest.raises(graph.GraphError, match="must give"):
        graph.load_params_file(bad)


def test_params_option_forms() -> None:
    want = {"alpha": 0.9, "a": -14.0, "b": 35.0, "gl": 26.0, "d": 0.9, "k": 5.0}
    assert graph.parse_params("0.9,-14,35,26,0.9,5") == want
    assert graph.parse_params("alpha=0.9,a=-14,b=35,gl=26,d=0.9,k=5") == want
    for bad, msg in [("1,2,3", "6 comma-separated"), ("0.9,14,35,26,0.9,5", "a must be negative"),
                     ("alpha=1", "exactly")]:
        with pytest.raises(graph.GraphError, match=msg):
            graph.parse_params(bad)


def test_refuses_to_overwrite(tmp_path) -> None:
    (tmp_path / "b").mkdir()
    with pytest.raises(graph.GraphError, match="already exists"):
        graph.run_experiment(tmp_path / "b", excite={"duration": 1.0})
    (tmp_path / "p" / "exp3").mkdir(parents=True)
    assert graph.main(["paper", "--out", str(tmp_path / "p")]) == 1


def test_graph_with_predictor_then_identifier_node_on_the_bag(tmp_path) -> None:
    bag = tmp_path / "exp"
    dom = free_domain_id(41)
    graph.run_experiment(bag, excite={"kind": "multisine", "amplitude": 0.5, "duration": 3.0, "seed": 2},
                         mode="lockstep", predictor={}, domain_id=dom)
    e = read_experiment(bag)
    # the predictor ran beside the measurements: it equals the offline prediction from the first state
    pred: dict[int, tuple[float, float]] = {}
    corr: dict[int, float] = {}
    with AnyReader([bag]) as r:
        for conn, _, raw in r.messages():
            if conn.topic.startswith("/furuta/prediction"):
                m = r.deserialize(raw, conn.msgtype)
                k = round((m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec) / 0.002)
                if conn.topic == "/furuta/prediction":
                    pred[k] = (m.position[0], m.position[1])
                else:
                    corr[k] = m.position[0]
    # every sample has both predictions: the predictor holds its output until the recorder is matched,
    # and the driver stays alive until the recorder is done, so the order-paired predictor gets every
    # voltage. A 0.9 bound here tolerated a real loss (1202 of 1500 once): when the driver exited 0.3 s
    # after its last voltage, a reader lagging under load lost the voltages it had not taken yet
    # (measured at the recorder: the last 187 of 1500), and the predictor has no input for those samples.
    assert len(pred) == e.n and len(corr) == e.n, f"predictions for {len(pred)} and {len(corr)} of {e.n} samples"
    # started from the first measured sample, i.e. the model's pre-sample state (furuta_model.initial_state)
    from furuta_model.initial_state import pre_sample_state

    P = PAPER_PARAMS
    ref = simulate(P, e.u, ts=0.002, memory=50, x0=pre_sample_state(
        P.alpha, P.a, P.b, (e.theta[0], e.omega[0], e.beta[0], e.beta_dot[0]), e.u[0], 0.002))
    ks = np.array(sorted(pred))
    ph = np.array([pred[k] for k in ks])
    np.testing.assert_allclose(ph[:, 0], ref.theta[ks], atol=1e-9)
    np.testing.assert_allclose(ph[:, 1], ref.beta[ks], atol=1e-9)
    bc = np.array([corr[k] for k in range(e.n)])
    np.testing.assert_allclose(bc, correct_offline(e.beta, ref.beta, ts=0.002, mode="causal"), atol=1e-9)

    # the identifier node, in its own process, identifies that bag and publishes the parameters
    out = tmp_path / "ident"
    env = dict(os.environ, ROS_DOMAIN_ID=str(dom))
    node = subprocess.Popen([sys.executable, "-m", "furuta_identifier.identifier_node", "--ros-args",
                             "-p", f'train_bags:=["{bag}"]', "-p", "population:=8", "-p", "iterations:=5",
                             "-p", f"out_dir:={out}", "-p", "predict:=false"], env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        client = subprocess.run([sys.executable, "-c", _CLIENT], env=env, capture_output=True, text=True,
                                timeout=180)
        assert client.returncode == 0, client.stdout + client.stderr
        got = json.loads(client.stdout.strip().splitlines()[-1])
        assert got["label"] == "alpha,a,b,gl,d,k" and len(got["data"]) == 6
        assert (out / "result.json").is_file()
    finally:
        node.send_signal(2)
        try:
            node.wait(timeout=20)
        except subprocess.TimeoutExpired:
            node.kill()
    assert node.returncode == 0


_CLIENT = r'''
import json, sys, time
import rclpy
from rclpy.node import Node
from std_srvs.srv import Trigger
from std_msgs.msg import Float64MultiArray
from furuta_identifier.identifier_node import LATCHED
rclpy.init()
n = Node("client")
cli = n.create_client(Trigger, "/furuta_identifier/identify")
if not cli.wait_for_service(timeout_sec=30.0):
    sys.exit("no ~/identify service")
fut = cli.call_async(Trigger.Request())
rclpy.spin_until_future_complete(n, fut, timeout_sec=10.0)
r = fut.result()
if not r.success:
    sys.exit("identify refused: " + r.message)
got = []
n.create_subscription(Float64MultiArray, "/furuta/identified_params", got.append, LATCHED)
end = time.monotonic() + 150
while not got and time.monotonic() < end:
    rclpy.spin_once(n, timeout_sec=0.1)
if not got:
    sys.exit("no /furuta/identified_params")
print(json.dumps({"label": got[0].layout.dim[0].label, "data": list(got[0].data)}))
'''


@pytest.mark.slow
def test_paper_command_writes_the_generator_experiments(tmp_path) -> None:
    from furuta_model.generate import generate_paper_experiments

    out = tmp_path / "paper"
    assert graph.main(["paper", "--out", str(out), "--duration", "1.0", "--seed", "4",
                       "--domain-id", str(free_domain_id(60))]) == 0
    man = json.loads((out / "graph_manifest.json").read_text())
    assert len(man["train"]) == 5 and len(man["test"]) == 3
    # one graph per job, started once: exp1-4 and exp5-8 (the default --jobs 2)
    assert sorted(p.name for p in out.glob("*.logs")) == ["exp1-exp4.logs", "exp5-exp8.logs"]
    ref = generate_paper_experiments(duration=1.0, memory=50, encoder_counts=2048, seed=4)
    for r in ref:
        e = read_experiment(out / r.name)
        assert e.n == r.n == 500
        # bit for bit, velocities too (the simulator computes blocks with the compiled simulate)
        for f in ("u", "theta", "beta", "omega", "beta_dot"):
            np.testing.assert_array_equal(getattr(e, f), getattr(r, f), err_msg=f"{r.name} {f}")
        # stamps from simulation time 0 in every bag (the simulator is reset between; the reader
        # refuses gaps and repeated stamps)
        assert e.source["t0_ns"] == 0
