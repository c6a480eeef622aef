"""Bag reading and writing: round trips in tmp_path for both storages, pairing rules, every bad-data case."""
from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model.errors import DataError, InvalidInputError
from furuta_model.experiment import Experiment
from furuta_model.io import bags
from furuta_model.io.bags import (FLOAT64, JOINT_STATE, BagWriter, bag_writer, float64_cdr, joint_state_cdr,
                                  read_experiment, read_experiments, write_experiment_bag)

TS = 0.002
NAMES = ("arm_joint", "pendulum_joint")


def make_exp(n: int = 400, *, vel: bool = True, extras: dict | None = None, seed: int = 0) -> Experiment:
    g = np.random.default_rng(seed)
    u = g.normal(0, 0.3, n)
    th = np.cumsum(g.normal(0, 1e-3, n))
    be = np.sin(np.arange(n) * 0.01) * 0.3
    om = g.normal(0, 1, n) if vel else None
    bd = g.normal(0, 1, n) if vel else None
    return Experiment("e", TS, u, th, be, om, bd, x0=Experiment.initial_state(th, be, TS, om, bd),
                      extras=extras or {})


def write_custom(path: Path, stamps_ns, *, storage="mcap", theta=None, beta=None, vel=True,
                 names=NAMES, joint_type=JOINT_STATE, log_ns=None, topics=None) -> Path:
    """Write JointStates with given stamps (and log times) plus arbitrary Float64 topics.

    topics: dict topic -> (log_times_ns, values).
    """
    stamps_ns = np.asarray(stamps_ns, dtype=np.int64)
    n = stamps_ns.size
    theta = np.zeros(n) if theta is None else np.asarray(theta, float)
    beta = np.zeros(n) if beta is None else np.asarray(beta, float)
    log_ns = stamps_ns if log_ns is None else np.asarray(log_ns, dtype=np.int64)
    with bag_writer(path, storage) as w:
        for i in range(n):
            if joint_type == JOINT_STATE:
                pos = [theta[i], beta[i]][: len(names)]
                v = [0.0] * len(pos) if vel else []
                w.write("/joint_states", JOINT_STATE, int(log_ns[i]),
                        joint_state_cdr(int(stamps_ns[i]), names, pos, v))
            else:
                w.write("/joint_states", FLOAT64, int(log_ns[i]), float64_cdr(theta[i]))
        for topic, (lt, vals) in (topics or {}).items():
            for t, x in zip(lt, vals):
                w.write(topic, FLOAT64, int(t), float64_cdr(x))
    return path


def uniform(n: int, period: int = 2_000_000, t0: int = 5_000_000_000) -> np.ndarray:
    return t0 + np.arange(n, dtype=np.int64) * period


# ------------------------------------------------------------------------------------------------ round trips

@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_round_trip_exact(tmp_path, storage):
    e = make_exp(extras={"target_theta": np.linspace(-1, 1, 400), "ff": np.cos(np.arange(400.0))})
    p = write_experiment_bag(tmp_path / "b", e, storage=storage, stamp0_ns=123_000_000_000,
                             custom_data={"k": "v"})
    r = read_experiment(p)
    assert r.name == "b" and r.ts == TS and r.n == e.n
    for nm in ("u", "theta", "beta", "omega", "beta_dot"):
        np.testing.assert_array_equal(getattr(r, nm), getattr(e, nm))
    assert set(r.extras) == {"target_theta", "ff"}
    for k in r.extras:
        np.testing.assert_array_equal(r.extras[k], e.extras[k])
    assert r.x0 == e.x0
    s = r.source
    assert s["storage"] == storage and s["rosbag2_version"] == 9
    assert s["input_topic"] == "/furuta/applied_voltage" and s["input_pairing"] == "order"
    assert s["t0_ns"] == 123_000_000_000 and s["t1_ns"] == 123_000_000_000 + 399 * 2_000_000
    assert s["message_counts"]["/joint_states"] == 400 and s["message_counts"]["/furuta/voltage"] == 400
    assert len(s["sha256"]) == 16 and s["resampled"] is False
    assert s["custom_data"] == {"k": "v"}
    assert s["extras"]["ff"]["pairing"] == "order"


def test_round_trip_without_velocity_fits_the_first_rates(tmp_path):
    """No velocity fields: x0's rates are the slope at t = 0 of a quadratic over the first angles
    (a one-sample difference of a 2048-count encoder is uncertain by 1.5 rad/s)."""
    from furuta_model.initial_state import first_rates

    e = make_exp(vel=False)
    r = read_experiment(write_experiment_bag(tmp_path / "b", e))
    assert r.omega is None and r.beta_dot is None and r.source["velocity"] == "none"
    w, bd = first_rates(e.theta, e.beta, TS)
    assert r.x0[1] == pytest.approx(w) and r.x0[3] == pytest.approx(bd)
    assert r.x0 == Experiment.initial_state(e.theta, e.beta, TS)


def test_write_never_overwrites(tmp_path):
    e = make_exp(50)
    p = write_experiment_bag(tmp_path / "b", e)
    before = sorted(x.name for x in p.iterdir())
    with pytest.raises(DataError, match="already exists"):
        write_experiment_bag(p, e)
    assert sorted(x.name for x in p.iterdir()) == before
    (tmp_path / "f").write_text("x")
    with pytest.raises(DataError, match="already exists"):
        write_experiment_bag(tmp_path / "f", e)


def test_write_options_and_read_many(tmp_path):
    e = make_exp(60)
    p1 = write_experiment_bag(tmp_path / "a", e, storage="sqlite3", applied_topic=None)
    p2 = write_experiment_bag(tmp_path / "b", e, voltage_topic=None)
    r1, r2 = read_experiments([p1, p2])
    assert r1.source["input_pairing"] == "log_time" and r2.source["input_pairing"] == "order"
    np.testing.assert_array_equal(r1.u, e.u)
    np.testing.assert_array_equal(r2.u, e.u)
    with pytest.raises(InvalidInputError):
        read_experiments([])
    with pytest.raises(InvalidInputError):
        write_experiment_bag(tmp_path / "c", e, storage="rosbag1")
    with pytest.raises(InvalidInputError):
        write_experiment_bag(tmp_path / "d", e, voltage_topic=None, applied_topic=None)
    assert not (tmp_path / "c").exists() and not (tmp_path / "d").exists()


@settings(max_examples=40, deadline=None)
@given(stamp=st.integers(0, 2**31 * 10**9 - 1), th=st.floats(allow_nan=False, width=64), be=st.floats(allow_nan=False),
       vel=st.booleans(), names=st.sampled_from([NAMES, ("a", "bb"), ("arm", "pendulum_joint_long_name")]))
def test_fast_joint_state_encoder_matches_typestore(stamp, th, be, vel, names):
    enc = bags._JointStateTemplate(names)
    got = enc(stamp, th, be, 1.5 if vel else None, -2.5 if vel else None)
    want = joint_state_cdr(stamp, names, [th, be], [1.5, -2.5] if vel else [])
    assert got == want


def test_float64_encoder_matches_typestore():
    ts = bags.typestore()
    for x in (0.0, -1.25, 1e300):
        assert float64_cdr(x) == bytes(ts.serialize_cdr(ts.types[FLOAT64](data=x), FLOAT64))


def test_bag_writer_closes_on_exception_and_refuses_type_change(tmp_path):
    p = tmp_path / "rec"
    with pytest.raises(RuntimeError):
        with BagWriter(p) as w:
            for i in range(5):
                w.write("/joint_states", JOINT_STATE, i * 2_000_000, joint_state_cdr(i * 2_000_000, NAMES, [i, 0.0]))
                w.write("/furuta/applied_voltage", FLOAT64, i * 2_000_000, float64_cdr(0.1 * i))
            with pytest.raises(DataError, match="registered as"):
                w.write("/furuta/applied_voltage", JOINT_STATE, 0, b"")
            raise RuntimeError("recorder interrupted")
    r = read_experiment(p)  # complete and readable
    np.testing.assert_array_equal(r.theta, np.arange(5.0))
    np.testing.assert_allclose(r.u, 0.1 * np.arange(5))


# ------------------------------------------------------------------------------------------------ pairing

def test_voltage_aligned_on_log_time(tmp_path):
    n = 50
    js = uniform(n)
    # voltages logged between JointStates, at irregular times; some exactly at a JointState's log time
    vt = np.array([js[3] + 700_000, js[10], js[10] + 1, js[20] + 1_999_999, js[30] - 1, js[49]], dtype=np.int64)
    vv = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    p = write_custom(tmp_path / "b", js, topics={"/furuta/voltage": (vt, vv)})
    r = read_experiment(p)
    want = np.zeros(n)
    for k in range(n):
        before = np.flatnonzero(vt <= js[k])
        want[k] = vv[before[-1]] if before.size else 0.0
    np.testing.assert_array_equal(r.u, want)
    assert r.u[3] == 0.0 and r.u[4] == 1.0 and r.u[10] == 2.0 and r.u[11] == 3.0 and r.u[29] == 4.0
    assert r.source["input_pairing"] == "log_time" and r.source["samples_before_first_input"] == 4
    assert any("0 V" in s for s in r.source["notes"])


def test_log_time_not_stamp_is_the_alignment_clock(tmp_path):
    n = 20
    js = uniform(n)
    log = js + 10_000_000  # logged 10 ms after their stamps
    vt = np.array([js[0] + 5_000_000])  # after JointState 0's stamp, before its log time
    p = write_custom(tmp_path / "b", js, log_ns=log, topics={"/furuta/voltage": (vt, [2.0])})
    r = read_experiment(p)
    assert np.all(r.u == 2.0)


def test_applied_preferred_and_paired_by_order(tmp_path):
    n = 30
    js = uniform(n)
    # applied messages all logged late and at one instant: order, not time, pairs them
    at = np.full(n, js[-1] + 10**9)
    p = write_custom(tmp_path / "b", js, topics={"/furuta/applied_voltage": (at, np.arange(n) * 0.25),
                                                 "/furuta/voltage": (js, np.full(n, 9.0))})
    r = read_experiment(p)
    np.testing.assert_array_equal(r.u, np.arange(n) * 0.25)
    assert r.source["input_topic"] == "/furuta/applied_voltage"
    r2 = read_experiment(p, applied_topic=None)
    assert np.all(r2.u == 9.0) and r2.source["input_pairing"] == "log_time"


def test_applied_count_mismatch(tmp_path):
    js = uniform(30)
    p = write_custom(tmp_path / "b", js, topics={"/furuta/applied_voltage": (js[:29], np.zeros(29))})
    with pytest.raises(DataError, match=r"/furuta/applied_voltage.*29 messages.*30"):
        read_experiment(p)


def test_extras_discovery_and_zoh(tmp_path):
    n = 40
    js = uniform(n)
    with bag_writer(tmp_path / "b") as w:
        for i in range(n):
            w.write("/joint_states", JOINT_STATE, int(js[i]), joint_state_cdr(int(js[i]), NAMES, [0.0, 0.0]))
            w.write("/furuta/applied_voltage", FLOAT64, int(js[i]), float64_cdr(0.0))
            w.write("/furuta/target_theta", FLOAT64, int(js[i]), float64_cdr(i))
            w.write("/furuta/prediction_beta", FLOAT64, int(js[i]), float64_cdr(1.0))
            w.write("/other/ignored", FLOAT64, int(js[i]), float64_cdr(1.0))
            if i == 0:
                w.write("/furuta/prediction", JOINT_STATE, int(js[i]), joint_state_cdr(int(js[i]), NAMES, [0, 0]))
                w.write("/furuta/status", "std_msgs/msg/String", int(js[i]),
                        bags.typestore().serialize_cdr(bags.typestore().types["std_msgs/msg/String"](data="x"),
                                                       "std_msgs/msg/String"))
            if i % 10 == 5:
                w.write("/furuta/feedforward", FLOAT64, int(js[i]) + 1, float64_cdr(i))
    r = read_experiment(tmp_path / "b")
    assert set(r.extras) == {"target_theta", "feedforward"}
    np.testing.assert_array_equal(r.extras["target_theta"], np.arange(n))
    ff = r.extras["feedforward"]
    assert np.all(ff[:6] == 0) and ff[6] == 5 and ff[15] == 5 and ff[16] == 15 and ff[-1] == 35
    assert r.source["extras"]["feedforward"]["pairing"] == "log_time"
    assert r.source["ignored_topics"] == ["/furuta/status"]
    r2 = read_experiment(tmp_path / "b", extra_topics={"tt": "/furuta/target_theta"})
    assert set(r2.extras) == {"tt"}
    assert read_experiment(tmp_path / "b", extra_topics=()).extras == {}
    with pytest.raises(DataError, match="/furuta/nothing"):
        read_experiment(tmp_path / "b", extra_topics=["/furuta/nothing"])
    with pytest.raises(DataError, match=r"/furuta/status.*std_msgs/msg/String"):
        read_experiment(tmp_path / "b", extra_topics=["/furuta/status"])


# ------------------------------------------------------------------------------------------------ bad data

def _assert_names(exc: pytest.ExceptionInfo, bag: Path, topic: str | None, t: float | None = None) -> None:
    msg = str(exc.value)
    assert str(bag) in msg, msg
    if topic:
        assert topic in msg, msg
    if t is not None:
        assert f"t={t:.6f} s" in msg, msg


def test_missing_path_and_not_a_bag(tmp_path):
    with pytest.raises(DataError, match="does not exist") as ei:
        read_experiment(tmp_path / "nope")
    _assert_names(ei, tmp_path / "nope", None)
    (tmp_path / "file").write_text("x")
    with pytest.raises(DataError, match="not a rosbag2"):
        read_experiment(tmp_path / "file")


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_metadata_missing(tmp_path, storage):
    p = write_experiment_bag(tmp_path / "b", make_exp(50), storage=storage)
    (p / "metadata.yaml").unlink()
    with pytest.raises(DataError, match="metadata.yaml is missing") as ei:
        read_experiment(p)
    _assert_names(ei, p, None)


def test_metadata_corrupt_and_data_file_missing(tmp_path):
    p = write_experiment_bag(tmp_path / "b", make_exp(50))
    q = tmp_path / "c"
    shutil.copytree(p, q)
    (p / "metadata.yaml").write_text("rosbag2_bagfile_information: [1, 2\n")
    with pytest.raises(DataError, match="metadata.yaml is corrupt"):
        read_experiment(p)
    for f in q.glob("*.mcap"):
        f.unlink()
    with pytest.raises(DataError, match="missing"):
        read_experiment(q)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("frac", [0.3, 0.95])
def test_truncated_storage(tmp_path, storage, frac):
    p = write_experiment_bag(tmp_path / "b", make_exp(2000), storage=storage)
    (f,) = [x for x in p.iterdir() if x.suffix in (".mcap", ".db3")]
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(DataError, match="corrupt or truncated") as ei:
        read_experiment(p)
    _assert_names(ei, p, None)


def test_garbage_in_storage(tmp_path):
    p = write_experiment_bag(tmp_path / "b", make_exp(2000))
    (f,) = list(p.glob("*.mcap"))
    data = bytearray(f.read_bytes())
    data[len(data) // 2: len(data) // 2 + 3000] = b"\xff" * 3000
    f.write_bytes(bytes(data))
    with pytest.raises(DataError, match="corrupt"):
        read_experiment(p)


def test_message_count_mismatch_is_truncation(tmp_path):
    p = write_experiment_bag(tmp_path / "b", make_exp(50))
    meta = (p / "metadata.yaml").read_text()
    (p / "metadata.yaml").write_text(meta.replace("message_count: 50", "message_count: 60"))
    with pytest.raises(DataError, match=r"/joint_states.*lists 60 messages.*holds 50"):
        read_experiment(p)


def test_missing_topics(tmp_path):
    js = uniform(10)
    p = write_custom(tmp_path / "b", js)  # no input topic at all
    with pytest.raises(DataError, match=r"no input topic.*/furuta/voltage") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/furuta/voltage")
    with bag_writer(tmp_path / "c") as w:
        w.write("/furuta/voltage", FLOAT64, 0, float64_cdr(1.0))
    with pytest.raises(DataError, match="joint-state topic is missing") as ei:
        read_experiment(tmp_path / "c")
    _assert_names(ei, tmp_path / "c", "/joint_states")


def test_wrong_message_type(tmp_path):
    js = uniform(10)
    p = write_custom(tmp_path / "b", js, joint_type=FLOAT64, topics={"/furuta/voltage": (js, np.zeros(10))})
    with pytest.raises(DataError, match=r"/joint_states.*std_msgs/msg/Float64.*expected sensor_msgs/msg/JointState"):
        read_experiment(p)
    with bag_writer(tmp_path / "c") as w:
        for t in js:
            w.write("/joint_states", JOINT_STATE, int(t), joint_state_cdr(int(t), NAMES, [0, 0]))
            w.write("/furuta/applied_voltage", JOINT_STATE, int(t), joint_state_cdr(int(t), NAMES, [0, 0]))
    with pytest.raises(DataError, match=r"/furuta/applied_voltage.*expected std_msgs/msg/Float64"):
        read_experiment(tmp_path / "c")


def test_missing_joint(tmp_path):
    js = uniform(10)
    p = write_custom(tmp_path / "b", js, names=("arm_joint", "pole"), topics={"/furuta/voltage": (js, np.zeros(10))})
    with pytest.raises(DataError, match="joint 'pendulum_joint' is missing") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states", 0.0)
    r = read_experiment(p, pendulum_joint="pole")
    assert r.n == 10


def test_nan_position(tmp_path):
    js = uniform(20)
    beta = np.zeros(20)
    beta[7] = np.nan
    p = write_custom(tmp_path / "b", js, beta=beta, topics={"/furuta/voltage": (js, np.zeros(20))})
    with pytest.raises(DataError, match="non-finite") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states", 7 * 0.002)


def test_nan_voltage(tmp_path):
    js = uniform(20)
    v = np.zeros(20)
    v[5] = np.nan
    p = write_custom(tmp_path / "b", js, topics={"/furuta/applied_voltage": (js, v)})
    with pytest.raises(DataError, match="non-finite") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/furuta/applied_voltage", 5 * 0.002)
    q = write_custom(tmp_path / "c", js, topics={"/furuta/voltage": (js, v)})
    with pytest.raises(DataError, match="non-finite") as ei:
        read_experiment(q)
    _assert_names(ei, q, "/furuta/voltage", 5 * 0.002)


def test_duplicated_stamp(tmp_path):
    js = uniform(20)
    js[9] = js[8]
    p = write_custom(tmp_path / "b", js, log_ns=uniform(20), topics={"/furuta/voltage": (js[:1], [0.0])})
    with pytest.raises(DataError, match="duplicated stamp") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states", 8 * 0.002)


def test_non_monotonic_stamp(tmp_path):
    js = uniform(20)
    js[9] = js[5]
    p = write_custom(tmp_path / "b", js, log_ns=uniform(20), topics={"/furuta/voltage": (js[:1], [0.0])})
    with pytest.raises(DataError, match="non-monotonic stamp") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states", 5 * 0.002)


def test_gap(tmp_path):
    js = uniform(40)
    js[25:] += 2_000_000  # one period of 4 ms = 2x the median
    p = write_custom(tmp_path / "b", js, topics={"/furuta/voltage": (js[:1], [0.0])})
    with pytest.raises(DataError, match="gap of 0.004000 s") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states", 24 * 0.002)
    with pytest.raises(DataError, match="gap"):
        read_experiment(p, resample=True)


def test_non_uniform_rate_refused_or_resampled(tmp_path):
    n = 400
    g = np.random.default_rng(3)
    period = 2_000_000
    js = uniform(n) + g.integers(-200_000, 200_000, n)  # +-10 % jitter, no gap
    js[0], js[-1] = uniform(n)[0], uniform(n)[-1]
    t = (js - js[0]) * 1e-9
    theta = 2.0 * t + 0.1
    beta = 0.5 - t
    vt = js
    p = write_custom(tmp_path / "b", js, theta=theta, beta=beta, vel=False,
                     topics={"/furuta/applied_voltage": (vt, 3.0 * t)})
    with pytest.raises(DataError, match="non-uniform sample rate.*resample=True") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/joint_states")
    r = read_experiment(p, resample=True)
    med = int(round(np.median(np.diff(js))))
    assert r.source["resampled"] is True and r.source["resample"]["method"] == "linear"
    assert r.ts == pytest.approx(med * 1e-9)
    tg = np.arange(r.n) * r.ts
    np.testing.assert_allclose(r.theta, 2.0 * tg + 0.1, atol=1e-12)
    np.testing.assert_allclose(r.beta, 0.5 - tg, atol=1e-12)
    np.testing.assert_allclose(r.u, 3.0 * tg, atol=1e-12)
    assert abs(r.n - n) <= 2 and period * 0.9 < med < period * 1.1


def test_small_jitter_is_accepted(tmp_path):
    js = uniform(200) + np.tile([0, 5_000], 100)  # 0.25 % of the period
    p = write_custom(tmp_path / "b", js, topics={"/furuta/voltage": (js, np.zeros(200))})
    r = read_experiment(p)
    assert r.source["resampled"] is False and r.ts == pytest.approx(0.002, rel=1e-4)


def test_too_few_messages(tmp_path):
    js = uniform(1)
    p = write_custom(tmp_path / "b", js, topics={"/furuta/voltage": (js, [0.0])})
    with pytest.raises(DataError, match="at least 2"):
        read_experiment(p)


def test_core_import_without_rclpy():
    code = "import sys, furuta_model.io.bags, furuta_model.generate; assert 'rclpy' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True)


_name = st.text(st.characters(codec="utf-8", exclude_characters="\x00"), max_size=12)


@settings(max_examples=150, deadline=None)
@given(sec=st.integers(-2**31, 2**31 - 1), nsec=st.integers(0, 999_999_999), frame=_name,
       names=st.lists(_name, max_size=4), data=st.data(), le=st.booleans())
def test_fast_joint_state_decoder_matches_typestore(sec, nsec, frame, names, data, le):
    ts = bags.typestore()
    f = st.floats(allow_nan=False)
    pos = data.draw(st.lists(f, max_size=4))
    vel = data.draw(st.lists(f, max_size=4))
    eff = data.draw(st.lists(f, max_size=4))
    msg = ts.types[JOINT_STATE](
        header=ts.types["std_msgs/msg/Header"](stamp=ts.types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec),
                                               frame_id=frame),
        name=names, position=np.array(pos, float), velocity=np.array(vel, float), effort=np.array(eff, float))
    raw = bytes(ts.serialize_cdr(msg, JOINT_STATE, little_endian=le))
    dec = bags._JointStateDecoder()
    for _ in range(2):  # second call goes through the layout cache
        m = dec(raw)
        assert m.stamp_ns == sec * 1_000_000_000 + nsec
        assert m.name == tuple(names)
        assert list(m.position) == pos and list(m.velocity) == vel


def test_fast_decoder_rejects_short_messages():
    raw = joint_state_cdr(0, NAMES, [1.0, 2.0], [3.0, 4.0])
    with pytest.raises(Exception):
        bags._JointStateDecoder()(raw[:-20])


def test_velocity_all_nan_is_absent_partial_nan_is_bad(tmp_path):
    js = uniform(10)
    with bag_writer(tmp_path / "a") as w:
        for t in js:
            w.write("/joint_states", JOINT_STATE, int(t),
                    joint_state_cdr(int(t), NAMES, [0.0, float(t) * 1e-9], [np.nan, np.nan]))
            w.write("/furuta/applied_voltage", FLOAT64, int(t), float64_cdr(0.0))
    r = read_experiment(tmp_path / "a")
    assert r.omega is None and r.source["velocity"] == "none" and r.x0[3] == pytest.approx(1.0)
    with bag_writer(tmp_path / "b") as w:
        for i, t in enumerate(js):
            w.write("/joint_states", JOINT_STATE, int(t),
                    joint_state_cdr(int(t), NAMES, [0.0, 0.0], [0.0, np.nan if i == 4 else 0.0]))
            w.write("/furuta/applied_voltage", FLOAT64, int(t), float64_cdr(0.0))
    with pytest.raises(DataError, match="velocity of 'pendulum_joint'") as ei:
        read_experiment(tmp_path / "b")
    _assert_names(ei, tmp_path / "b", "/joint_states", 4 * 0.002)


def test_nan_extra_and_name_collision(tmp_path):
    js = uniform(10)
    bad = np.zeros(10)
    bad[3] = np.inf
    p = write_custom(tmp_path / "b", js, topics={"/furuta/applied_voltage": (js, np.zeros(10)),
                                                 "/furuta/ref": (js, bad)})
    with pytest.raises(DataError, match="non-finite") as ei:
        read_experiment(p)
    _assert_names(ei, p, "/furuta/ref", 3 * 0.002)
    q = write_custom(tmp_path / "c", js, topics={"/furuta/applied_voltage": (js, np.zeros(10)),
                                                 "/furuta/a/x": (js, np.ones(10)), "/furuta/b/x": (js, np.ones(10)),
                                                 "/furuta/y": (js, np.ones(10))})
    assert set(read_experiment(q).extras) == {"a_x", "b_x", "y"}


def test_source_is_json(tmp_path):
    import json

    r = read_experiment(write_experiment_bag(tmp_path / "b", make_exp(20)))
    assert json.loads(json.dumps(r.source))["sha256"] == r.source["sha256"]


@settings(max_examples=12, deadline=None)
@given(n=st.integers(2, 60), ts=st.sampled_from([0.001, 0.002, 0.005, 0.01]), stamp0=st.integers(0, 10**18),
       storage=st.sampled_from(["mcap", "sqlite3"]), vel=st.booleans(), seed=st.integers(0, 2**31))
def test_round_trip_property(tmp_path_factory, n, ts, stamp0, storage, vel, seed):
    g = np.random.default_rng(seed)
    # any values inside the physical range (steps below half a turn, |u| <= 10 V) round-trip exactly
    arr = lambda: g.uniform(-1.5, 1.5, n)  # noqa: E731
    e = Experiment("p", ts, arr(), arr(), arr(), arr() if vel else None, arr() if vel else None,
                   extras={"sig": arr()})
    p = write_experiment_bag(tmp_path_factory.mktemp("rt") / "b", e, storage=storage, stamp0_ns=stamp0)
    r = read_experiment(p)
    assert r.ts == ts and r.n == n and r.source["t0_ns"] == stamp0
    for nm in ("u", "theta", "beta", "omega", "beta_dot"):
        a, b = getattr(r, nm), getattr(e, nm)
        assert (a is None and b is None) or np.array_equal(a, b)
    np.testing.assert_array_equal(r.extras["sig"], e.extras["sig"])


def test_trailing_bytes_are_tolerated(tmp_path):
    # rclpy's serialize_message appends 4 junk bytes to a JointState; the typestore refuses those
    js = uniform(10)
    with bag_writer(tmp_path / "b") as w:
        for i, t in enumerate(js):
            w.write("/joint_states", JOINT_STATE, int(t),
                    joint_state_cdr(int(t), NAMES, [i, -i], [0.0, 0.0]) + b" \x01\x00\x00")
            w.write("/furuta/applied_voltage", FLOAT64, int(t), float64_cdr(i) + b"\x00" * 4)
    r = read_experiment(tmp_path / "b")
    np.testing.assert_array_equal(r.theta, np.arange(10.0))
    np.testing.assert_array_equal(r.u, np.arange(10.0))
