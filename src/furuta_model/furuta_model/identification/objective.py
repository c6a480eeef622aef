"""The objective of the identification (:class:`Objective`): the structure's parameters plus
nuisance initial states, with a per-experiment drift eliminated by variable projection.
"""
from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..structure import ModelStructure, PreparedData, batch_outputs
from .config import STATE_NAMES, _DEFAULT_X0_SPAN


_NAN_PENALTY = 10.0  # rad: residual that replaces a diverged/invalid prediction sample in the polish



class Objective:
    """Eq. 13 over prepared data as a function of one vector ``v = [p | x0 nuisances]``.

    Picklable (a top-level class), so process pools and dask can evaluate it. ``v`` holds the
    structure's ``d`` parameters (unless ``p_fixed`` is given) followed by, if ``x0_free`` is
    non-empty, ``len(x0_free)`` initial-state entries per experiment (experiment-major). With
    ``drift_order >= 0`` a polynomial of that order in t is removed from every experiment's beta
    residual by least squares (variable projection), so the drift costs no search dimensions.

    Parameters
    ----------
    structure : ModelStructure
    data : PreparedData
    x0_free : sequence of state names
        Initial-state entries estimated per experiment ("theta", "omega", "beta", "beta_dot").
    x0_span : mapping name -> half-width
        Box around the measured initial state (rad, rad/s).
    drift_order : int
        -1 off; else the polynomial order of the beta drift.
    p_fixed : array, optional
        Structure parameters held fixed (then ``v`` is only the nuisances).
    bounds : array (d, 2), optional
        Structure parameter bounds (default ``structure.bounds``).
    """

    def __init__(self, structure: ModelStructure, data: PreparedData, *, x0_free: Sequence[str] = (),
                 x0_span: Mapping[str, float] | None = None, drift_order: int = -1,
                 p_fixed: ArrayLike | None = None, bounds: ArrayLike | None = None) -> None:
        self.structure = structure
        self.data = data
        self.x0_idx = np.array([STATE_NAMES.index(s) for s in x0_free], dtype=np.int64)
        span = dict(_DEFAULT_X0_SPAN)
        span.update(x0_span or {})
        self.x0_span = np.array([span[STATE_NAMES[i]] for i in self.x0_idx])
        self.drift_order = int(drift_order)
        self.p_fixed = None if p_fixed is None else np.asarray(p_fixed, dtype=np.float64).ravel()
        pb = np.asarray(structure.bounds if bounds is None else bounds, dtype=np.float64)
        self.d = len(structure.param_names)
        E = data.n_experiments
        nb = [] if self.p_fixed is not None else [pb]
        if self.x0_idx.size:
            centre = data.X0[:, self.x0_idx]  # (E, q)
            lo = centre - self.x0_span
            hi = centre + self.x0_span
            nb.append(np.stack([lo.ravel(), hi.ravel()], axis=1))
        self.bounds = np.concatenate(nb, axis=0) if nb else np.zeros((0, 2))
        self.nsets = 0  # parameter sets simulated (every experiment of one set counts once)
        self._Q: list[NDArray[np.float64]] | None = None
        self._mask_cache: NDArray[np.bool_] | None = None
        self._m = int(data.n_counted.sum())
        self.names = (() if self.p_fixed is not None else tuple(structure.param_names)) + tuple(
            f"{STATE_NAMES[i]}0[{data.names[e]}]" for e in range(E) for i in self.x0_idx)
        _ = E

    def __getstate__(self) -> dict[str, Any]:
        return dict(self.__dict__)

    def on(self, data: PreparedData) -> "Objective":
        """The same objective (structure, nuisances, drift, bounds) on other data of the same experiments."""
        o = Objective.__new__(Objective)
        o.__dict__.update(self.__dict__)
        o.data = data
        o.nsets = 0
        o._Q = None
        o._mask_cache = None
        o._m = int(data.n_counted.sum())
        return o

    @property
    def dim(self) -> int:
        """Length of ``v``."""
        return int(self.bounds.shape[0])

    @property
    def n_residuals(self) -> int:
        """Length of the weighted residual vector (2 per counted sample)."""
        return 2 * self._m

    def split(self, V: ArrayLike) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Structure parameters ``(n, d)`` and initial states ``(n, E, 4)`` (None: the measured)."""
        V = np.atleast_2d(np.asarray(V, dtype=np.float64))
        n = V.shape[0]
        if self.p_fixed is not None:
            P = np.broadcast_to(self.p_fixed, (n, self.p_fixed.size)).copy()
            rest = V
        else:
            P = np.ascontiguousarray(V[:, : self.d])
            rest = V[:, self.d:]
        if not self.x0_idx.size:
            return P, None
        X0 = self.data.x0_batch(n).copy()
        X0[:, :, self.x0_idx] = rest.reshape(n, self.data.n_experiments, self.x0_idx.size)
        return P, X0

    def join(self, p: ArrayLike | None, x0: ArrayLike | None = None) -> NDArray[np.float64]:
        """Inverse of :meth:`split` for one vector (x0 None: the measured states)."""
        parts = [] if self.p_fixed is not None else [np.asarray(p, dtype=np.float64).ravel()]
        if self.x0_idx.size:
            X0 = self.data.X0 if x0 is None else np.asarray(x0, dtype=np.float64).reshape(self.data.n_experiments, 4)
            parts.append(X0[:, self.x0_idx].ravel())
        return np.concatenate(parts) if parts else np.zeros(0)

    # -- drift ---------------------------------------------------------------------------------
    def _basis(self) -> list[NDArray[np.float64]]:
        if self._Q is None:
            Q = []
            for e in range(self.data.n_experiments):
                k0, n = int(self.data.start[e]), int(self.data.lengths[e])
                t = np.arange(k0, n) * self.data.ts
                tn = 2.0 * (t - t[0]) / max(t[-1] - t[0], 1e-12) - 1.0
                Q.append(np.linalg.qr(np.polynomial.legendre.legvander(tn, self.drift_order))[0])
            self._Q = Q
        return self._Q

    def drift(self, v: ArrayLike) -> NDArray[np.float64]:
        """Drift coefficients per experiment ``(E, order + 1)``: beta_meas - beta_hat ~ sum c_j t^j.

        ``c_0`` in rad, ``c_1`` in rad/s, ... (t from the experiment's first sample, in s).
        """
        if self.drift_order < 0:
            return np.zeros((self.data.n_experiments, 0))
        P, X0 = self.split(v)
        _, be = batch_outputs(self.structure, P, self.data, X0)
        self.nsets += 1
        out = np.zeros((self.data.n_experiments, self.drift_order + 1))
        for e in range(self.data.n_experiments):
            k0, n = int(self.data.start[e]), int(self.data.lengths[e])
            r = self.data.Ybe[e, k0:n] - be[0, e, k0:n]
            t = np.arange(k0, n) * self.data.ts
            A = np.vander(t, self.drift_order + 1, increasing=True)
            if np.all(np.isfinite(r)):
                out[e] = np.linalg.lstsq(A, r, rcond=None)[0]
            else:
                out[e] = np.nan
        return out

    # -- evaluation ----------------------------------------------------------------------------
    @property
    def accepts_above(self) -> bool:
        """Whether ``above`` can stop a set early (the structure's cost takes it, no drift projection)."""
        return self.drift_order < 0 and bool(getattr(self.structure, "accepts_above", False))

    def per_experiment(self, V: ArrayLike, above: float = np.inf) -> NDArray[np.float64]:
        """Cost ``(n, E)`` (inf for invalid or diverged). ``above`` < inf (:attr:`accepts_above`): a set whose
        total cost is ``>= above`` may return partial costs summing to ``>= above`` instead."""
        P, X0 = self.split(V)
        self.nsets += P.shape[0]
        if self.drift_order < 0:
            if above < np.inf and self.accepts_above:
                c = np.asarray(self.structure.cost(P, self.data, X0, above=above), dtype=np.float64)
            else:
                c = np.asarray(self.structure.cost(P, self.data, X0), dtype=np.float64)
            return np.where(np.isfinite(c), c, np.inf)
        R = self._residual_blocks(P, X0)
        out = np.empty((P.shape[0], self.data.n_experiments))
        for e, (rt, rb) in enumerate(R):
            out[:, e] = (rt ** 2).sum(axis=1) + (rb ** 2).sum(axis=1)
        return np.where(np.isfinite(out), out, np.inf)

    def __call__(self, V: ArrayLike, above: float = np.inf) -> NDArray[np.float64]:
        """Total cost ``(n,)`` for a population ``V`` of shape ``(n, dim)``; with ``above`` < inf a cost
        ``>= above`` may come back as a lower bound that is still ``>= above`` (an exact early abandon for
        an optimizer that only needs the costs below it: :func:`furuta_model.optimize.minimize`)."""
        c = self.per_experiment(V, above).sum(axis=1)
        return np.where(np.isfinite(c), c, np.inf)

    def _mask(self) -> NDArray[np.bool_]:
        if self._mask_cache is None:
            k = np.arange(self.data.U.shape[1])[None, :]
            self._mask_cache = (k >= self.data.start[:, None]) & (k < self.data.lengths[:, None])
        return self._mask_cache

    def _residual_pair(self, P: NDArray[np.float64], X0: NDArray[np.float64] | None
                       ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Weighted theta and beta residuals ``(n, m)`` over the counted samples (experiment-major)."""
        th, be = batch_outputs(self.structure, P, self.data, X0)
        d = self.data
        mask = self._mask()
        rt = math.sqrt(d.w_theta) * (d.Yth[None] - th)[:, mask]
        rb = (d.Ybe[None] - be)[:, mask]
        if self.drift_order >= 0:
            Q = self._basis()
            off = 0
            for e in range(d.n_experiments):
                q = Q[e]
                sl = slice(off, off + q.shape[0])
                off += q.shape[0]
                blk = rb[:, sl]
                good = np.all(np.isfinite(blk), axis=1)
                if good.any():
                    g = blk[good]
                    blk[good] = g - (g @ q) @ q.T
        return rt, math.sqrt(d.w_beta) * rb

    def _residual_blocks(self, P: NDArray[np.float64], X0: NDArray[np.float64] | None
                         ) -> list[tuple[NDArray[np.float64], NDArray[np.float64]]]:
        rt, rb = self._residual_pair(P, X0)
        out = []
        off = 0
        for m in self.data.n_counted:
            out.append((rt[:, off: off + m], rb[:, off: off + m]))
            off += int(m)
        return out

    def residuals(self, V: ArrayLike) -> NDArray[np.float64]:
        """Weighted residual vectors ``(n, n_residuals)``; NaN samples replaced by a large penalty."""
        P, X0 = self.split(V)
        self.nsets += P.shape[0]
        rt, rb = self._residual_pair(P, X0)
        r = np.concatenate([rt, rb], axis=1)
        r[~np.isfinite(r)] = _NAN_PENALTY
        return r
