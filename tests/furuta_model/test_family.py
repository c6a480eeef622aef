"""The one structure family: the paper's, the free-run effects' and the physical structure share a
base (name, effects, parameters, bounds, neutral and start values, scheme), and the protocols take one."""
from __future__ import annotations

import pathlib

import numpy as np
import pytest

from furuta_model import protocols as P
from furuta_model import registry
from furuta_model.effects import EffectStructure
from furuta_model.errors import ConfigError, InvalidInputError
from furuta_model.family import SCHEMES, Structure, structure_of
from furuta_model.params import BOUNDS, PAPER_PARAMS, PARAM_NAMES
from furuta_model.structure import MultipleShooting, PaperStructure

REPO = pathlib.Path(__file__).resolve().parents[2]


def test_every_structure_is_a_member_of_the_family() -> None:
    members = [PaperStructure(), EffectStructure(["arm_coulomb_friction"]), P.PhysicalStructure()]
    for s in members:
        assert isinstance(s, Structure) and s.scheme in SCHEMES
        assert len(s.param_names) == s.bounds.shape[0] and s.bounds.shape[1] == 2
        assert set(s.neutral_values()) == {registry.spec(i).param for i in s.identifiers}
        x = s.x_init()
        assert x.shape == (len(s.param_names),)
        assert np.all(x >= s.bounds[:, 0]) and np.all(x <= s.bounds[:, 1])
        rec = s.describe_structure()
        assert rec["scheme"] == s.scheme and rec["param_names"] == list(s.param_names)
    assert [s.scheme for s in members] == ["gl", "gl", "explicit"]


def test_the_paper_is_the_member_with_every_effect_neutral() -> None:
    p = PaperStructure()
    assert p.identifiers == () and p.neutral_values() == {} and p.param_names == PARAM_NAMES
    assert p.to_dict(p.x_init()) == PAPER_PARAMS.as_dict()
    e = EffectStructure(["input_delay", "voltage_saturation"])
    # start values: the paper's, every effect at its registered neutral value (inf: its upper bound)
    assert e.neutral_values() == {"delay": 0.0, "u_sat": np.inf}
    st = e.to_dict(e.x_init())
    assert st["delay"] == 0.0 and st["u_sat"] == registry.spec("voltage_saturation").bounds[1]
    assert np.array_equal(e.bounds[:6], np.array([BOUNDS[n] for n in PARAM_NAMES]))


def test_physical_structure_values_come_from_the_registry() -> None:
    s = P.PhysicalStructure(effects=["arm_friction_transition", "input_delay"], fixed={"c_arm": 0.2}, delay=0.006)
    assert s.param_names == ("a", "b", "delay", "gl", "d", "v_arm")
    assert s.neutral_values() == {"v_arm": registry.spec("v_arm").neutral, "delay": 0.0}
    assert s.values["c_arm"] == 0.2 and s.values["delay"] == 0.006           # held, and a start value
    assert s.values["v_arm"] == registry.spec("v_arm").physical.nominal   # switched on: its start value
    assert s.values["k_acc"] == 0.0                                        # switched off: neutral
    full = s.full_vector(s.x_init())
    assert full.shape == (len(P.PHYS_NAMES),) and full[P.PHYS_NAMES.index("c_arm")] == 0.2
    with pytest.raises(ConfigError, match="unknown effects"):
        P.PhysicalStructure(effects=["no_such_effect"])
    with pytest.raises(InvalidInputError, match="unknown parameters"):
        s.with_values({"nope": 1.0})


def test_protocols_take_a_structure() -> None:
    s = P.PhysicalStructure(effects=["arm_acceleration_coupling", "input_delay", "arm_coulomb_friction"])
    cl = P.ClosedLoop(structure=s)
    pe = P.ShootingPendulum(structure=s, horizon=50)
    sv = P.ShootingServo(structure=s, horizon=100)
    assert cl.structure is s and structure_of(cl) is s and cl.param_names == s.param_names
    # each multiple-shooting protocol identifies its subsystem's parameters of the structure
    assert pe.param_names == ("gl", "d", "k_acc") and sv.param_names == ("a", "b", "c_arm", "delay")
    assert np.array_equal(pe.bounds, s.bounds_for(pe.param_names))
    # the same protocol built from the keywords that build the structure is the same protocol
    kw = P.ClosedLoop(effects=s.identifiers)
    x = cl.x_init()
    assert kw.param_names == cl.param_names and np.array_equal(kw.full_vector(x), cl.full_vector(x))
    assert kw.describe() == cl.describe()
    with pytest.raises(InvalidInputError, match="either structure or"):
        P.ClosedLoop(structure=s, effects=["input_delay"])
    # the closed loop runs over either scheme; the per-subsystem shooting needs the explicit one
    assert isinstance(P.ClosedLoop(structure=PaperStructure()), P.GLClosedLoop)
    with pytest.raises(InvalidInputError, match="explicit scheme"):
        P.ShootingServo(structure=PaperStructure())  # type: ignore[arg-type]
    assert structure_of(MultipleShooting(PaperStructure(), 100)).scheme == "gl"


def test_config_protocols_share_one_structure_and_with_servo_copies_it() -> None:
    cfg = P.load_real_config(REPO / "src/furuta_identifier/config/qube-servo2.yaml")
    sv, pe, cl = cfg.structures()
    assert sv.structure is pe.structure is cl.structure
    assert cl.structure.identifiers == cfg.effects
    b0 = cl.structure.values["b"]
    pe2 = pe.with_servo({"b": b0 + 1.0, "delay": 0.005, "r_react": 0.1})
    assert pe2.structure is not pe.structure and pe2.structure.values["b"] == b0 + 1.0
    assert cl.structure.values["b"] == b0 and pe2.param_names == pe.param_names
    assert cl.with_horizon(250).structure is cl.structure
