"""Adversarial cases for bags (issue 15): killed writers, repair, marks, metadata; no ROS needed."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import yaml

from furuta_model.errors import DataError
from furuta_model.experiment import Experiment
from furuta_model.io import bag_repair
from furuta_model.io.bags import (INTERRUPTED_KEY, RECORDING_MARK, BagWriter, read_experiment,
                                  write_experiment_bag)

TS = 0.002

#: A writer that writes n samples, flushing every `every`, then dies by SIGKILL (as a killed recorder).
KILLED_WRITER = textwrap.dedent("""
    import os, signal, sys
    from furuta_model.io.bags import BagWriter, JOINT_STATE, FLOAT64, joint_state_cdr, float64_cdr
    out, storage, n, every = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
    w = BagWriter(out, storage, custom_data={"furuta.run": "killed"}).open()
    for k in range(n):
        t = k * 2_000_000
        w.write("/furuta/applied_voltage", FLOAT64, t, float64_cdr(0.01 * k))
        w.write("/joint_states", JOINT_STATE, t, joint_state_cdr(
            t, ["arm_joint", "pendulum_joint"], [1e-3 * k, 0.0], [0.5, 0.0]))
        if (k + 1) % every == 0:
            w.flush()
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _killed_bag(tmp_path, storage, n=1000, every=300):
    out = tmp_path / f"killed_{storage}"
    r = subprocess.run([sys.executable, "-c", KILLED_WRITER, str(out), storage, str(n), str(every)],
                       capture_output=True, timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    return out


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_killed_writer_leaves_a_bag_that_repair_makes_valid_and_marks_interrupted(tmp_path, storage) -> None:
    bag = _killed_bag(tmp_path, storage)
    assert not (bag / "metadata.yaml").exists() and (bag / RECORDING_MARK).exists()
    with pytest.raises(DataError, match="furuta-bag repair"):
        read_experiment(bag)
    assert bag_repair.main(["verify", str(bag)]) == 1
    assert bag_repair.main(["repair", str(bag)]) == 0
    # every flushed sample is back (3 flushes of 300), stamps contiguous from k = 0, marked, not complete
    e = read_experiment(bag)
    assert e.n == 900 and e.source["t0_ns"] == 0 and e.ts == pytest.approx(TS)
    np.testing.assert_allclose(e.theta, 1e-3 * np.arange(900))
    np.testing.assert_allclose(e.u, 0.01 * np.arange(900))
    assert e.source["interrupted"] and e.source["custom_data"]["furuta.run"] == "killed"
    assert INTERRUPTED_KEY in e.source["custom_data"]
    assert bag_repair.main(["verify", str(bag)]) == 3  # readable, but not a complete run
    assert bag_repair.verify(bag)["state"] == "interrupted"
    assert not (bag / RECORDING_MARK).exists()
    # a second repair leaves it alone
    assert bag_repair.repair(bag)["recovered"] is None


def test_closed_bag_carries_no_recording_mark_and_verifies_complete(tmp_path) -> None:
    e = Experiment("x", TS, np.zeros(20), np.zeros(20), np.zeros(20))
    bag = write_experiment_bag(tmp_path / "b", e)
    assert not (bag / RECORDING_MARK).exists()
    assert bag_repair.main(["verify", str(bag)]) == 0
    assert read_experiment(bag).source["interrupted"] is None


def test_bag_metadata_has_offered_qos_type_hash_and_jazzy_distro(tmp_path) -> None:
    e = Experiment("x", TS, np.zeros(20), np.zeros(20), np.zeros(20))
    bag = write_experiment_bag(tmp_path / "b", e)
    info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert info["ros_distro"] == "jazzy"
    for t in info["topics_with_message_count"]:
        q = t["topic_metadata"]["offered_qos_profiles"]
        assert q and q[0]["history"] == "keep_all" and q[0]["reliability"] == "reliable", t
        assert t["topic_metadata"]["type_description_hash"].startswith("RIHS01_")
    # the MCAP channels carry the type hash beside the QoS, as Jazzy's rosbag2_storage_mcap writes them
    scan = bag_repair._scan_mcap(bag / "b.mcap")
    assert scan.channels and all(c["metadata"].get("topic_type_hash", "").startswith("RIHS01_")
                                 for c in scan.channels.values())


def test_unclosed_bag_with_nothing_flushed_is_not_taken_for_a_bag(tmp_path) -> None:
    bag = _killed_bag(tmp_path, "mcap", n=100, every=1000)  # died before the first flush
    assert bag_repair.bag_info(bag)["state"] == "unclosed"
    with pytest.raises(DataError, match="nothing to recover"):
        bag_repair.repair(bag)
    assert not (bag / "metadata.yaml").exists()


def test_repair_refuses_a_closed_but_corrupt_bag(tmp_path) -> None:
    e = Experiment("x", TS, np.zeros(200), np.zeros(200), np.zeros(200))
    bag = write_experiment_bag(tmp_path / "b", e)
    f = bag / "b.mcap"
    f.write_bytes(f.read_bytes()[:-300])  # chopped footer, metadata.yaml present
    assert bag_repair.main(["verify", str(bag)]) == 1
    assert bag_repair.main(["repair", str(bag)]) == 1
    assert f.exists()  # left as it was


def test_furuta_bag_has_help_and_version() -> None:
    with pytest.raises(SystemExit) as ex:
        bag_repair.main(["--version"])
    assert ex.value.code == 0


@pytest.mark.parametrize("field,value,what", [("theta", 1e300, "beyond any encoder"),
                                              ("u", 1e300, "beyond the data's limit"),
                                              ("beta", 4.0, "more than half a turn"),
                                              ("omega", 1e4, "rad/s is beyond")])
def test_bag_reader_refuses_non_physical_values_naming_the_message(tmp_path, field, value, what) -> None:
    n = 100
    arrays = {k: np.zeros(n) for k in ("u", "theta", "beta", "omega", "beta_dot")}
    arrays[field][40:] = value
    e = Experiment("x", TS, arrays["u"], arrays["theta"], arrays["beta"], arrays["omega"], arrays["beta_dot"])
    bag = write_experiment_bag(tmp_path / "b", e)
    with pytest.raises(DataError, match=f"message 40: .*{what}"):
        read_experiment(bag)


def test_a_bag_marked_interrupted_stays_readable_and_is_reported(tmp_path) -> None:
    from furuta_model.io.bags import mark_interrupted

    e = Experiment("x", TS, np.zeros(50), np.zeros(50), np.zeros(50))
    bag = write_experiment_bag(tmp_path / "b", e, custom_data={"k": "v"})
    mark_interrupted(bag, "cut at 0.1 s by Ctrl-C")
    r = read_experiment(bag)
    assert r.n == 50 and r.source["interrupted"] == "cut at 0.1 s by Ctrl-C" and r.source["custom_data"]["k"] == "v"
    assert bag_repair.main(["verify", str(bag)]) == 3
