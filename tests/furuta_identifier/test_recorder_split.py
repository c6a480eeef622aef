"""The recorder's new bag per experiment (SplitSink): one graph, several bags, split by count per topic."""
from __future__ import annotations

import pytest

pytest.importorskip("rclpy")
from rosbags.highlevel import AnyReader  # noqa: E402

from furuta_identifier.recorder import RecorderError, SplitSink  # noqa: E402
from furuta_model.io.bags import float64_cdr  # noqa: E402

pytestmark = pytest.mark.ros

A, B = "/furuta/applied_voltage", "/furuta/voltage"


def _values(path, topic):
    with AnyReader([path]) as r:
        return [r.deserialize(raw, c.msgtype).data for c, _, raw in r.messages() if c.topic == topic]


def test_split_by_count_per_topic_in_any_interleaving(tmp_path) -> None:
    outs = [tmp_path / f"exp{i}" for i in (1, 2, 3)]
    closed = []
    sink = SplitSink(outs, [3, 2, 4], "mcap", on_close=lambda b: closed.append(b.path.name))
    sink.add_topic(A, "std_msgs/msg/Float64")
    sink.add_topic(B, "std_msgs/msg/Float64")
    # topic A runs ahead of topic B by a whole bag: each still splits at its own count
    for i in range(9):
        sink.write(A, i, float64_cdr(float(i)))
    assert closed == [] and not sink.complete, "no bag is complete before B has filled it"
    for i in range(4):
        sink.write(B, i, float64_cdr(100.0 + i))
    assert closed == ["exp1"], "exp1 closes once both topics hold its 3 messages, exp2 waits for B"
    for i in range(4, 9):
        sink.write(B, i, float64_cdr(100.0 + i))
    assert closed == ["exp1", "exp2", "exp3"] and sink.complete
    assert [_values(o, A) for o in outs] == [[0.0, 1.0, 2.0], [3.0, 4.0], [5.0, 6.0, 7.0, 8.0]]
    assert [_values(o, B) for o in outs] == [[100.0, 101.0, 102.0], [103.0, 104.0], [105.0, 106.0, 107.0, 108.0]]
    assert sink.counts == {A: 9, B: 9}
    sink.close()  # idempotent: nothing closed twice
    assert closed == ["exp1", "exp2", "exp3"]


def test_split_close_early_keeps_what_arrived_and_refuses_bad_arguments(tmp_path) -> None:
    outs = [tmp_path / "a", tmp_path / "b"]
    sink = SplitSink(outs, [2, 2])
    sink.add_topic(A, "std_msgs/msg/Float64")
    sink.write(A, 0, float64_cdr(1.0))
    sink.close()  # a stop signal mid-experiment: every bag closed, what arrived kept
    assert _values(outs[0], A) == [1.0] and _values(outs[1], A) == []
    with pytest.raises(RecorderError, match="already exist"):
        SplitSink([tmp_path / "c", outs[0]], [1, 1])
    assert not (tmp_path / "c").exists(), "a clash is found before any bag is made"
    with pytest.raises(RecorderError, match="one length"):
        SplitSink([tmp_path / "d"], [1, 2])


def test_simulation_log_time_restarts_with_each_bag(tmp_path) -> None:
    """log_time stamp with a bag per experiment: a message without a stamp is logged 1 ns after the
    latest JointState of its own bag (the simulator is reset between bags, stamps start again at 0);
    it was logged after the previous bag's last sample, so bags 2..8 had every applied voltage at 30 s."""
    from rclpy.parameter import Parameter

    from furuta_identifier.recorder import RecorderNode
    from furuta_model.io.bags import joint_state_cdr
    from furuta_sim_node.testing import RosHarness, free_domain_id

    with RosHarness(free_domain_id(57)) as h:
        rec = h.add(RecorderNode(context=h.context, parameter_overrides=[
            Parameter("outputs", value=[str(tmp_path / "a"), str(tmp_path / "b")]),
            Parameter("samples_per_bag", value=[2, 2]), Parameter("log_time", value="stamp"),
            Parameter("topics", value=["/joint_states", A])]))
        js = [joint_state_cdr(k * 2_000_000, ["arm_joint", "pendulum_joint"], [0.0, 0.0]) for k in (0, 1)]
        assert rec._log_ns(js[0], True, 0) == 0 and rec._log_ns(js[1], True, 0) == 2_000_000
        assert rec._log_ns(float64_cdr(1.0), False, 0) == 2_000_001
        assert rec._log_ns(float64_cdr(1.0), False, 1) == 0, "bag 2 starts before its first sample"
        assert rec._log_ns(js[0], True, 1) == 0 and rec._log_ns(float64_cdr(1.0), False, 1) == 1
        rec.sink.close()
