"""Data that cannot determine the parameters are refused before the search, weak records named."""
from __future__ import annotations

import numpy as np
import pytest

from furuta_model import PAPER_PARAMS, Experiment, simulate
from furuta_model.discrepancy import discover
from furuta_model.identifiability import ExcitationError, check_excitation, excitation_report
from furuta_model.identification import IdentificationConfig, identify

TS = 0.002
Q = 2 * np.pi / 2048


def _exp(u, name="e"):
    tr = simulate(PAPER_PARAMS, u, ts=TS)
    th, be = np.round(tr.theta / Q) * Q, np.round(tr.beta / Q) * Q
    return Experiment(name, TS, np.asarray(u, float), th, be, tr.omega, tr.beta_dot,
                      Experiment.initial_state(th, be, TS, tr.omega, tr.beta_dot))


N = 3000
T = np.arange(N) * TS
GOOD = 0.4 * np.sin(2 * np.pi * 0.8 * T) + 0.2 * np.sin(2 * np.pi * 1.9 * T)


@pytest.mark.parametrize("u,what", [(np.zeros(N), "zero input"), (np.full(N, 0.8), "constant input"),
                                    (np.where(T < 0.3, 0.0, 10.0) * np.ones(N), "saturated"),
                                    (0.002 * np.sin(2 * np.pi * T), "barely moves")])
def test_uninformative_training_data_are_refused(u, what) -> None:
    with pytest.raises(ExcitationError, match=what) as ei:
        identify([_exp(u)], [], IdentificationConfig(seed=1, population=6, iterations=2))
    assert "Record at least one run" in str(ei.value)  # says what experiment would fix it


def test_switching_inputs_are_not_saturation() -> None:
    prbs = 0.3 * np.sign(np.sin(2 * np.pi * 1.3 * T) + 0.2)
    assert excitation_report(_exp(prbs)).ok
    assert excitation_report(_exp(GOOD)).ok


def test_one_weak_record_among_good_ones_is_a_warning() -> None:
    w = check_excitation([_exp(GOOD, "good"), _exp(np.zeros(N), "idle")])
    assert len(w) == 1 and "idle" in w[0] and "zero input" in w[0]


def test_checks_can_be_switched_off() -> None:
    r = identify([_exp(np.zeros(N))], [], IdentificationConfig(seed=1, population=6, iterations=2, checks=False,
                                                                polish=False, uncertainty="none"))
    assert r.params is not None


def test_discover_refuses_zero_input() -> None:
    e = _exp(np.zeros(N))
    with pytest.raises(ExcitationError, match="zero input"):
        discover([e], [e], max_effects=1)
