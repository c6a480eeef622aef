"""The multiple-shooting simulation of one subsystem (closed-loop data, issue 6): its windows,
drive signals and start states (:class:`_ShootData`), the terms it has (:data:`SHOOTING_TERMS`), the
search bounds and start values.
"""
from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from .. import _kernels_real as _kr
from .. import registry as _registry
from ..errors import InvalidInputError
from ..experiment import Experiment
from ..metrics import fit_percent, transient_samples
from ..registry import SHOOTING_EFFECTS


# On data balanced at the upright by a controller the free-run base model fits nothing, so the free-run
# loop (freerun.py) has no baseline to improve on. Under multiple shooting each subsystem is identified on its
# own, re-initialised from the measurement every H samples and driven by the measured signals of the
# other subsystem (furuta_model.protocols: same signals, windows and start states as
# ShootingPendulum / ShootingServo):
#
# * pendulum, base = the paper's Eq. 10: beta_dd = -gl sin(beta) - d beta_dot + k omega cos(beta),
#   omega the measured (smoothed) arm rate; candidates add k_acc cos(beta) theta_dd (beside or
#   replacing k omega cos(beta)), k_cf omega^2 sin(beta) cos(beta), -c_pend sg(beta_dot),
#   -gl sin(beta - grav_off), -gl sin(beta - grav_off - g_th theta) (base_tilt, from the physical structure);
# * servo, base = the paper's servo at alpha = 1 (integer order: the Caputo memory cannot be restarted
#   from a measured state at every window): theta_dd = a omega + b u; candidates add -b c_arm sg(omega),
#   r_react (cos(beta) beta_dd - sin(beta) beta_dot^2) (measured pendulum), u(t - delay), u + u_off,
#   the dead zone sign(u) max(|u| - dz, 0), in the effect library's input-chain order, the
#   position-dependent torque -b k_th theta (arm_spring, from the physical structure) and the arm's
#   low-speed friction of the physical structure (issue 14): the build-up speed v_arm of the dry
#   friction, -b c_arm tanh(omega / v_arm) (arm_friction_transition), and the breakaway excess
#   -b c_s exp(-(omega / 0.1)^2) tanh(omega / v_arm) (arm_stiction).
#
# sg(v) = tanh(v / 0.05) as in furuta_model._kernels_real. Each subsystem is a separate Gaussian
# regression with its own noise variance, so the joint BIC is the sum of the per-subsystem BICs and a
# candidate's Delta BIC is that of its subsystem: candidates of both subsystems are ranked together.

# SHOOTING_EFFECTS ({subsystem: {effect: parameter}}) and SHOOTING_ONLY_EFFECTS (candidates the free-run
# library does not hold) are the registry's multiple-shooting views (furuta_model.registry).
#: Parameters the shooting loop accepts, per subsystem (a registered effect whose parameter is not here
#: is refused). :meth:`_ShootData.predict` steps the physical structure's compiled shooting kernels
#: (``_kernels_real.ms_pendulum_windows`` / ``ms_servo_windows``), so a term must first be in that
#: kernel's vector (``PEND_NAMES`` / ``SERVO_NAMES``).
SHOOTING_TERMS: dict[str, frozenset[str]] = {
    "pendulum": frozenset({"k_acc", "k_cf", "c_pend", "grav_off", "g_th"}),
    "servo": frozenset({"c_arm", "r_react", "u_off", "delay", "dead_zone", "k_th", "v_arm", "c_s"}),
}
#: Base parameters of each subsystem (the paper's; alpha = 1 under servo multiple shooting).
SHOOTING_BASE: dict[str, tuple[str, ...]] = {"pendulum": ("gl", "d", "k"), "servo": ("a", "b")}
_SHOOT_BAD = 10.0  # rad: residual of a diverged window



def shooting_bounds(overrides: Mapping[str, Sequence[float]] | None = None) -> dict[str, tuple[float, float]]:
    """Search bounds of the multiple-shooting loop: the real-data bounds of
    :data:`furuta_model.protocols.DEFAULT_BOUNDS` (gl up to 300: the paper's 80 excludes real machines),
    the paper's bound for ``k`` (``params.BOUNDS``), a candidate's own bounds where the physical structure
    lacks it (:mod:`furuta_model.registry`); then ``overrides``."""
    from ..params import BOUNDS
    from ..protocols import DEFAULT_BOUNDS

    b = {k: (float(v[0]), float(v[1])) for k, v in DEFAULT_BOUNDS.items()}
    b["k"] = (float(BOUNDS["k"][0]), float(BOUNDS["k"][1]))
    for m in SHOOTING_EFFECTS.values():  # a shooting candidate the physical structure lacks: its own bounds
        for pname in m.values():
            if pname not in b:
                sp = _registry.spec(pname)
                b[pname] = (float(sp.bounds[0]), float(sp.bounds[1]))
    for k, v in (overrides or {}).items():
        if k not in b:
            continue  # parameters of other structures (alpha, ...)
        v = tuple(float(t) for t in v)
        if len(v) != 2 or not v[0] < v[1]:
            raise InvalidInputError(f"bounds.{k} must be [lower, upper] with lower < upper, got {list(v)}")
        b[k] = v  # type: ignore[assignment]
    return b



#: Start values of the subsystems' base parameters (the paper's); an effect starts at its neutral value.
_SHOOT_BASE_START: dict[str, float] = {"gl": 24.83, "d": 0.832, "k": 5.42, "a": -15.0, "b": 37.1}



def _shoot_start(name: str) -> float:
    """Start value of a shooting parameter when none is given: the paper's, else its effect's neutral."""
    if name in _SHOOT_BASE_START:
        return _SHOOT_BASE_START[name]
    return float(_registry.spec(name).neutral)



def _check_shooting_term(effect: str) -> None:
    """Refuse a shooting candidate whose parameter :meth:`_ShootData.predict` has no term for."""
    sp = _registry.spec(effect)
    sub = sp.shooting.subsystem if sp.shooting is not None else None
    if sub is None or sp.param not in SHOOTING_TERMS[sub]:
        raise InvalidInputError(
            f"effect {sp.identifier!r} is registered for {sub} multiple shooting but the shooting loop "
            f"(_ShootData.predict) has no term for its parameter {sp.param!r}: add the term to the physical kernel "
            f"furuta_model/_kernels_real.py (_pend_acc or _arm_acc, its name in PEND_NAMES or SERVO_NAMES) and the "
            f"parameter to SHOOTING_TERMS in furuta_model/discrepancy/shooting_data.py (docs/architecture.md, "
            f"'How to add an effect')")



class _ShootData:
    """Windows of one subsystem over a set of experiments, packed for vectorised simulation."""

    def __init__(self, exps: Sequence[Experiment], subsystem: str, horizon: int, smoothing: Any,
                 start_time: float) -> None:
        from ..protocols import Smoothing, constant_velocity_baseline, real_signals

        if subsystem not in SHOOTING_BASE:
            raise InvalidInputError(f"subsystem must be 'pendulum' or 'servo', got {subsystem!r}")
        if isinstance(horizon, bool) or int(horizon) != horizon or horizon < 2:
            raise InvalidInputError(f"horizon must be an integer >= 2 samples, got {horizon!r}")
        self.subsystem = subsystem
        self.horizon = H = int(horizon)
        self.experiments = tuple(exps)
        self.ts = float(exps[0].ts)
        self.start_time = float(start_time)
        sm = smoothing if isinstance(smoothing, Smoothing) else Smoothing.from_mapping(smoothing)
        self.smoothing = sm
        idx, mask, rows, y0, yd0, meas = [], [], [], [], [], []
        self.sig: list[dict[str, NDArray[np.float64]]] = []
        self.windows: list[list[tuple[int, int]]] = []
        self.baseline_fit: list[float] = []
        for i, e in enumerate(exps):
            if abs(e.ts - self.ts) > 1e-9 * self.ts:
                raise InvalidInputError(f"experiment {e.name!r} has ts={e.ts}, others {self.ts}: resample")
            k0 = transient_samples(e.ts, start_time)
            if k0 >= e.n - H:
                raise InvalidInputError(f"experiment {e.name!r} ({e.n} samples) is too short for start_time "
                                        f"{start_time} s and horizon {H}")
            s = real_signals(e, sm)
            if subsystem == "pendulum":
                d = {"thdd": s.theta_dd, "om": s.omega, "th": s.theta_v, "x0": s.beta_a, "xd0": s.beta_dot,
                     "y": e.beta}
            else:
                d = {"u": e.u, "be": e.beta, "bd": s.beta_dot, "bdd": s.beta_dd, "x0": s.theta_v,
                     "xd0": s.omega_v, "y": e.theta}
            self.sig.append(d)
            wins = [(st, min(st + H, e.n)) for st in range(k0, e.n, H)]
            self.windows.append(wins)
            base = constant_velocity_baseline(d["x0"], d["xd0"], wins, e.ts)
            self.baseline_fit.append(float(fit_percent(d["y"], base, ts=e.ts, transient=start_time)))
            for st, en in wins:
                j = st + np.arange(H)
                mask.append(j < en)
                idx.append(np.minimum(j, e.n - 1))
                rows.append(i)
                y0.append(d["x0"][st])
                yd0.append(d["xd0"][st])
        self.idx = np.array(idx)
        self.mask = np.array(mask)
        self.rows = np.array(rows)
        self.y0 = np.array(y0)
        self.yd0 = np.array(yd0)
        self.Y = self._gather("y")
        self.n_res = int(self.mask.sum())
        self._g: dict[str, NDArray[np.float64]] = {}

    def _gather(self, key: str) -> NDArray[np.float64]:
        out = np.empty(self.idx.shape)
        for i, d in enumerate(self.sig):
            r = self.rows == i
            out[r] = d[key][self.idx[r]]
        return out

    def g(self, key: str) -> NDArray[np.float64]:
        if key not in self._g:
            self._g[key] = self._gather(key)
        return self._g[key]

    def _delayed_input(self, delay: float) -> NDArray[np.float64]:
        """The measured voltage delayed by ``delay`` s, gathered per window (``u_off`` and the dead zone
        are the kernel's, :func:`furuta_model._kernels_real.ms_servo_windows`)."""
        if delay == 0.0:
            return self.g("u")
        U = np.empty(self.idx.shape)
        for i, d in enumerate(self.sig):
            u = np.ascontiguousarray(d["u"], dtype=np.float64)
            ud = np.empty(u.size)
            _kr.delayed_input(u, float(delay), self.ts, ud)
            r = self.rows == i
            U[r] = ud[self.idx[r]]
        return U

    def _vector(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """The subsystem's kernel vector (:data:`~furuta_model._kernels_real.PEND_NAMES` or
        ``SERVO_NAMES``) from ``p``: a parameter not given at its neutral value (the paper's ``k`` is
        the kernel's ``k_w``)."""
        names = _kr.PEND_NAMES if self.subsystem == "pendulum" else _kr.SERVO_NAMES
        q = {n: _kr.NEUTRAL.get(n, 0.0) for n in names}
        for n in names:
            if n in p:
                q[n] = p[n]
        if self.subsystem == "pendulum":
            q["k_w"] = p.get("k", 0.0)
        return np.array([float(q[n]) for n in names])

    def predict(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """Predicted angle in every window ``(W, H)`` (NaN where a window diverged): the compiled
        shooting step of the physical structure (:mod:`furuta_model._kernels_real`), over the windows."""
        out = np.empty(self.idx.shape)
        q = self._vector(p)
        if self.subsystem == "pendulum":
            _kr.ms_pendulum_windows(q, self.y0, self.yd0, self.g("thdd"), self.g("om"), self.g("th"), self.ts, out)
        else:
            _kr.ms_servo_windows(q, self.y0, self.yd0, self._delayed_input(p.get("delay", 0.0)), self.g("be"),
                                 self.g("bd"), self.g("bdd"), self.ts, out)
        out[~np.isfinite(out) | (np.abs(out) > 1e6)] = np.nan
        return out

    def residuals(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        r = (self.predict(p) - self.Y)[self.mask]
        r[~np.isfinite(r)] = _SHOOT_BAD
        return r

    def series(self, p: Mapping[str, float]) -> list[NDArray[np.float64]]:
        """Per experiment the predicted signal on the whole record (measured outside the windows)."""
        P = self.predict(p)
        out = []
        for i, d in enumerate(self.sig):
            y = np.array(d["y"], dtype=np.float64)
            r = np.flatnonzero(self.rows == i)
            y[self.idx[r][self.mask[r]]] = P[r][self.mask[r]]
            out.append(y)
        return out

    def fits(self, p: Mapping[str, float]) -> dict[str, Any]:
        f = [float(fit_percent(d["y"], s, ts=self.ts, transient=self.start_time))
             for d, s in zip(self.sig, self.series(p))]
        return {"fit": float(np.mean(f)), "fits": f, "baseline_fit": float(np.mean(self.baseline_fit)),
                "baseline_fits": list(self.baseline_fit)}
