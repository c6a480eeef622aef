"""Excitation signals: determinism, amplitude and band, PRBS structure, and the energy pump's sign law."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from furuta_model import PAPER_PARAMS, Stepper, simulate
from furuta_model.errors import InvalidInputError
from furuta_model.excitation import KINDS, EnergyPump, chirp, make_excitation, multisine, n_samples, prbs, step

TS = 0.002


@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_same_signal(kind):
    a = make_excitation(kind, 3000, TS, 0.4, rng=7)
    b = make_excitation(kind, 3000, TS, 0.4, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (3000,) and a.dtype == np.float64
    assert np.max(np.abs(a)) <= 0.4 + 1e-12
    if kind in ("multisine", "prbs"):
        assert not np.array_equal(a, make_excitation(kind, 3000, TS, 0.4, rng=8))


def test_multisine_peak_and_band():
    n = 5000
    u = multisine(n, TS, 0.5, rng=1, f_min=0.5, f_max=3.0)
    assert np.max(np.abs(u)) == pytest.approx(0.5)
    spec = np.abs(np.fft.rfft(u)) ** 2
    f = np.fft.rfftfreq(n, TS)
    inband = (f >= 0.5 - 1e-9) & (f <= 3.0 + 1e-9)
    assert spec[~inband].sum() < 1e-20 * spec.sum() + 1e-18
    assert np.count_nonzero(spec[inband] > 1e-6 * spec.max()) == inband.sum()  # flat: all harmonics present


def test_multisine_subset_of_frequencies():
    n = 5000
    u = multisine(n, TS, 1.0, rng=2, f_min=0.1, f_max=5.0, n_freqs=4)
    spec = np.abs(np.fft.rfft(u))
    assert np.count_nonzero(spec > 1e-6 * spec.max()) == 4


def test_chirp_starts_at_rest_and_sweeps():
    u = chirp(10000, TS, 0.3, f0=0.2, f1=4.0)
    assert abs(u[0]) < 1e-12 and np.max(np.abs(u)) <= 0.3 + 1e-12
    zc = np.flatnonzero(np.diff(np.sign(u)) != 0)
    first, last = np.diff(zc[:4]).mean(), np.diff(zc[-4:]).mean()
    assert first > 5 * last  # it speeds up


@given(hold=st.floats(0.004, 0.5), seed=st.integers(0, 2**32 - 1), offset=st.floats(-1, 1))
@settings(max_examples=30, deadline=None)
def test_prbs_levels_and_hold(hold, seed, offset):
    n = 3000
    u = prbs(n, TS, 0.3, rng=seed, hold=hold, offset=offset)
    assert set(np.round(np.unique(u), 12)) <= {round(offset - 0.3, 12), round(offset + 0.3, 12)}
    h = max(1, round(hold / TS))
    switches = np.flatnonzero(np.diff(u) != 0) + 1
    assert np.all(switches % h == 0)
    if n // h > 20:
        assert len(np.unique(u)) == 2


def test_step():
    u = step(100, 0.01, 2.0, t_step=0.2, t_end=0.5)
    assert np.all(u[:20] == 0) and np.all(u[20:50] == 2.0) and np.all(u[50:] == 0)


def test_n_samples():
    assert n_samples(30, 0.002) == 15000
    with pytest.raises(InvalidInputError):
        n_samples(-1, 0.002)


@pytest.mark.parametrize("call", [
    lambda: make_excitation("sawtooth", 10, TS, 1.0),
    lambda: make_excitation("energy", 10, TS, 1.0),
    lambda: make_excitation("prbs", 10, TS, 1.0, bogus=1),
    lambda: multisine(0, TS, 1.0),
    lambda: multisine(10, -TS, 1.0),
    lambda: multisine(10, TS, float("nan")),
    lambda: multisine(10, TS, -1.0),
    lambda: multisine(10, TS, 1.0, f_max=300.0),
    lambda: chirp(10, TS, 1.0, f0=0.0, f1=1.0),
    lambda: chirp(10, TS, 1.0, method="cubic"),
    lambda: prbs(10, TS, 1.0, hold=0.0),
    lambda: EnergyPump(2.0, target_angle=4.0),
    lambda: EnergyPump(2.0, target_angle=1.0, target_energy=3.0),
    lambda: EnergyPump(-1.0),
    lambda: EnergyPump(2.0)((0.0, 0.0, float("nan"), 0.0)),
])
def test_bad_arguments(call):
    with pytest.raises(InvalidInputError):
        call()


@given(theta=st.floats(-10, 10), omega=st.floats(-50, 50), beta=st.floats(-7, 7), bd=st.floats(-20, 20),
       amp=st.floats(0.1, 5), target=st.floats(0.2, 3.0))
@settings(max_examples=200, deadline=None)
def test_energy_pump_sign_law_and_saturation(theta, omega, beta, bd, amp, target):
    pump = EnergyPump(amp, target_angle=target)
    u = pump((theta, omega, beta, bd))
    assert abs(u) <= amp
    s = bd * math.cos(beta)
    e = pump.energy(beta, bd)
    if s != 0 and abs(e - pump.target_energy) > 1e-9:
        # below the target energy the pump works in phase with beta_dot*cos(beta), above it against
        assert u * s * (pump.target_energy - e) >= 0


def test_energy_pump_reaches_target_and_stays_bounded():
    for amp, target in [(2.0, math.radians(100)), (3.0, math.radians(140))]:
        st_ = Stepper(PAPER_PARAMS)
        u = EnergyPump(amp, target_angle=target, gl=PAPER_PARAMS.gl).run(st_, n_samples(10, TS))
        tr = simulate(PAPER_PARAMS, u)
        peak = np.max(np.abs(tr.beta))
        assert 0.9 * target < peak < 1.1 * target
        assert np.max(np.abs(u)) <= amp
        assert np.max(np.abs(tr.beta[-1500:])) > 0.85 * target  # still swinging at the end


def test_energy_pump_kicks_from_rest_and_needs_fresh_stepper():
    pump = EnergyPump(2.0)
    assert pump((0, 0, 0, 0)) == 2.0
    s = Stepper(PAPER_PARAMS)
    s.step(0.0)
    with pytest.raises(InvalidInputError):
        pump.run(s, 10)


def test_theta_gain_pulls_arm_back():
    pump = EnergyPump(2.0, target_angle=1.0, theta_gain=1.0)
    # at the target energy, only the arm term acts
    b = 1.0
    assert pump((0.5, 0.0, b, 0.0)) == pytest.approx(-0.5)


def test_burst_mask():
    from furuta_model.excitation import burst_mask

    m = burst_mask(1000, TS, [(0.1, 0.2), (1.0, 5.0)])
    assert m.sum() == 50 + 500 and m[50] and not m[100] and m[500] and m[-1]
    with pytest.raises(InvalidInputError):
        burst_mask(10, TS, [(0.3, 0.1)])
