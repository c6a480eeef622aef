"""The experiment driver: lockstep equals the offline signal and closed loop, windowing, bad parameters,
a missing simulator."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("rclpy")
from rclpy.parameter import Parameter  # noqa: E402

from furuta_model import PAPER_PARAMS, Stepper  # noqa: E402
from furuta_model.excitation import EnergyPump, make_excitation  # noqa: E402
from furuta_sim_node.excite_node import ExciteNode  # noqa: E402
from furuta_sim_node.sim_node import SimNode  # noqa: E402
from furuta_sim_node.testing import RosHarness, free_domain_id  # noqa: E402

pytestmark = pytest.mark.ros


def _run(h, **kw):
    sim = h.add(SimNode(context=h.context, parameter_overrides=[Parameter("mode", value="lockstep")]))
    ex = h.add(ExciteNode(context=h.context, parameter_overrides=[Parameter("lockstep", value=True)] +
                          [Parameter(k, value=v) for k, v in kw.items()]))
    assert h.spin_until(lambda: ex.done, 60.0)
    assert ex.error is None, ex.error
    return sim, ex


@pytest.mark.parametrize("kind, opts", [("prbs", {"hold": 0.05}), ("chirp", {"f0": 0.2, "f1": 3.0}),
                                        ("step", {"t_step": 0.2})])
def test_lockstep_open_loop_sends_the_offline_signal(kind, opts) -> None:
    with RosHarness(free_domain_id(51)) as h:
        sim, ex = _run(h, kind=kind, amplitude=0.3, duration=1.0, seed=7, window=8,
                       **{k: float(v) for k, v in opts.items()})
        want = make_excitation(kind, 500, 0.002, 0.3, rng=7, **opts)
        np.testing.assert_array_equal(ex.applied, want)
        assert sim.engine.k == 500


def test_lockstep_swingup_is_the_offline_closed_loop() -> None:
    with RosHarness(free_domain_id(52)) as h:
        sim, ex = _run(h, kind="swingup", amplitude=2.0, duration=3.0, target_angle=1.5, window=20)
        want = EnergyPump(2.0, target_angle=1.5).run(Stepper(PAPER_PARAMS), 1500)
        np.testing.assert_array_equal(ex.applied, want)


def test_sequence_kind_replays_a_file(tmp_path) -> None:
    u = np.linspace(-0.5, 0.5, 321)
    np.save(tmp_path / "u.npy", u)
    with RosHarness(free_domain_id(53)) as h:
        sim, ex = _run(h, kind="sequence", signal_file=str(tmp_path / "u.npy"), window=50)
        np.testing.assert_array_equal(ex.applied, u)
        assert sim.engine.k == 321


@pytest.mark.parametrize("args, msg", [(["-p", "kind:=noise"], "kind must be one of"),
                                       (["-p", "kind:=sequence"], "signal_file"),
                                       (["-p", "kind:=sequence", "-p", "signal_file:=/nonexistent.npy"], "does not exist"),
                                       (["-p", "duration:=-1.0"], "duration"),
                                       (["-p", "window:=0"], "window")])
def test_bad_parameters_exit_2(args, msg) -> None:
    p = subprocess.run([sys.executable, "-m", "furuta_sim_node.excite_node", "--ros-args", *args],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and msg in p.stderr, p.stderr


def test_no_simulator_is_a_clear_failure() -> None:
    import os
    env = dict(os.environ, ROS_DOMAIN_ID=str(free_domain_id(54)))
    p = subprocess.run([sys.executable, "-m", "furuta_sim_node.excite_node", "--ros-args", "-p", "lockstep:=true",
                        "-p", "wait_timeout:=5.0"], capture_output=True, text=True, timeout=60, env=env)
    assert p.returncode == 1 and "no simulator" in p.stderr and "wait_timeout" in p.stderr


@pytest.mark.parametrize("block, window", [(64, 200), (1, 1)])
def test_several_sequences_in_turn_reset_the_simulator_between_them(tmp_path, block, window) -> None:
    """signal_files: each experiment is sent whole (blocks paced on /clock, or strictly k+1 after
    JointState k), the simulator is reset in between, and every sample is stepped once."""
    from furuta_model import simulate

    rng = np.random.default_rng(5)
    us = [0.5 * rng.standard_normal(n) for n in (300, 173)]
    files = []
    for i, u in enumerate(us):
        files.append(str(tmp_path / f"u{i}.npy"))
        np.save(files[-1], u)
    with RosHarness(free_domain_id(55 + (block > 1))) as h:
        sim = h.add(SimNode(context=h.context, parameter_overrides=[Parameter("mode", value="lockstep")]))
        states: list = []
        probe = h.node("probe")
        from sensor_msgs.msg import JointState

        from furuta_sim_node import qos
        probe.create_subscription(JointState, qos.JOINT_STATES, states.append, qos.STREAM)
        ex = h.add(ExciteNode(context=h.context, parameter_overrides=[
            Parameter("lockstep", value=True), Parameter("kind", value="sequence"),
            Parameter("signal_files", value=files), Parameter("block", value=block),
            Parameter("window", value=window)]))
        assert h.spin_until(lambda: ex.done, 60.0)
        assert ex.error is None, ex.error
        assert h.spin_until(lambda: len(states) == 473, 10.0), len(states)
    np.testing.assert_array_equal(ex.applied, np.r_[us[0], us[1]])
    assert sim.engine.k == 173, "the second experiment starts at sample 0"
    stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states]
    assert stamps[:300] == [k * 2_000_000 for k in range(300)] and stamps[300] == 0
    for u, part in ((us[0], states[:300]), (us[1], states[300:])):
        ref = simulate(PAPER_PARAMS, u, ts=0.002, memory=50)
        w = np.array([m.velocity[0] for m in part])
        if block > 1:  # blocks: the compiled simulation exactly
            np.testing.assert_array_equal(w, ref.omega)
        else:  # one at a time: the Stepper, to rounding
            np.testing.assert_allclose(w, ref.omega, rtol=0, atol=1e-12)
