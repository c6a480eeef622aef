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


def register(names) -> list[str]:
    """Register the named terms (already registered ones are skipped); returns the unknown names."""
    bad = [n for n in names if n not in TERMS]
    for n in names:
        if n in TERMS and n not in R.EFFECT_PARAMS:
            R.register(TERMS[n])
    return bad
