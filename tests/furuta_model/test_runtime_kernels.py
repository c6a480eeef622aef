"""Free-run terms registered as expressions (furuta_model.runtime_kernels): the small language is
checked, the generated kernels are _kernels_ext's own source with only the hook block replaced, and
they are cached on disk: a second process with the same registration compiles nothing."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

from furuta_model import _kernels_ext as kx
from furuta_model import runtime_kernels as rk
from furuta_model.errors import InvalidInputError


def test_a_term_evaluates_as_written() -> None:
    st = {"theta": 0.3, "omega": -2.0, "beta": 1.1, "beta_dot": 3.0, "u": 1.5}
    v = rk.evaluate_term("-c*omega*abs(omega) + c*sin(beta)**2 - c*sg(beta_dot, 0.05)", "c", 0.5, st)
    assert v == pytest.approx(-0.5 * -2.0 * 2.0 + 0.5 * math.sin(1.1) ** 2 - 0.5 * 3.0 / math.sqrt(9.0 + 0.0025))
    for bad, match in (("c*", "not an expression"), ("c*x", "unknown name"), ("c < omega", "not allowed"),
                       ("open(c)", "functions"), ("sin(c, omega)", "argument"), ("omega", "does not use"),
                       ("c*'a'", "numbers"), ("c % omega", "operator"), ("sin", "unknown name")):
        with pytest.raises(InvalidInputError, match=match):
            rk.check_term(bad, "c")


def test_generated_kernels_are_the_shipped_source_with_the_hook_block() -> None:
    from furuta_model.registry import EffectSpec, FreeRun

    t = EffectSpec("toy_gen", "toy", "pendulum", "c_gen", "rad/s^2", 0.0, (0.0, 1.0), "-c_gen*beta_dot",
                   free_run=FreeRun(0.01, kernel="-c_gen*beta_dot"))
    src = rk._source([t])
    shipped = Path(kx.__file__).read_text()
    head, tail = shipped.split(rk._BEGIN)[0], shipped.split(rk._END)[1].split("\n", 1)[1]
    assert src.startswith(head.replace("from ._kernels import", "from furuta_model._kernels import"))
    assert src.endswith(tail)
    assert f"x_acc = x_acc + (-p[{kx.N_FULL}] * beta_dot)" in src and "N_RUNTIME = 1" in src


_SCRIPT = """
import numpy as np
from furuta_model import PAPER_PARAMS, registry as R
from furuta_model.effects import simulate_with_effects
from furuta_model import runtime_kernels as rk
R.register(R.EffectSpec("toy_cache", "toy", "servo", "c_cache", "V", 0.0, (0.0, 1.0), "-c_cache*omega*abs(omega)",
                        free_run=R.FreeRun(0.01, kernel="-c_cache*omega*abs(omega)")))
tr = simulate_with_effects(PAPER_PARAMS, {"toy_cache": 0.02}, np.sin(np.arange(500) * 0.02))
k = rk.kernels(R.runtime_terms()).simulate_ext_into
print(len(k.stats.cache_hits), len(k.stats.cache_misses), float(tr.theta[-1]))
"""


def test_a_second_process_loads_the_compiled_terms_from_the_cache(tmp_path) -> None:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    runs = [subprocess.run([sys.executable, "-c", _SCRIPT], env=env, capture_output=True, text=True, timeout=300)
            for _ in range(2)]
    for r in runs:
        assert r.returncode == 0, r.stderr[-2000:]
    (h1, m1, th1), (h2, m2, th2) = (r.stdout.split() for r in runs)
    assert (h1, m1) == ("0", "1") and (h2, m2) == ("1", "0") and th1 == th2
    assert len(list((tmp_path / "cache" / "furuta_terms").glob("_kx_terms_*.py"))) == 1
