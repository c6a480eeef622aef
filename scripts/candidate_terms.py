"""Physical terms tried on the real runs that the library does not hold (issue 14, docs/real-data.md).

Each is one registration, ``registry.Physical(kernel="<expression>")``, made at runtime by the
scripts that take ``--register NAME`` (``scripts/cv_real_structure.py``), so the cross-validation
that judged it can be re-run. A term that cross-validation adopts moves into the library
(``furuta_model.registry``'s ``_BUILTIN``) with a planted-effect test. A rejected one stays here: it
adds nothing to the library's views or to the outputs of ``furuta-discover``.
"""
from __future__ import annotations

from furuta_model import registry as R

#: ``{identifier: EffectSpec}``
TERMS: dict[str, R.EffectSpec] = {
    # The servo's multiple-shooting equation error of the training runs, regressed on candidate
    # columns, had the pendulum angle as its largest position-like column on the controller-2 runs.
    # Tried by cross-validation over the training runs, not adopted (docs/real-data.md, "Two controllers").
    "arm_pendulum_torque": R.EffectSpec(
        "arm_pendulum_torque", "a torque on the arm that grows with the pendulum's angle", "servo", "k_tb", "V", 0.0,
        (-10.0, 10.0), "servo input + k_tb*sin(beta)", physical=R.Physical(0.0, kernel="k_tb*sin(beta)")),
}
# A tilted base shifts the pendulum's upright, and pulls the arm, as sinusoids of the arm angle
# (gravity's horizontal part along the pendulum's plane is g eps sin(psi - theta)); the library's
# base_tilt (g_th theta) and arm_spring (k_th theta) are their first-order terms. These are the
# second-order (cos theta - 1) and third-order (sin theta - theta) remainders, near the upright
# (-gl sin(beta - delta) ~ -gl sin(beta) + gl delta cos(beta)). Tried by cross-validation over the
# training runs, not adopted (docs/real-data.md, "Tried: a tilted base as a sinusoid of the arm angle").
# Each: (identifier, what, subsystem, parameter, unit, bound, expression); the pendulum's an
# acceleration added to beta_ddot, the arm's a voltage added to its drive
_TILT = (("tilt_cos", "upright shift, its (cos theta - 1) part", "pendulum", "g_tc", "rad/s^2", 40.0,
          "g_tc*(cos(theta) - 1)*cos(beta)"),
         ("tilt_sin", "upright shift, its (sin theta - theta) part", "pendulum", "g_ts", "rad/s^2", 40.0,
          "g_ts*(sin(theta) - theta)*cos(beta)"),
         ("arm_tilt_cos", "pull on the arm, its (cos theta - 1) part", "servo", "k_tc", "V", 3.0,
          "k_tc*(cos(theta) - 1)"),
         ("arm_tilt_sin", "pull on the arm, its (sin theta - theta) part", "servo", "k_ts", "V", 3.0,
          "k_ts*(sin(theta) - theta)"))
TERMS.update({ident: R.EffectSpec(ident, f"a tilted base's {what}", sub, par, unit, 0.0, (-bound, bound),
                                  ("beta_ddot + " if sub == "pendulum" else "servo input + ") + expr,
                                  physical=R.Physical(0.0, kernel=expr))
              for ident, what, sub, par, unit, bound, expr in _TILT})


def register(names) -> list[str]:
    """Register the named terms (already registered ones are skipped); returns the unknown names."""
    bad = [n for n in names if n not in TERMS]
    for n in names:
        if n in TERMS and n not in R.EFFECT_PARAMS:
            R.register(TERMS[n])
    return bad
