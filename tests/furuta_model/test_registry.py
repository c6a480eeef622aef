"""The effect registry (:mod:`furuta_model.registry`) and the views derived from it.

``TODAY_*`` below are the values the views had before they were derived from one registration per
effect (snapshotted from the hand-written tables of effects.py, protocols.py and discrepancy.py at
commit b48b04b): the derived views must keep them exactly, orders included, because they reach
``discovery.json`` (``effect_library``, ``protocol.bounds``, ``protocol.candidates``), the real-data
configuration (``effects``) and the search (bounds, start values).
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np


def _same(a: Any, b: Any) -> bool:
    """Equality that treats NaN as equal to NaN and lists as tuples (orders count)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return list(a) == list(b) and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and bool(a == b)  # 0 and 0.0 differ in JSON


# ------------------------------------------------------------------------------------------------
# snapshot of today's tables (do not edit: regenerate only if a view is meant to change)
# ------------------------------------------------------------------------------------------------
TODAY_EFFECTS = [('arm_coulomb_friction',
  'arm_coulomb_friction',
  'Coulomb (dry) friction of the arm',
  'servo',
  'c_arm',
  'V',
  6,
  0.0,
  (0.0, 1.0),
  'servo input - c_arm*omega/sqrt(omega^2 + 0.05^2)',
  0.02),
 ('pendulum_coulomb_friction',
  'pendulum_coulomb_friction',
  'Coulomb (dry) friction of the pendulum bearing',
  'pendulum',
  'c_pend',
  'rad/s^2',
  7,
  0.0,
  (0.0, 5.0),
  'beta_ddot - c_pend*beta_dot/sqrt(beta_dot^2 + 0.05^2)',
  0.05),
 ('input_dead_zone',
  'input_dead_zone',
  'Dead zone of the motor input (stiction / amplifier)',
  'input',
  'dead_zone',
  'V',
  8,
  0.0,
  (0.0, 1.0),
  'u -> sign(u)*max(|u| - dead_zone, 0)',
  0.02),
 ('input_delay',
  'input_delay',
  'Input (transport) delay',
  'input',
  'delay',
  's',
  9,
  0.0,
  (0.0, 0.05),
  'u(t - delay), linear interpolation between samples',
  0.002),
 ('voltage_saturation',
  'voltage_saturation',
  'Saturation of the drive voltage',
  'input',
  'u_sat',
  'V',
  10,
  math.inf,
  (0.05, 15.0),
  'u -> clip(u, -u_sat, u_sat)',
  math.nan),
 ('arm_acceleration_coupling',
  'arm_acceleration_coupling',
  'Pendulum driven by arm acceleration (Lagrangian coupling)',
  'pendulum',
  'k_acc',
  '-',
  11,
  0.0,
  (-5.0, 5.0),
  'beta_ddot + k_acc*theta_ddot*cos(beta)',
  0.02),
 ('centrifugal_term',
  'centrifugal_term',
  'Centrifugal force of the arm rotation on the pendulum',
  'pendulum',
  'k_cf',
  '-',
  12,
  0.0,
  (-5.0, 5.0),
  'beta_ddot + k_cf*omega^2*sin(beta)*cos(beta)',
  0.05),
 ('pendulum_reaction_on_arm',
  'pendulum_reaction_on_arm',
  'Reaction torque of the pendulum on the arm',
  'servo',
  'r_react',
  's^(1-alpha)',
  13,
  0.0,
  (-2.0, 2.0),
  'D^alpha omega + r_react*(beta_ddot*cos(beta) - beta_dot^2*sin(beta))',
  0.02),
 ('beta_sensor_offset',
  'beta_sensor_offset',
  'Offset of the pendulum encoder zero',
  'sensor',
  'beta_off',
  'rad',
  14,
  0.0,
  (-0.2, 0.2),
  'beta_measured = beta + beta_off',
  0.002),
 ('gravity_offset',
  'gravity_offset',
  'Pendulum equilibrium offset (asymmetric mass)',
  'pendulum',
  'grav_off',
  'rad',
  15,
  0.0,
  (-0.2, 0.2),
  '-gl*sin(beta - grav_off)',
  0.002),
 ('input_offset',
  'input_offset',
  'Voltage offset of the amplifier',
  'input',
  'u_off',
  'V',
  16,
  0.0,
  (-0.5, 0.5),
  'u -> u + u_off',
  0.005)]
TODAY_FULL_NAMES = ('alpha',
 'a',
 'b',
 'gl',
 'd',
 'k',
 'c_arm',
 'c_pend',
 'dead_zone',
 'delay',
 'u_sat',
 'k_acc',
 'k_cf',
 'r_react',
 'beta_off',
 'grav_off',
 'u_off')
TODAY_NEUTRAL_FULL = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, math.inf, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
TODAY_EFFECT_PARAMS = [('arm_coulomb_friction', 'c_arm'),
 ('pendulum_reaction_on_arm', 'r_react'),
 ('input_offset', 'u_off'),
 ('pendulum_coulomb_friction', 'c_pend'),
 ('arm_acceleration_coupling', 'k_acc'),
 ('centrifugal_term', 'k_cf'),
 ('gravity_offset', 'grav_off'),
 ('input_delay', 'delay'),
 ('arm_spring', 'k_th'),
 ('arm_friction_transition', 'v_arm'),
 ('input_dead_zone', 'dead_zone'),
 ('arm_stiction', 'c_s'),
 ('arm_inertia_variation', 'mu'),
 ('arm_quadratic_drag', 'c_q'),
 ('pendulum_friction_transition', 'v_pend'),
 ('pendulum_quadratic_drag', 'd_q'),
 ('base_tilt', 'g_th'),
 ('arm_velocity_coupling', 'k_w')]
TODAY_ALL_EFFECTS = ('arm_coulomb_friction',
 'pendulum_reaction_on_arm',
 'input_offset',
 'pendulum_coulomb_friction',
 'arm_acceleration_coupling',
 'centrifugal_term',
 'gravity_offset',
 'input_delay',
 'arm_spring',
 'arm_friction_transition',
 'input_dead_zone',
 'arm_stiction',
 'arm_inertia_variation',
 'arm_quadratic_drag',
 'pendulum_friction_transition',
 'pendulum_quadratic_drag',
 'base_tilt',
 'arm_velocity_coupling')
TODAY_DEFAULT_BOUNDS = [('a', (-30.0, -0.01)),
 ('b', (1.0, 100.0)),
 ('c_arm', (0.0, 1.0)),
 ('r_react', (-2.0, 2.0)),
 ('u_off', (-0.5, 0.5)),
 ('delay', (0.0, 0.02)),
 ('gl', (20.0, 300.0)),
 ('d', (0.0, 5.0)),
 ('c_pend', (0.0, 5.0)),
 ('k_acc', (-5.0, 5.0)),
 ('k_cf', (-5.0, 5.0)),
 ('grav_off', (-0.2, 0.2)),
 ('k_th', (-2.0, 2.0)),
 ('v_arm', (0.01, 3.0)),
 ('dead_zone', (0.0, 1.0)),
 ('c_s', (0.0, 1.0)),
 ('mu', (0.0, 2.0)),
 ('c_q', (0.0, 5.0)),
 ('v_pend', (0.01, 3.0)),
 ('d_q', (0.0, 5.0)),
 ('g_th', (-0.2, 0.2)),
 ('k_w', (-5.0, 5.0))]
TODAY_NOMINAL = [('a', -1.0),
 ('b', 18.0),
 ('c_arm', 0.05),
 ('r_react', 0.3),
 ('u_off', 0.0),
 ('delay', 0.004),
 ('gl', 114.0),
 ('d', 0.1),
 ('c_pend', 0.1),
 ('k_acc', 1.0),
 ('k_cf', 0.75),
 ('grav_off', 0.0),
 ('k_th', 0.0),
 ('v_arm', 0.1),
 ('dead_zone', 0.02),
 ('c_s', 0.02),
 ('mu', 0.3),
 ('c_q', 0.01),
 ('v_pend', 0.1),
 ('d_q', 0.01),
 ('g_th', 0.0),
 ('k_w', 0.0)]
TODAY_NEUTRAL_PHYS = [('v_arm', 0.05), ('v_pend', 0.05)]
TODAY_SHOOTING_EFFECTS = [('pendulum',
  [('arm_acceleration_coupling', 'k_acc'),
   ('centrifugal_term', 'k_cf'),
   ('pendulum_coulomb_friction', 'c_pend'),
   ('gravity_offset', 'grav_off'),
   ('base_tilt', 'g_th')]),
 ('servo',
  [('arm_coulomb_friction', 'c_arm'),
   ('pendulum_reaction_on_arm', 'r_react'),
   ('input_offset', 'u_off'),
   ('input_delay', 'delay'),
   ('input_dead_zone', 'dead_zone'),
   ('arm_spring', 'k_th'),
   ('arm_friction_transition', 'v_arm'),
   ('arm_stiction', 'c_s')])]
TODAY_SHOOTING_ONLY_EFFECTS = {'arm_spring': {'identifier': 'arm_spring',
                'name': 'position-dependent torque on the arm (a cable, a tilted base)',
                'subsystem': 'servo',
                'param': 'k_th',
                'unit': 'V/rad',
                'neutral': 0.0,
                'bounds': [-2.0, 2.0],
                'term': 'servo input - k_th*theta'},
 'base_tilt': {'identifier': 'base_tilt',
               'name': "tilted base: the pendulum's upright moves with the arm angle",
               'subsystem': 'pendulum',
               'param': 'g_th',
               'unit': 'rad/rad',
               'neutral': 0.0,
               'bounds': [-0.2, 0.2],
               'term': '-gl*sin(beta - grav_off - g_th*theta)'},
 'arm_friction_transition': {'identifier': 'arm_friction_transition',
                             'name': "speed over which the arm's dry friction builds up",
                             'subsystem': 'servo',
                             'param': 'v_arm',
                             'unit': 'rad/s',
                             'neutral': 0.05,
                             'bounds': [0.01, 3.0],
                             'term': 'servo input - (c_arm + ...)*tanh(omega/v_arm) instead of tanh(omega/0.05)'},
 'arm_stiction': {'identifier': 'arm_stiction',
                  'name': 'breakaway (static) friction of the arm above its dry friction',
                  'subsystem': 'servo',
                  'param': 'c_s',
                  'unit': 'V',
                  'neutral': 0.0,
                  'bounds': [0.0, 1.0],
                  'term': 'servo input - c_s*exp(-(omega/0.1)^2)*tanh(omega/v_arm)'}}
TODAY_SHOOTING_BOUNDS = [('a', (-30.0, -0.01)),
 ('b', (1.0, 100.0)),
 ('c_arm', (0.0, 1.0)),
 ('r_react', (-2.0, 2.0)),
 ('u_off', (-0.5, 0.5)),
 ('delay', (0.0, 0.02)),
 ('gl', (20.0, 300.0)),
 ('d', (0.0, 5.0)),
 ('c_pend', (0.0, 5.0)),
 ('k_acc', (-5.0, 5.0)),
 ('k_cf', (-5.0, 5.0)),
 ('grav_off', (-0.2, 0.2)),
 ('k_th', (-2.0, 2.0)),
 ('v_arm', (0.01, 3.0)),
 ('dead_zone', (0.0, 1.0)),
 ('c_s', (0.0, 1.0)),
 ('mu', (0.0, 2.0)),
 ('c_q', (0.0, 5.0)),
 ('v_pend', (0.01, 3.0)),
 ('d_q', (0.0, 5.0)),
 ('g_th', (-0.2, 0.2)),
 ('k_w', (-5.0, 5.0)),
 ('k', (0.1, 20.0))]
TODAY_SHOOT_START = [('gl', 24.83),
 ('d', 0.832),
 ('k', 5.42),
 ('a', -15.0),
 ('b', 37.1),
 ('k_acc', 0.0),
 ('k_cf', 0.0),
 ('c_pend', 0.0),
 ('grav_off', 0.0),
 ('c_arm', 0.0),
 ('r_react', 0.0),
 ('u_off', 0.0),
 ('delay', 0.0),
 ('dead_zone', 0.0),
 ('k_th', 0.0),
 ('g_th', 0.0),
 ('v_arm', 0.05),
 ('c_s', 0.0)]
TODAY_PLANT_RANGES = [('arm_coulomb_friction', (0.03, 0.12, False)),
 ('pendulum_coulomb_friction', (0.15, 0.5, False)),
 ('input_dead_zone', (0.03, 0.12, False)),
 ('input_delay', (0.006, 0.02, False)),
 ('voltage_saturation', (0.55, 0.8, False)),
 ('arm_acceleration_coupling', (0.05, 0.2, True)),
 ('centrifugal_term', (0.5, 1.0, True)),
 ('pendulum_reaction_on_arm', (0.3, 0.8, True)),
 ('beta_sensor_offset', (0.005, 0.02, True)),
 ('gravity_offset', (0.01, 0.03, True)),
 ('input_offset', (0.01, 0.04, True))]
TODAY_SIGNATURE = [('arm_coulomb_friction', 'omega'),
 ('pendulum_coulomb_friction', 'beta_dot'),
 ('input_dead_zone', 'u'),
 ('input_delay', 'u'),
 ('voltage_saturation', 'u'),
 ('arm_acceleration_coupling', 'theta_ddot'),
 ('centrifugal_term', 'omega'),
 ('pendulum_reaction_on_arm', 'beta'),
 ('beta_sensor_offset', 'beta'),
 ('gravity_offset', 'beta'),
 ('input_offset', 'u')]
TODAY_SHOOTING_LIBRARY = [('arm_acceleration_coupling',
  {'identifier': 'arm_acceleration_coupling',
   'name': 'Pendulum driven by arm acceleration (Lagrangian coupling)',
   'subsystem': 'pendulum',
   'param': 'k_acc',
   'unit': '-',
   'neutral': 0.0,
   'bounds': [-5.0, 5.0],
   'term': 'beta_ddot + k_acc*theta_ddot*cos(beta)'}),
 ('centrifugal_term',
  {'identifier': 'centrifugal_term',
   'name': 'Centrifugal force of the arm rotation on the pendulum',
   'subsystem': 'pendulum',
   'param': 'k_cf',
   'unit': '-',
   'neutral': 0.0,
   'bounds': [-5.0, 5.0],
   'term': 'beta_ddot + k_cf*omega^2*sin(beta)*cos(beta)'}),
 ('pendulum_coulomb_friction',
  {'identifier': 'pendulum_coulomb_friction',
   'name': 'Coulomb (dry) friction of the pendulum bearing',
   'subsystem': 'pendulum',
   'param': 'c_pend',
   'unit': 'rad/s^2',
   'neutral': 0.0,
   'bounds': [0.0, 5.0],
   'term': 'beta_ddot - c_pend*beta_dot/sqrt(beta_dot^2 + 0.05^2)'}),
 ('gravity_offset',
  {'identifier': 'gravity_offset',
   'name': 'Pendulum equilibrium offset (asymmetric mass)',
   'subsystem': 'pendulum',
   'param': 'grav_off',
   'unit': 'rad',
   'neutral': 0.0,
   'bounds': [-0.2, 0.2],
   'term': '-gl*sin(beta - grav_off)'}),
 ('base_tilt',
  {'identifier': 'base_tilt',
   'name': "tilted base: the pendulum's upright moves with the arm angle",
   'subsystem': 'pendulum',
   'param': 'g_th',
   'unit': 'rad/rad',
   'neutral': 0.0,
   'bounds': [-0.2, 0.2],
   'term': '-gl*sin(beta - grav_off - g_th*theta)'}),
 ('arm_coulomb_friction',
  {'identifier': 'arm_coulomb_friction',
   'name': 'Coulomb (dry) friction of the arm',
   'subsystem': 'servo',
   'param': 'c_arm',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [0.0, 1.0],
   'term': 'servo input - c_arm*omega/sqrt(omega^2 + 0.05^2)'}),
 ('pendulum_reaction_on_arm',
  {'identifier': 'pendulum_reaction_on_arm',
   'name': 'Reaction torque of the pendulum on the arm',
   'subsystem': 'servo',
   'param': 'r_react',
   'unit': 's^(1-alpha)',
   'neutral': 0.0,
   'bounds': [-2.0, 2.0],
   'term': 'D^alpha omega + r_react*(beta_ddot*cos(beta) - beta_dot^2*sin(beta))'}),
 ('input_offset',
  {'identifier': 'input_offset',
   'name': 'Voltage offset of the amplifier',
   'subsystem': 'input',
   'param': 'u_off',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [-0.5, 0.5],
   'term': 'u -> u + u_off'}),
 ('input_delay',
  {'identifier': 'input_delay',
   'name': 'Input (transport) delay',
   'subsystem': 'input',
   'param': 'delay',
   'unit': 's',
   'neutral': 0.0,
   'bounds': [0.0, 0.05],
   'term': 'u(t - delay), linear interpolation between samples'}),
 ('input_dead_zone',
  {'identifier': 'input_dead_zone',
   'name': 'Dead zone of the motor input (stiction / amplifier)',
   'subsystem': 'input',
   'param': 'dead_zone',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [0.0, 1.0],
   'term': 'u -> sign(u)*max(|u| - dead_zone, 0)'}),
 ('arm_spring',
  {'identifier': 'arm_spring',
   'name': 'position-dependent torque on the arm (a cable, a tilted base)',
   'subsystem': 'servo',
   'param': 'k_th',
   'unit': 'V/rad',
   'neutral': 0.0,
   'bounds': [-2.0, 2.0],
   'term': 'servo input - k_th*theta'}),
 ('arm_friction_transition',
  {'identifier': 'arm_friction_transition',
   'name': "speed over which the arm's dry friction builds up",
   'subsystem': 'servo',
   'param': 'v_arm',
   'unit': 'rad/s',
   'neutral': 0.05,
   'bounds': [0.01, 3.0],
   'term': 'servo input - (c_arm + ...)*tanh(omega/v_arm) instead of tanh(omega/0.05)'}),
 ('arm_stiction',
  {'identifier': 'arm_stiction',
   'name': 'breakaway (static) friction of the arm above its dry friction',
   'subsystem': 'servo',
   'param': 'c_s',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [0.0, 1.0],
   'term': 'servo input - c_s*exp(-(omega/0.1)^2)*tanh(omega/v_arm)'})]
TODAY_FREE_LIBRARY = [('arm_coulomb_friction',
  {'identifier': 'arm_coulomb_friction',
   'name': 'Coulomb (dry) friction of the arm',
   'subsystem': 'servo',
   'param': 'c_arm',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [0.0, 1.0],
   'term': 'servo input - c_arm*omega/sqrt(omega^2 + 0.05^2)'}),
 ('pendulum_coulomb_friction',
  {'identifier': 'pendulum_coulomb_friction',
   'name': 'Coulomb (dry) friction of the pendulum bearing',
   'subsystem': 'pendulum',
   'param': 'c_pend',
   'unit': 'rad/s^2',
   'neutral': 0.0,
   'bounds': [0.0, 5.0],
   'term': 'beta_ddot - c_pend*beta_dot/sqrt(beta_dot^2 + 0.05^2)'}),
 ('input_dead_zone',
  {'identifier': 'input_dead_zone',
   'name': 'Dead zone of the motor input (stiction / amplifier)',
   'subsystem': 'input',
   'param': 'dead_zone',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [0.0, 1.0],
   'term': 'u -> sign(u)*max(|u| - dead_zone, 0)'}),
 ('input_delay',
  {'identifier': 'input_delay',
   'name': 'Input (transport) delay',
   'subsystem': 'input',
   'param': 'delay',
   'unit': 's',
   'neutral': 0.0,
   'bounds': [0.0, 0.05],
   'term': 'u(t - delay), linear interpolation between samples'}),
 ('voltage_saturation',
  {'identifier': 'voltage_saturation',
   'name': 'Saturation of the drive voltage',
   'subsystem': 'input',
   'param': 'u_sat',
   'unit': 'V',
   'neutral': math.inf,
   'bounds': [0.05, 15.0],
   'term': 'u -> clip(u, -u_sat, u_sat)'}),
 ('arm_acceleration_coupling',
  {'identifier': 'arm_acceleration_coupling',
   'name': 'Pendulum driven by arm acceleration (Lagrangian coupling)',
   'subsystem': 'pendulum',
   'param': 'k_acc',
   'unit': '-',
   'neutral': 0.0,
   'bounds': [-5.0, 5.0],
   'term': 'beta_ddot + k_acc*theta_ddot*cos(beta)'}),
 ('centrifugal_term',
  {'identifier': 'centrifugal_term',
   'name': 'Centrifugal force of the arm rotation on the pendulum',
   'subsystem': 'pendulum',
   'param': 'k_cf',
   'unit': '-',
   'neutral': 0.0,
   'bounds': [-5.0, 5.0],
   'term': 'beta_ddot + k_cf*omega^2*sin(beta)*cos(beta)'}),
 ('pendulum_reaction_on_arm',
  {'identifier': 'pendulum_reaction_on_arm',
   'name': 'Reaction torque of the pendulum on the arm',
   'subsystem': 'servo',
   'param': 'r_react',
   'unit': 's^(1-alpha)',
   'neutral': 0.0,
   'bounds': [-2.0, 2.0],
   'term': 'D^alpha omega + r_react*(beta_ddot*cos(beta) - beta_dot^2*sin(beta))'}),
 ('beta_sensor_offset',
  {'identifier': 'beta_sensor_offset',
   'name': 'Offset of the pendulum encoder zero',
   'subsystem': 'sensor',
   'param': 'beta_off',
   'unit': 'rad',
   'neutral': 0.0,
   'bounds': [-0.2, 0.2],
   'term': 'beta_measured = beta + beta_off'}),
 ('gravity_offset',
  {'identifier': 'gravity_offset',
   'name': 'Pendulum equilibrium offset (asymmetric mass)',
   'subsystem': 'pendulum',
   'param': 'grav_off',
   'unit': 'rad',
   'neutral': 0.0,
   'bounds': [-0.2, 0.2],
   'term': '-gl*sin(beta - grav_off)'}),
 ('input_offset',
  {'identifier': 'input_offset',
   'name': 'Voltage offset of the amplifier',
   'subsystem': 'input',
   'param': 'u_off',
   'unit': 'V',
   'neutral': 0.0,
   'bounds': [-0.5, 0.5],
   'term': 'u -> u + u_off'})]


def _views() -> dict[str, Any]:
    from furuta_model import discrepancy as D
    from furuta_model import effects as E
    from furuta_model import protocols as P

    return {
        "EFFECTS": [(k, e.identifier, e.name, e.subsystem, e.param, e.unit, e.index, e.neutral, tuple(e.bounds),
                     e.term, e.probe) for k, e in E.EFFECTS.items()],
        "FULL_NAMES": E.FULL_NAMES,
        "NEUTRAL_FULL": E.NEUTRAL.tolist(),
        "EFFECT_PARAMS": list(P.EFFECT_PARAMS.items()),
        "ALL_EFFECTS": P.ALL_EFFECTS,
        "DEFAULT_BOUNDS": [(k, tuple(v)) for k, v in P.DEFAULT_BOUNDS.items()],
        "NOMINAL": list(P.NOMINAL.items()),
        "NEUTRAL_PHYS": list(P.NEUTRAL.items()),
        "SHOOTING_EFFECTS": [(s, list(m.items())) for s, m in D.SHOOTING_EFFECTS.items()],
        "SHOOTING_BOUNDS": list(D.shooting_bounds().items()),
        # start values are looked up by name (the order of the old table never mattered)
        "SHOOT_START": [(n, D._shoot_start(n)) for n, _ in TODAY_SHOOT_START],
        "PLANT_RANGES": list(D.PLANT_RANGES.items()),
        "SIGNATURE": list(D.SIGNATURE.items()),
        "SHOOTING_LIBRARY": list(D.shooting_library().items()),
        "FREE_LIBRARY": list({k: e.as_dict() for k, e in E.EFFECTS.items()}.items()),
    }


def test_derived_views_keep_todays_values() -> None:
    got = _views()
    for name, value in got.items():
        want = globals()["TODAY_" + name]
        assert _same(value, want), f"{name} changed:\n got {value!r}\nwant {want!r}"


def test_shooting_only_effects_keep_todays_entries() -> None:
    from furuta_model.discrepancy import SHOOTING_ONLY_EFFECTS

    # membership and content count here (the loop only looks entries up), not the order
    assert set(SHOOTING_ONLY_EFFECTS) == set(TODAY_SHOOTING_ONLY_EFFECTS)
    for k, v in TODAY_SHOOTING_ONLY_EFFECTS.items():
        assert _same(dict(SHOOTING_ONLY_EFFECTS[k]), v), k


# ------------------------------------------------------------------------------------------------
# registration at runtime: listed by every view of its hosts; a free-run term given as an expression
# (FreeRun.kernel) is simulated, identified, discovered and run by the simulator's stepper and the
# predictor with no kernel file edited (furuta_model.runtime_kernels); refused where no kernel computes it
# ------------------------------------------------------------------------------------------------
import pytest  # noqa: E402

from furuta_model import registry as R  # noqa: E402
from furuta_model.errors import InvalidInputError  # noqa: E402
from furuta_model.experiment import Experiment  # noqa: E402

TOY = R.EffectSpec("toy_arm_drag", "a toy quadratic drag on the arm", "servo", "c_toy", "V s^2/rad^2", 0.0,
                   (0.0, 1.0), "servo input - c_toy*omega*|omega|",
                   free_run=R.FreeRun(0.01, "omega", (0.01, 0.02, False), kernel="-c_toy*omega*abs(omega)"),
                   shooting=R.Shooting("servo"))


@pytest.fixture
def toy():
    R.register(TOY)
    try:
        yield TOY
    finally:
        R.unregister(TOY.identifier)


def _exps(n: int = 3000) -> list[Experiment]:
    rng = np.random.default_rng(3)
    t = np.arange(n) * 0.002
    out = []
    for i in range(2):
        u = 0.5 * np.sin(2 * np.pi * (0.7 + 0.2 * i) * t) + 0.05 * rng.standard_normal(n)
        th = 0.3 * np.sin(2 * np.pi * 0.5 * t + i)
        be = np.pi + 0.05 * np.sin(2 * np.pi * 1.1 * t)
        out.append(Experiment(f"toy{i}", 0.002, u, th, be))
    return out


def test_toy_effect_is_listed_by_every_view_of_its_hosts(toy) -> None:
    from furuta_model import _kernels_ext as kx
    from furuta_model import discrepancy as D
    from furuta_model import effects as E
    from furuta_model import protocols as P

    e = E.EFFECTS["toy_arm_drag"]
    assert e.index == kx.N_FULL and e.param == "c_toy" and e.term == TOY.term and e.probe == 0.01
    assert R.runtime_terms() == (TOY,) and E.width() == kx.N_FULL + 1
    assert E.get_effect("c_toy") is e and D.EFFECTS is E.EFFECTS
    assert R.candidates("free-run")[-1] == "toy_arm_drag"          # furuta-discover's default list
    assert "toy_arm_drag" in R.candidates("multiple-shooting")     # the shooting loop's default list
    assert D.SHOOTING_EFFECTS["servo"]["toy_arm_drag"] == "c_toy"
    assert D.shooting_library()["toy_arm_drag"] == TOY.as_dict()
    assert D.shooting_bounds()["c_toy"] == (0.0, 1.0)
    assert D.PLANT_RANGES["toy_arm_drag"] == (0.01, 0.02, False) and D.SIGNATURE["toy_arm_drag"] == "omega"
    assert "toy_arm_drag" not in P.EFFECT_PARAMS  # not declared for the physical structure


def _u(n: int = 4000, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.repeat(rng.uniform(-1.5, 1.5, n // 100 + 1), 100)[:n] + np.sin(np.arange(n) * 0.02)


def test_a_term_registered_as_an_expression_is_the_kernels_own_term() -> None:
    """Two terms the kernel already has, registered again as expressions (a pendulum acceleration, a
    servo voltage), give the built-in effects' trajectories to rounding: the generated term acts where
    the registration says, with the registered sign and units."""
    from furuta_model import PAPER_PARAMS
    from furuta_model.effects import EffectStructure, simulate_with_effects

    fr = R.register(R.EffectSpec("toy_pend_friction", "toy", "pendulum", "c_tp", "rad/s^2", 0.0, (0.0, 5.0),
                                 "beta_ddot - c_tp*sg(beta_dot)",
                                 free_run=R.FreeRun(0.05, "beta_dot", kernel="-c_tp*sg(beta_dot, 0.05)")))
    off = R.register(R.EffectSpec("toy_offset", "toy", "servo", "c_to", "V", 0.0, (-0.5, 0.5), "u + c_to",
                                  free_run=R.FreeRun(0.005, "u", kernel="c_to")))
    try:
        u = _u()
        a = simulate_with_effects(PAPER_PARAMS, {"toy_pend_friction": 0.3, "toy_offset": 0.05}, u)
        b = simulate_with_effects(PAPER_PARAMS, {"pendulum_coulomb_friction": 0.3, "input_offset": 0.05}, u)
        off_only = simulate_with_effects(PAPER_PARAMS, {"input_offset": 0.05}, u)
        np.testing.assert_allclose(a.state(), b.state(), rtol=0, atol=1e-12)
        assert np.max(np.abs(a.beta - off_only.beta)) > 0.1  # the friction acts
        # at their neutral values the registered terms are off: the paper's model, bit for bit
        np.testing.assert_array_equal(simulate_with_effects(PAPER_PARAMS, {"toy_offset": 0.0}, u).state(),
                                      simulate_with_effects(PAPER_PARAMS, {}, u).state())
        s = EffectStructure(["toy_pend_friction", "input_offset"])
        x = np.r_[PAPER_PARAMS.to_array(), 0.3, 0.05]
        ref = EffectStructure(["pendulum_coulomb_friction", "input_offset"])
        X, Y = s.simulate_batch(x, u[None], np.array([u.size]), None, 0.002, 50), \
            ref.simulate_batch(x, u[None], np.array([u.size]), None, 0.002, 50)
        np.testing.assert_allclose(X[2], Y[2], rtol=0, atol=1e-12)
    finally:
        R.unregister(off.identifier)
        R.unregister(fr.identifier)


def _planted_toy(c: float, n: int, seed: int) -> list[Experiment]:
    from furuta_model import PAPER_PARAMS
    from furuta_model.discrepancy import planted_experiments

    return planted_experiments(PAPER_PARAMS, {"toy_arm_drag": c} if c else {}, n_experiments=n, duration=8.0,
                               seed=seed)


def test_toy_effect_is_identified_with_its_planted_value(toy) -> None:
    from furuta_model.effects import EffectStructure
    from furuta_model.identification import IdentificationConfig, identify

    ex = _planted_toy(0.015, 3, seed=2)
    r = identify(ex[:2], ex[2:], IdentificationConfig(seed=0, population=20, iterations=40, restarts=0),
                 structure=EffectStructure(["toy_arm_drag"]))
    assert r.named_params["c_toy"] == pytest.approx(0.015, rel=0.05)
    from furuta_model import PAPER_PARAMS

    assert r.params.alpha == pytest.approx(PAPER_PARAMS.alpha, abs=0.01) and r.structure_name == "paper+toy_arm_drag"


def test_toy_effect_is_screened_and_named_by_discover(toy) -> None:
    from furuta_model import PAPER_PARAMS
    from furuta_model.discrepancy import discover

    ex = _planted_toy(0.015, 4, seed=5)
    r = discover(ex[:-2], ex[-2:], seed=5, max_effects=1, base_x=PAPER_PARAMS.to_array())
    assert "toy_arm_drag" in [c for s in r.steps for c in [s.effect]]  # screened among the defaults
    assert r.named_effects == ("toy_arm_drag",)
    assert r.final.params["c_toy"] == pytest.approx(0.015, rel=0.2)
    # its discovery.json carries the registration: the final model loads where the toy is not registered
    from furuta_model.io.results import model_from_dict

    d = {**r.as_dict(), "ts": 0.002}
    assert [g["identifier"] for g in d["registrations"]] == ["toy_arm_drag"]
    R.unregister(TOY.identifier)
    try:
        m = model_from_dict(d)
        assert m.effects == ("toy_arm_drag",) and R.spec("toy_arm_drag") == TOY
    finally:
        if TOY.identifier not in R.EFFECTS:  # pragma: no cover - the load failed before registering
            R.register(TOY)


def test_toy_effect_runs_in_the_simulator_and_the_predictor(toy, tmp_path) -> None:
    """Through a result.json: the simulator node's engine steps it (the plant's stepper), the blocks are
    its simulation bit for bit, StreamingPredictor runs it sample for sample."""
    from furuta_model import PAPER_PARAMS
    from furuta_model.effects import simulate_with_effects
    from furuta_model.initial_state import pre_sample_state
    from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result
    from furuta_model.plant import make_plant
    from furuta_model.streaming import StreamingPredictor

    path = write_result(model_to_dict(IdentifiedModel.with_effects(PAPER_PARAMS, {"toy_arm_drag": 0.02})), tmp_path)
    m = load_model(path)
    assert (m.structure, m.effects, m.params["c_toy"]) == ("effects", ("toy_arm_drag",), 0.02)
    u = _u(2000)
    ref = simulate_with_effects(PAPER_PARAMS, {"toy_arm_drag": 0.02}, u, x0=(0.0, 0.0, 0.1, 0.0))
    assert np.max(np.abs(ref.theta - simulate_with_effects(PAPER_PARAMS, {}, u, x0=(0.0, 0.0, 0.1, 0.0)).theta)) > 0.1
    plant = make_plant(m)
    np.testing.assert_array_equal(plant.simulate(u, (0.0, 0.0, 0.1, 0.0)).state(), ref.state())
    s = plant.stepper((0.0, 0.0, 0.1, 0.0))
    np.testing.assert_allclose(np.array([s.step(v) for v in u]), ref.state(), rtol=0, atol=1e-12)
    sp = StreamingPredictor(m, ts=0.002)
    out = [sp.update(k * 0.002, u[k], theta=ref.theta[k], beta=ref.beta[k], omega=ref.omega[k],
                     beta_dot=ref.beta_dot[k]) for k in range(u.size)]
    x0 = pre_sample_state(PAPER_PARAMS.alpha, PAPER_PARAMS.a, PAPER_PARAMS.b,
                          (ref.theta[0], ref.omega[0], ref.beta[0], ref.beta_dot[0]), u[0], 0.002)
    ref2 = simulate_with_effects(PAPER_PARAMS, {"toy_arm_drag": 0.02}, u, x0=x0)
    np.testing.assert_allclose([o.theta for o in out], ref2.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose([o.beta for o in out], ref2.beta, rtol=0, atol=1e-12)
    pytest.importorskip("furuta_sim_node")
    from furuta_sim_node.engine import SimConfig, SimEngine

    eng = SimEngine(SimConfig(model=str(path), beta0=0.1, voltage_limit=5.0, mode="lockstep"))
    blk = eng.step_block(u[:700])[0] + eng.step_block(u[700:])[0]
    np.testing.assert_array_equal([o.theta for o in blk], ref.theta)
    eng2 = SimEngine(SimConfig(model=str(path), beta0=0.1, voltage_limit=5.0))
    one = []
    for v in u:
        eng2.command(v)
        one.append(eng2.step()[0].theta)
    np.testing.assert_allclose(one, ref.theta, rtol=0, atol=1e-12)
    # a simulator in its own process (spawned: no registration) makes the registration the file carries
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = pool.submit(_simulate_toy_result_in_a_fresh_process, str(path), u).result(timeout=300)
    np.testing.assert_array_equal(there, ref.state())


def _simulate_toy_result_in_a_fresh_process(path: str, u: np.ndarray) -> np.ndarray:
    from furuta_model import registry
    from furuta_model.io.results import load_model
    from furuta_model.plant import make_plant

    assert TOY.identifier not in registry.EFFECTS  # a spawned worker: no runtime registration
    return make_plant(load_model(path)).simulate(u, (0.0, 0.0, 0.1, 0.0)).state()


def test_toy_effect_is_refused_where_no_kernel_has_its_term(toy) -> None:
    """The multiple-shooting loop steps the physical structure's kernel, whose terms are fixed; a
    free-run registration without a kernel expression is listed, and refused where it would run."""
    import dataclasses

    from furuta_model import PAPER_PARAMS
    from furuta_model.discrepancy import discover, discover_shooting, fit_shooting
    from furuta_model.effects import EffectStructure, full_vector

    exps = _exps()
    for cands in (None, ["toy_arm_drag"]):  # offered by default, so refused by default too
        with pytest.raises(InvalidInputError, match="_ShootData.predict"):
            discover_shooting(exps[:1], exps[1:], candidates=cands)
    with pytest.raises(InvalidInputError, match="_ShootData.predict"):
        fit_shooting("servo", ["toy_arm_drag"], None, None, {}, {})  # type: ignore[arg-type]
    bare = R.register(dataclasses.replace(TOY, identifier="toy_bare", param="c_bare",
                                          free_run=R.FreeRun(0.01, "omega"), shooting=None))
    try:
        assert R.EFFECTS["toy_bare"].index is None
        with pytest.raises(InvalidInputError, match="kernel="):
            EffectStructure(["toy_bare"])
        with pytest.raises(InvalidInputError, match="kernel="):
            full_vector(PAPER_PARAMS, {"c_bare": 0.1})
        for cands in (None, ["toy_bare"]):
            with pytest.raises(InvalidInputError, match="kernel="):
                discover(exps[:1], exps[1:], candidates=cands, base_x=PAPER_PARAMS.to_array())
    finally:
        R.unregister("toy_bare")


def test_unregister_restores_every_view() -> None:
    R.register(TOY)
    R.unregister(TOY.identifier)
    test_derived_views_keep_todays_values()
    with pytest.raises(InvalidInputError, match="runtime"):
        R.unregister("input_delay")


@pytest.mark.parametrize("bad, match", [
    (dict(identifier="input_delay"), "registered already"),
    (dict(param="delay"), "taken"),
    (dict(param="gl"), "taken"),
    (dict(subsystem="motor"), "subsystem"),
    (dict(bounds=(1.0, 0.0)), "bounds"),
    (dict(neutral=2.0), "outside"),
    (dict(free_run=None, shooting=None), "no structure"),
    (dict(shooting=R.Shooting("arm")), "shooting subsystem"),
    (dict(physical=R.Physical(0.1)), "_kernels_real.PHYS_NAMES"),
    (dict(free_run=R.FreeRun(0.01, kernel="-c_toy*omega +")), "not an expression"),
    (dict(free_run=R.FreeRun(0.01, kernel="-c_toy*omega*speed")), "unknown name 'speed'"),
    (dict(free_run=R.FreeRun(0.01, kernel="-c_toy*__import__('os')")), "functions"),
    (dict(free_run=R.FreeRun(0.01, kernel="-omega*abs(omega)")), "does not use its parameter"),
    (dict(free_run=R.FreeRun(0.01, kernel="1 - c_toy*omega")), "vanish"),
    (dict(free_run=R.FreeRun(0.01, kernel="c_toy if omega else 0")), "not allowed"),
    (dict(subsystem="input"), "subsystem 'servo' or 'pendulum'"),
])
def test_bad_registrations_are_refused(bad, match) -> None:
    import dataclasses

    with pytest.raises(InvalidInputError, match=match):
        R.register(dataclasses.replace(TOY, **bad))
    assert "toy_arm_drag" not in R.EFFECTS and R.candidates("free-run")[-1] == "input_offset"


def test_every_kernel_term_has_one_registration() -> None:
    from furuta_model import _kernels_ext as kx
    from furuta_model import _kernels_real as kr
    from furuta_model.discrepancy import SHOOTING_TERMS

    assert {e.param: e.index for e in R.EFFECTS.values()} == kx.PARAM_INDEX
    assert set(R.EFFECT_PARAMS.values()) == set(kr.PHYS_NAMES) - {"a", "b", "gl", "d"}
    for sub, m in R.SHOOTING_EFFECTS.items():
        assert set(m.values()) == SHOOTING_TERMS[sub]
    for s in R.specs():
        if s.physical is not None:
            assert s.neutral == kr.NEUTRAL.get(s.param, 0.0), s.identifier


@pytest.mark.parametrize("sub", ["servo", "pendulum"])
def test_every_listed_shooting_term_changes_the_prediction(sub) -> None:
    """SHOOTING_TERMS is what refuses a registered effect: each parameter it lists must act."""
    from furuta_model.discrepancy import SHOOTING_TERMS, _ShootData

    d = _ShootData(_exps(), sub, 50, None, 0.1)
    base = {"a": -15.0, "b": 37.1, "c_arm": 0.1} if sub == "servo" else {"gl": 24.83, "d": 0.8, "k": 5.4}
    y0 = d.predict(base)
    for name in sorted(SHOOTING_TERMS[sub]):
        sp = R.spec(name)
        v = sp.neutral + 0.1 * (sp.bounds[1] - sp.neutral if sp.bounds[1] > sp.neutral else sp.bounds[0] - sp.neutral)
        if name == "c_arm":
            p = {**base, "c_arm": 0.0}
        else:
            p = {**base, name: v}
        assert np.nanmax(np.abs(d.predict(p) - y0)) > 1e-9, name


def _cost_in_a_fresh_process(s, x, data):  # top level: run by a spawned worker (no registration there)
    from furuta_model import registry

    assert "toy_arm_drag" not in registry.EFFECTS
    return s.cost(x[None], data)


def test_a_structure_with_a_registered_term_runs_in_a_spawned_worker(toy) -> None:
    """identify's process pools spawn their workers: the structure carries its registered expressions,
    so a worker without the registration computes the same costs."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from furuta_model import PAPER_PARAMS
    from furuta_model.effects import EffectStructure
    from furuta_model.structure import PreparedData

    ex = _planted_toy(0.015, 1, seed=3)
    data = PreparedData.from_experiments(ex, memory=50)
    s = EffectStructure(["toy_arm_drag", "input_offset"])
    x = np.r_[PAPER_PARAMS.to_array(), 0.015, 0.0]
    here = s.cost(x[None], data)
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = pool.submit(_cost_in_a_fresh_process, s, x, data).result(timeout=300)
    np.testing.assert_array_equal(there, here)
    # the term acts: the planted value fits the record (its quantisation left) far better than none
    assert here[0, 0] < 0.2 * s.cost(np.r_[PAPER_PARAMS.to_array(), 0.0, 0.0][None], data)[0, 0]


# ------------------------------------------------------------------------------------------------
# a physical term registered as an expression (Physical.kernel): compiled into _kernels_real's source
# (runtime_kernels.physical_kernels), stepped by the closed loop and both shooting protocols, identified
# ------------------------------------------------------------------------------------------------
def _phys_toys() -> tuple[R.EffectSpec, R.EffectSpec]:
    """An arm voltage and a pendulum acceleration the physical kernel already has (``k_th``'s spring,
    ``k_w``'s coupling), registered again as expressions under new names."""
    arm = R.EffectSpec("toy_arm_spring", "toy: the arm spring again", "servo", "k_tt", "V/rad", 0.0, (-2.0, 2.0),
                       "servo input - k_tt*theta", physical=R.Physical(0.0, kernel="-k_tt*theta"))
    pend = R.EffectSpec("toy_velocity_coupling", "toy: the velocity coupling again", "pendulum", "k_wt", "s^-1", 0.0,
                        (-5.0, 5.0), "beta_ddot + k_wt*omega*cos(beta)",
                        physical=R.Physical(0.0, kernel="k_wt*omega*cos(beta)"))
    return arm, pend


@pytest.fixture
def phys_toys():
    arm, pend = _phys_toys()
    R.register(arm)
    R.register(pend)
    try:
        yield arm, pend
    finally:
        R.unregister(pend.identifier)
        R.unregister(arm.identifier)


def _closed_loop_run(truth: dict[str, float], effects: list[str], seed: int, n: int = 3000) -> Experiment:
    """A closed-loop run of the physical model with the QUBE controller (as test_protocols._planted)."""
    from scipy import signal

    from furuta_model import protocols as P
    from furuta_model.controller import PDController

    rng = np.random.default_rng(seed)
    slopes = np.repeat(rng.choice([-0.25, 0.0, 0.25], n // 500 + 1), 500)[:n]
    extras = {"target_theta": np.cumsum(slopes) * 0.002, "target_alpha": np.zeros(n),
              "feedforward": signal.lfilter([0.1], [1, -0.9], np.repeat(rng.uniform(-0.5, 0.5, n // 10 + 1), 10)[:n])}
    src = {"controller": PDController(6.0, 1.8, 30.0, 2.5, 50.0).as_dict()}
    dummy = Experiment("dummy", 0.002, np.zeros(n), np.zeros(n), np.full(n, math.pi), source=src, extras=extras)
    sim = P.ClosedLoop(start_time=0.0, effects=effects)
    th, be, ub, ok = sim.simulate(sim.x_init(truth), dummy, x0=(0.0, 0.0, math.pi + 0.02, 0.0))
    assert ok
    return Experiment(f"cl{seed}", 0.002, ub, th, be, source=src, extras=extras)


_PHYS_TRUTH = {"a": -3.0, "b": 24.0, "gl": 128.0, "d": 0.27, "c_arm": 0.035, "r_react": 0.24, "k_acc": 1.02,
               "k_cf": 1.26}
_PHYS_BASE = ["arm_coulomb_friction", "pendulum_reaction_on_arm", "arm_acceleration_coupling", "centrifugal_term"]


def test_a_physical_term_registered_as_an_expression_runs_in_every_physical_kernel(phys_toys) -> None:
    """The registered arm voltage and pendulum acceleration give the built-in k_th's and k_w's closed
    loop, servo and pendulum shooting and open loop to rounding (they act where the registration says, with its
    sign and units), with no kernel file edited; switched off they are the built-in structure."""
    import pathlib

    from furuta_model import _kernels_real as kr
    from furuta_model import protocols as P

    arm, pend = phys_toys
    assert arm.identifier not in pathlib.Path(kr.__file__).read_text() and kr.N_RT_SERVO == kr.N_RT_PEND == 0
    assert P.EFFECT_PARAMS[arm.identifier] == "k_tt" and P.DEFAULT_BOUNDS["k_wt"] == (-5.0, 5.0)
    assert arm.identifier not in P.ALL_EFFECTS  # a runtime term is switched on by name, not by default
    toy = P.PhysicalStructure(effects=_PHYS_BASE + [pend.identifier, arm.identifier])
    ref = P.PhysicalStructure(effects=_PHYS_BASE + ["arm_spring", "arm_velocity_coupling"])
    assert toy.names == P.PHYS_NAMES + ("k_tt", "k_wt") and toy.servo_names[-1] == "k_tt"
    assert toy.pend_names[-1] == "k_wt" and toy.kernels is not kr and ref.kernels is kr
    run = _closed_loop_run(_PHYS_TRUTH, _PHYS_BASE, seed=4)
    v = dict(_PHYS_TRUTH)
    cases = [(P.ClosedLoop, {"start_time": 0.5}), (P.ShootingServo, {}), (P.ShootingPendulum, {})]
    for cls, kw in cases:
        a, b = cls(structure=toy, **kw), cls(structure=ref, **kw)
        xa = a.x_init(v | {"k_tt": 0.3, "k_wt": 0.6})
        xb = b.x_init(v | {"k_th": 0.3, "k_w": 0.6})
        assert len(xa) == len(xb)
        pa, pb, p0 = a.predict(xa, run), b.predict(xb, run), b.predict(b.x_init(v), run)
        got, want, off = (np.c_[t.theta, t.beta] for t in (pa, pb, p0))
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-9, err_msg=cls.__name__)
        assert np.nanmax(np.abs(want - off)) > 1e-3, cls.__name__  # the terms act
        np.testing.assert_allclose(a.cost(xa[None], [run]), b.cost(xb[None], [run]), rtol=1e-9)
        # switched off (neutral), the toy structure is the built-in one
        x0a = a.x_init(v | {"k_tt": 0.0, "k_wt": 0.0})
        np.testing.assert_allclose(a.cost(x0a[None], [run]), b.cost(b.x_init(v)[None], [run]), rtol=1e-12)
    # the open loop of the same kernels (protocols.FreeRun over the physical structure)
    fa, fb = P.FreeRun(toy), P.FreeRun(ref)
    va, vb = v | {"k_tt": 0.3, "k_wt": 0.6}, v | {"k_th": 0.3, "k_w": 0.6}
    ta = fa.predict(np.array([va.get(n, toy.values[n]) for n in fa.param_names]), run, (0.0, 0.0, math.pi + 0.02, 0.0))
    tb = fb.predict(np.array([vb.get(n, ref.values[n]) for n in fb.param_names]), run, (0.0, 0.0, math.pi + 0.02, 0.0))
    assert np.all(np.isfinite(ta.theta))
    np.testing.assert_allclose(np.c_[ta.theta, ta.beta], np.c_[tb.theta, tb.beta], rtol=0, atol=1e-9)


def test_a_physical_term_registered_as_an_expression_is_identified(phys_toys) -> None:
    """identify(ClosedLoop) over a structure with the registered arm term recovers its planted value."""
    import warnings

    from furuta_model import protocols as P
    from furuta_model.identification import IdentificationConfig, identify

    arm, _ = phys_toys
    truth = _PHYS_TRUTH | {"k_tt": 0.25}
    eff = _PHYS_BASE + [arm.identifier]
    data = [_closed_loop_run(truth, eff, seed=s) for s in (5, 6)]
    s = P.PhysicalStructure(effects=["arm_acceleration_coupling", arm.identifier],
                            fixed={k: truth[k] for k in ("c_arm", "r_react", "k_cf")},
                            bounds={"gl": (100.0, 160.0), "b": (15.0, 35.0), "a": (-10.0, -0.5), "d": (0.0, 1.0)})
    cl = P.ClosedLoop(structure=s, start_time=0.5)
    assert cl.param_names == ("a", "b", "gl", "d", "k_acc", "k_tt")
    start = cl.x_init({n: truth[n] * f for n, f in zip(cl.param_names, (1.08, 0.93, 1.05, 0.9, 1.04, 0.6))})
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = identify(data[:1], data[1:], IdentificationConfig(optimizer="none", polish_max_nfev=60, seed=0),
                     structure=cl, x_init=start)
    for k in cl.param_names:
        assert r.named_params[k] == pytest.approx(truth[k], rel=2e-2), k
    assert r.protocol == "closed-loop"


def test_a_physical_structure_with_a_registered_term_runs_in_a_spawned_worker(phys_toys) -> None:
    """A closed loop over a structure with registered physical terms, pickled into a spawned worker
    that has no registration, computes the same costs (the structure keeps its registrations)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from furuta_model import protocols as P

    arm, pend = phys_toys
    cl = P.ClosedLoop(effects=_PHYS_BASE + [arm.identifier, pend.identifier], start_time=0.5)
    run = _closed_loop_run(_PHYS_TRUTH, _PHYS_BASE, seed=7, n=1500)
    x = cl.x_init(_PHYS_TRUTH | {"k_tt": 0.3, "k_wt": 0.6})
    here = cl.cost(x[None], [run])
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = pool.submit(_physical_cost_in_a_fresh_process, cl, x, run).result(timeout=300)
    np.testing.assert_array_equal(there, here)
    assert np.isfinite(here).all() and not np.array_equal(here, cl.cost(cl.x_init(_PHYS_TRUTH)[None], [run]))


def _physical_cost_in_a_fresh_process(cl: Any, x: np.ndarray, run: Experiment) -> np.ndarray:
    from furuta_model import registry

    assert "toy_arm_spring" not in registry.EFFECT_PARAMS  # a spawned worker: no runtime registration
    return cl.cost(x[None], [run])


def test_a_physical_term_registered_as_an_expression_runs_in_the_plant_and_the_predictor(phys_toys, tmp_path) -> None:
    """A physical model naming the registered terms (a result.json) loads where the registration is made,
    and its plant (the simulator's open loop, its stepper, the predictors' closed loop) steps the terms:
    the protocols' kernels bit for bit, the built-in k_th / k_w model to rounding; without the
    registration it does not load."""
    from furuta_model import protocols as P
    from furuta_model.errors import DataError
    from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result
    from furuta_model.plant import PhysicalPlant, make_plant
    arm, pend = phys_toys
    s = P.PhysicalStructure(effects=_PHYS_BASE + [pend.identifier, arm.identifier])
    ref = P.PhysicalStructure(effects=_PHYS_BASE + ["arm_spring", "arm_velocity_coupling"])
    v = _PHYS_TRUTH | {"k_tt": 0.3, "k_wt": 0.6}
    vr = _PHYS_TRUTH | {"k_th": 0.3, "k_w": 0.6}
    full = s.full_vector([v[n] for n in s.param_names])
    values = dict(zip(s.names, map(float, full)))
    m = IdentifiedModel("physical", values, s.identifiers, 0.002, None, None, "toy")
    path = write_result(model_to_dict(m), tmp_path)
    back = load_model(path)
    plant = make_plant(back)
    assert isinstance(plant, PhysicalPlant) and plant.terms == (arm, pend)
    np.testing.assert_array_equal(plant.p, full)
    run = _closed_loop_run(_PHYS_TRUTH, _PHYS_BASE, seed=8, n=2000)
    x0 = (0.0, 0.0, math.pi + 0.02, 0.0)
    tr = plant.simulate(run.u, x0)
    proto = P.FreeRun(s).predict(np.array([v[n] for n in s.param_names]), run, x0)
    np.testing.assert_array_equal(np.c_[tr.theta, tr.beta], np.c_[proto.theta, proto.beta])
    st = plant.stepper(x0)
    np.testing.assert_array_equal(np.array([st.step(u) for u in run.u]), tr.state())
    rp_model = IdentifiedModel("physical", dict(zip(ref.names, map(float, ref.full_vector(
        [vr[n] for n in ref.param_names])))), ref.identifiers, 0.002, None, None, "ref")
    rp = make_plant(rp_model)
    np.testing.assert_allclose(tr.state(), rp.simulate(run.u, x0).state(), rtol=0, atol=1e-9)
    # the predictors' closed loop (the plant with the run's controller): the built-in model's to rounding
    from furuta_model.controller import PDController

    ctrl = PDController(6.0, 1.8, 30.0, 2.5, 50.0)
    outs = []
    for mm in (back, rp_model):
        pc = make_plant(mm, controller=ctrl)
        n = 1500
        th, be, ub = np.empty(n), np.empty(n), np.empty(n)
        ex = {k: np.ascontiguousarray(run.extras[k][:n]) for k in ("feedforward", "target_theta", "target_alpha")}
        assert pc.call(np.ascontiguousarray(run.u[:n]), ex["feedforward"], ex["target_theta"], ex["target_alpha"],
                       x0, (0.0, 0.0, 0.0, 0.0), th, be, ub)
        outs.append(np.c_[th, be][pc.delay_samples:])
    np.testing.assert_allclose(outs[0], outs[1], rtol=0, atol=1e-9)
    # the file carries the runtime registrations it uses: a process without them makes them from it
    import json

    d = json.loads(path.read_text())
    assert [r["identifier"] for r in d["structure"]["registrations"]] == [pend.identifier, arm.identifier]
    R.unregister(pend.identifier)
    try:
        again = make_plant(load_model(path))
        assert R.spec(pend.identifier) == pend  # registered from the file, the same registration
        np.testing.assert_array_equal(again.simulate(run.u, x0).state(), tr.state())
    finally:
        if pend.identifier in R.EFFECT_PARAMS and R.spec(pend.identifier) != pend:  # pragma: no cover
            R.unregister(pend.identifier)
        if pend.identifier not in R.EFFECT_PARAMS:  # pragma: no cover - the load failed before registering
            R.register(pend)
    # without the record it does not load; with another term under the same name neither
    bare = {**d, "structure": {k: v for k, v in d["structure"].items() if k != "registrations"}}
    with pytest.raises(DataError, match="registered at runtime"):
        R.unregister(pend.identifier)
        try:
            load_model(write_result(bare, tmp_path / "bare"))
        finally:
            R.register(pend)
    other = json.loads(json.dumps(d))
    other["structure"]["registrations"][0]["physical"]["kernel"] = "2*k_wt*omega*cos(beta)"
    with pytest.raises(DataError, match="registered here differently"):
        load_model(write_result(other, tmp_path / "other"))


def test_a_result_json_with_a_runtime_term_runs_in_a_process_without_its_registration(phys_toys, tmp_path) -> None:
    """A simulator or predictor in its own process (a spawned one here, with no registration made)
    loads a physical result.json naming a runtime-registered term and simulates what this process does."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    from furuta_model import protocols as P
    from furuta_model.io.results import IdentifiedModel, load_model, model_to_dict, write_result
    from furuta_model.plant import make_plant

    arm, pend = phys_toys
    s = P.PhysicalStructure(effects=_PHYS_BASE + [arm.identifier, pend.identifier])
    v = _PHYS_TRUTH | {"k_tt": 0.3, "k_wt": 0.6}
    values = dict(zip(s.names, map(float, s.full_vector([v[n] for n in s.param_names]))))
    path = write_result(model_to_dict(IdentifiedModel("physical", values, s.identifiers, 0.002, None, None, "toy")),
                        tmp_path)
    u = _closed_loop_run(_PHYS_TRUTH, _PHYS_BASE, seed=9, n=1200).u
    x0 = (0.0, 0.0, math.pi + 0.02, 0.0)
    here = make_plant(load_model(path)).simulate(u, x0).state()
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        there = pool.submit(_simulate_result_in_a_fresh_process, str(path), u, x0).result(timeout=300)
    np.testing.assert_array_equal(there, here)


def _simulate_result_in_a_fresh_process(path: str, u: np.ndarray, x0: tuple[float, ...]) -> np.ndarray:
    from furuta_model import registry
    from furuta_model.io.results import load_model
    from furuta_model.plant import make_plant

    assert "toy_arm_spring" not in registry.EFFECT_PARAMS  # a spawned worker: no runtime registration
    return make_plant(load_model(path)).simulate(u, x0).state()


@pytest.mark.parametrize("phys, match", [
    (R.Physical(0.0, kernel="-k_tt*theta +"), "not an expression"),
    (R.Physical(0.0, kernel="1 - k_tt*theta"), "vanish"),
    (R.Physical(0.0, kernel="-theta"), "does not use its parameter"),
    (R.Physical(0.0, kernel="-k_tt*speed"), "unknown name 'speed'"),
    (R.Physical(5.0, kernel="-k_tt*theta"), "nominal"),
])
def test_bad_physical_terms_are_refused(phys, match) -> None:
    import dataclasses

    arm, _ = _phys_toys()
    with pytest.raises(InvalidInputError, match=match):
        R.register(dataclasses.replace(arm, physical=phys))
    with pytest.raises(InvalidInputError, match="unknown name 'u'"):  # the pendulum's shooting has no input
        R.register(dataclasses.replace(_phys_toys()[1], physical=R.Physical(0.0, kernel="k_wt*u")))
    with pytest.raises(InvalidInputError, match="taken"):
        R.register(dataclasses.replace(arm, param="k_th"))
    assert arm.identifier not in R.EFFECT_PARAMS


def _phys_drag() -> R.EffectSpec:
    """An arm drag no shooting registration has (the physical structure's c_q has none), registered as
    a physical expression with a servo shooting host."""
    return R.EffectSpec("toy_arm_sq_drag", "toy: quadratic arm drag", "servo", "c_qt", "V s^2/rad^2", 0.0,
                        (0.0, 0.5), "servo input - c_qt*omega*|omega|",
                        physical=R.Physical(0.0, kernel="-c_qt*omega*abs(omega)"), shooting=R.Shooting("servo"))


@pytest.fixture
def phys_drag():
    s = R.register(_phys_drag())
    try:
        yield s
    finally:
        R.unregister(s.identifier)


def test_a_physical_term_registered_as_an_expression_is_named_by_discover_shooting(phys_drag) -> None:
    """furuta-discover's shooting loop offers the registered physical term (its parameter on the
    loop protocol's structure), names it on closed-loop data where it is planted, recovers its value,
    and does not name it where it is not."""
    from furuta_model.discrepancy import _ShootData, discover_shooting

    sp = phys_drag
    assert sp.identifier in R.candidates("multiple-shooting")
    base = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0}
    value = float(np.random.default_rng(41).uniform(0.03, 0.08))
    cands = ["arm_acceleration_coupling", "arm_coulomb_friction", sp.identifier]
    for planted, seeds in ((True, (41, 42, 43)), (False, (44, 45, 46))):
        truth = base | ({"c_qt": value} if planted else {})
        eff = ["arm_acceleration_coupling"] + ([sp.identifier] if planted else [])
        exps = [_closed_loop_run(truth, eff, seed=s, n=5000) for s in seeds]
        d = _ShootData(exps[:1], "servo", 100, None, 0.5)
        assert d.protocol.param_names[-1] == "c_qt"
        res = discover_shooting(exps[:2], exps[2:], max_effects=3, candidates=cands)
        if planted:
            assert res.named_effects == ("arm_acceleration_coupling", sp.identifier)
            assert abs(res.final["servo"].params["c_qt"] - value) < 0.2 * value
            assert res.as_dict()["effect_library"][sp.identifier]["param"] == "c_qt"
            assert res.closed_loop is not None and res.closed_loop["final"]["theta_fit"] > res.closed_loop["base"][
                "theta_fit"]
        else:
            assert res.named_effects == ("arm_acceleration_coupling",)


def test_a_physical_term_registered_as_an_expression_is_identified_on_real_data_configs(phys_drag, tmp_path) -> None:
    """RealDataConfig.effects takes the registered physical term: identify_real fits its parameter,
    real_result_to_dict records it after PHYS_NAMES (the structure's own names) and load_model reads
    the result.json back with it."""
    import json
    import warnings

    from furuta_model import protocols as P
    from furuta_model.io.results import load_model, real_result_to_dict, write_result

    sp = phys_drag
    value = 0.05
    truth = {"a": -2.0, "b": 22.0, "gl": 120.0, "d": 0.3, "k_acc": 1.0, "c_qt": value}
    eff = ("arm_acceleration_coupling", sp.identifier)
    exps = [_closed_loop_run(truth, list(eff), seed=s, n=4000) for s in (51, 52, 53)]
    cfg = P.RealDataConfig(effects=eff, start_time=0.5, curriculum=(500, None), max_nfev=20)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        res = P.identify_real(exps[:2], exps[2:], cfg)
    assert res.fits["closed_loop"].params["c_qt"] == pytest.approx(value, rel=0.1)
    d = real_result_to_dict(res, train=exps[:2], test=exps[2:])
    st = d["structure"]
    assert st["param_names"] == list(P.PHYS_NAMES) + ["c_qt"] and st["effects"] == list(eff)
    fitted = res.fits["closed_loop"].params["c_qt"]
    assert d["params"]["c_qt"] == st["values"]["c_qt"] == fitted
    m = load_model(write_result(json.loads(json.dumps(d, default=float)), tmp_path))
    assert m.physical_terms() == (sp,) and m.params["c_qt"] == d["params"]["c_qt"]
    v = m.vector()
    assert v.shape == (len(P.PHYS_NAMES) + 1,) and v[-1] == d["params"]["c_qt"]
    np.testing.assert_array_equal(v[:-1], [st["values"][n] for n in P.PHYS_NAMES])
