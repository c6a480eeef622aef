"""The free run as a protocol object over any structure of the family (:class:`FreeRun`).

The free run (the paper's protocol, output error of Eq. 13): the structure simulated from each
record's first-sample state, driven by the logged voltage alone, scored from the transient on.
On a structure of the GL scheme (:class:`~furuta_model.effects.EffectStructure`,
:class:`~furuta_model.structure.PaperStructure`) it is that structure's own compiled cost and
trajectories, unchanged; on the physical structure (explicit scheme) it is the plant alone,
:func:`furuta_model._kernels_real.open_loop_sim`. Either way it is a
:class:`~furuta_model.structure.ModelStructure` (the global search of
:func:`furuta_model.identification.identify`) with ``residuals`` (the least squares of
:func:`furuta_model.protocols.fit`), and :class:`~furuta_model.structure.MultipleShooting` wraps it
for restarts every H samples.
"""
from __future__ import annotations

import math
from typing import Any, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import InvalidInputError
from ..experiment import Experiment
from ..family import Structure
from ..hybrid import Trajectory
from ..metrics import DEFAULT_TRANSIENT
from ..params import DEFAULT_MEMORY, FurutaParams
from ..structure import PreparedData, output_residuals
from .physical import PhysicalStructure


class _OverStructure:
    """The part of the ModelStructure interface a protocol takes from its structure (``self.structure``)
    within its own ``self.bounds``: shared by :class:`FreeRun` and the GL closed loop."""

    structure: Any
    bounds: NDArray[np.float64]

    def to_dict(self, x: ArrayLike) -> dict[str, float]:
        return self.structure.to_dict(x)  # type: ignore[no-any-return]

    def base_params(self, x: ArrayLike) -> FurutaParams:
        return self.structure.base_params(x)  # type: ignore[no-any-return]

    def x_init(self, values: Any = None) -> NDArray[np.float64]:
        """The structure's start vector (:meth:`~furuta_model.family.Structure.x_init`) within these bounds."""
        return np.clip(self.structure.x_init(values), self.bounds[:, 0], self.bounds[:, 1])


class FreeRun(_OverStructure):
    """Free-run output error (the paper's protocol) of ``structure``.

    Parameters
    ----------
    structure : Structure
        Any member of the family (GL scheme: its own kernels; explicit scheme: the open-loop plant).
    memory : int or None
        GL memory M of data packed from a list of experiments (GL scheme only; default
        :data:`~furuta_model.params.DEFAULT_MEMORY`); :class:`PreparedData` carries its own.
    transient : float
        Leading seconds not scored, for data packed from a list of experiments.
    w_theta, w_beta : float
        Weights of Eq. 13, likewise.

    Examples
    --------
    >>> FreeRun(PhysicalStructure(effects=[])).param_names
    ('a', 'b', 'gl', 'd')
    """

    protocol = "free-run"

    def __init__(self, structure: Structure, *, memory: int | None = DEFAULT_MEMORY,
                 transient: float = DEFAULT_TRANSIENT, w_theta: float = 1.0, w_beta: float = 3.0) -> None:
        if not isinstance(structure, Structure):
            raise InvalidInputError(f"FreeRun takes a structure of the family (furuta_model.family.Structure), "
                                    f"got {type(structure).__name__}")
        if structure.scheme not in ("gl", "explicit"):
            raise InvalidInputError(f"FreeRun: no free run for scheme {structure.scheme!r}")
        self.structure = structure
        self.explicit = structure.scheme == "explicit"
        self.name: str = f"{structure.name}+free-run" if self.explicit else structure.name
        self.param_names: tuple[str, ...] = tuple(structure.param_names)
        self.bounds: NDArray[np.float64] = np.array(structure.bounds, dtype=np.float64)
        self.memory = memory
        self.start_time = float(transient)
        self.w_theta, self.w_beta = float(w_theta), float(w_beta)
        self._packed: tuple[Any, PreparedData] | None = None

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_packed"] = None
        return d

    def prepared(self, data: Any) -> PreparedData:
        """``data`` as :class:`PreparedData` (a list of experiments packed with this protocol's
        memory, transient and weights, cached for the last list)."""
        if isinstance(data, PreparedData):
            return data
        if self._packed is not None and self._packed[0] is data:
            return self._packed[1]
        exps = (data,) if isinstance(data, Experiment) else tuple(data)
        p = PreparedData.from_experiments(exps, memory=self.memory, transient=self.start_time,
                                          w_theta=self.w_theta, w_beta=self.w_beta)
        self._packed = (data, p)
        return p

    # -- the ModelStructure interface
    def describe(self) -> dict[str, Any]:
        """What a result records about the structure and protocol."""
        return {"name": self.name, "protocol": self.protocol, "structure": self.structure.describe_structure(),
                "param_names": list(self.param_names),
                "bounds": {n: list(map(float, b)) for n, b in zip(self.param_names, self.bounds)},
                "memory": None if self.explicit else self.memory, "start_time": self.start_time,
                "w_theta": self.w_theta, "w_beta": self.w_beta}

    def _sets(self, X: ArrayLike) -> NDArray[np.float64]:
        X = np.atleast_2d(np.asarray(X, dtype=np.float64))
        if X.ndim != 2 or X.shape[1] != len(self.param_names):
            raise InvalidInputError(f"{self.name}: X must have shape (n, {len(self.param_names)}) in order "
                                    f"{self.param_names}, got {X.shape}")
        return X

    def _plant(self, x: NDArray[np.float64], u: NDArray[np.float64], x0: Sequence[float], ts: float
               ) -> tuple[tuple[NDArray[np.float64], ...], bool]:
        """The explicit scheme's open loop from ``x0`` at sample 0: (theta, omega, beta, beta_dot), ok."""
        assert isinstance(self.structure, PhysicalStructure)
        p = self.structure.full_vector(x, self.param_names)
        n = u.size
        out = tuple(np.full(n, np.nan) for _ in range(4))
        kr = self.structure.kernels
        if not kr.valid(p, ts):
            return out, False
        ok = bool(kr.open_loop_sim(p, np.ascontiguousarray(u, dtype=np.float64), float(x0[0]), float(x0[1]),
                                   float(x0[2]), float(x0[3]), 0, ts, *out))
        return out, ok

    @property
    def accepts_above(self) -> bool:
        """Whether :meth:`cost` passes ``above`` on (the GL scheme's structure's early abandon)."""
        return not self.explicit and bool(getattr(self.structure, "accepts_above", False))

    def cost(self, X: ArrayLike, data: Any, x0: ArrayLike | None = None, *,
             above: float = np.inf) -> NDArray[np.float64]:
        """Eq. 13 per (parameter set, experiment) ``(n, E)``; inf when invalid or diverged. ``above``
        (:attr:`accepts_above`): the structure's exact early abandon, ignored otherwise."""
        data = self.prepared(data)
        if not self.explicit:
            if above < np.inf and self.accepts_above:
                return self.structure.cost(X, data, x0, above=above)  # type: ignore[attr-defined,no-any-return]
            return self.structure.cost(X, data, x0)  # type: ignore[attr-defined,no-any-return]
        X = self._sets(X)
        X0 = data.x0_batch(X.shape[0], x0)
        out = np.empty((X.shape[0], data.n_experiments))
        for i in range(X.shape[0]):
            for e in range(data.n_experiments):
                n, k = int(data.lengths[e]), int(data.start[e])
                (th, _, be, _), ok = self._plant(X[i], data.U[e, :n], X0[i, e], data.ts)
                c = (data.w_theta * float(np.sum((th[k:] - data.Yth[e, k:n]) ** 2))
                     + data.w_beta * float(np.sum((be[k:] - data.Ybe[e, k:n]) ** 2))) if ok else math.inf
                out[i, e] = c if math.isfinite(c) else math.inf
        return out

    def trajectories(self, X: ArrayLike, data: Any, x0: ArrayLike | None = None
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Predicted theta and beta ``(n, E, Nmax)``, NaN-padded (and where invalid or diverged)."""
        data = self.prepared(data)
        if not self.explicit:
            return self.structure.trajectories(X, data, x0)  # type: ignore[attr-defined,no-any-return]
        X = self._sets(X)
        X0 = data.x0_batch(X.shape[0], x0)
        shape = (X.shape[0], data.n_experiments, data.U.shape[1])
        th, be = np.full(shape, np.nan), np.full(shape, np.nan)
        for i in range(X.shape[0]):
            for e in range(data.n_experiments):
                n = int(data.lengths[e])
                (t, _, b, _), _ok = self._plant(X[i], data.U[e, :n], X0[i, e], data.ts)
                th[i, e, :n], be[i, e, :n] = t, b
        return th, be

    def predict(self, x: ArrayLike, exp: Experiment, x0: Sequence[float] | None = None, *,
                memory: int | None = DEFAULT_MEMORY) -> Trajectory:
        """Free run of one experiment from ``x0`` (default ``exp.x0``); ``memory``: GL scheme only."""
        if not self.explicit:
            return self.structure.predict(x, exp, x0, memory=memory)  # type: ignore[attr-defined,no-any-return]
        x = self._sets(x)[0]
        (th, om, be, bd), ok = self._plant(x, exp.u, exp.x0 if x0 is None else tuple(x0), float(exp.ts))
        return Trajectory(exp.t, exp.u.copy(), th, om, be, bd, float(exp.ts), None, not ok)

    def residuals(self, x: ArrayLike, data: Any) -> NDArray[np.float64]:
        """Weighted prediction errors over the counted samples (for least squares, :func:`fit`)."""
        return output_residuals(self, x, self.prepared(data))
