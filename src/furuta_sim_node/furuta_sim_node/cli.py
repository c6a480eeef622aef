"""Console-script entry points of the nodes: ``--help`` and ``--version`` without starting ROS
(see :mod:`furuta_model.cli`); everything else goes to the node's ``main``."""
from __future__ import annotations

from furuta_model.cli import run_versioned


def furuta_sim() -> int:
    return run_versioned("furuta_sim", "furuta_sim_node.sim_node", node=True)


def furuta_excite() -> int:
    return run_versioned("furuta_excite", "furuta_sim_node.excite_node", node=True)
