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
from ..metrics import transient_samples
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
#: Built-in parameters the shooting loop accepts, per subsystem: the terms of the compiled
#: ``_kernels_real.ms_pendulum`` / ``ms_servo`` (``PEND_NAMES`` / ``SERVO_NAMES``) that have a shooting
#: registration. :class:`_ShootData` runs the protocols' multiple shooting
#: (:class:`~furuta_model.protocols.ShootingPendulum` / ``ShootingServo``), so it also accepts a
#: registered physical expression (``registry.Physical(kernel=...)`` with ``registry.Shooting`` of its
#: subsystem, :func:`shooting_physical_terms`): its parameter is appended to the protocol's vector. Any
#: other registered shooting effect is refused.
SHOOTING_TERMS: dict[str, frozenset[str]] = {
    "pendulum": frozenset({"k_acc", "k_cf", "c_pend", "grav_off", "g_th"}),
    "servo": frozenset({"c_arm", "r_react", "u_off", "delay", "dead_zone", "k_th", "v_arm", "c_s"}),
}
#: Base parameters of each subsystem (the paper's; alpha = 1 under servo multiple shooting).
SHOOTING_BASE: dict[str, tuple[str, ...]] = {"pendulum": ("gl", "d", "k"), "servo": ("a", "b")}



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



def shooting_physical_terms(subsystem: str | None = None) -> tuple[str, ...]:
    """Identifiers of the registered shooting candidates whose term is a physical expression
    (``registry.Physical(kernel=...)`` with ``registry.Shooting`` of the effect's own subsystem), in
    registration order; only those of ``subsystem`` if given. The shooting loop switches them on in its
    protocols' structure (:func:`_loop_protocol`), so their parameters are entries of its vector."""
    return tuple(s.identifier for s in _registry.physical_terms()
                 if s.shooting is not None and s.shooting.subsystem == s.subsystem
                 and (subsystem is None or s.subsystem == subsystem))



def _neutral(name: str) -> float:
    """Switched-off value of an entry of the loop's vector (a registered term's: its neutral value)."""
    if name in _kr.NEUTRAL or name in _kr.PHYS_NAMES:
        return float(_kr.NEUTRAL.get(name, 0.0))
    return float(_registry.spec(name).neutral)



def _check_shooting_term(effect: str) -> None:
    """Refuse a shooting candidate whose parameter :meth:`_ShootData.predict` has no term for: neither
    in :data:`SHOOTING_TERMS` nor a registered physical expression of its subsystem."""
    sp = _registry.spec(effect)
    sub = sp.shooting.subsystem if sp.shooting is not None else None
    if sub is None or (sp.param not in SHOOTING_TERMS[sub] and sp.identifier not in shooting_physical_terms(sub)):
        raise InvalidInputError(
            f"effect {sp.identifier!r} is registered for {sub} multiple shooting but the shooting loop "
            f"(_ShootData.predict) has no term for its parameter {sp.param!r}: give its term as "
            f"registry.Physical(kernel=\"<expression>\") with subsystem {sub!r} (docs/architecture.md, "
            f"'How to add an effect')")



def _loop_protocol(subsystem: str, horizon: int, smoothing: Any, start_time: float) -> Any:
    """The protocol the shooting loop runs: :class:`~furuta_model.protocols.ShootingPendulum` or
    ``ShootingServo`` (horizon ``horizon``, window start states from the smoothed measurement and the
    smoothed central rate, the protocols' defaults) over a
    :class:`~furuta_model.protocols.PhysicalStructure` with every effect switched on (the built-in ones
    and the registered physical expressions of :func:`shooting_physical_terms`), so every entry
    of the subsystem's kernel vector is a free parameter (:meth:`_ShootData.x` holds the ones a fit
    does not use at their neutral values). ``smoothing`` is used as given for both subsystems: its
    ``pendulum_cutoff`` is not applied to the pendulum (the loop's drive signals have always been
    those of ``accel_cutoff``; ``discovery.json`` records the smoothing)."""
    import dataclasses

    from ..protocols import PhysicalStructure, ShootingPendulum, ShootingServo

    cls = ShootingPendulum if subsystem == "pendulum" else ShootingServo
    sm = dataclasses.replace(smoothing, pendulum_cutoff=None) if smoothing.pendulum_cutoff is not None else smoothing
    from ..protocols import ALL_EFFECTS

    structure = PhysicalStructure(effects=ALL_EFFECTS + shooting_physical_terms(subsystem))
    proto = cls(horizon=horizon, smoothing=sm, start_time=start_time, structure=structure)
    if proto.param_names != (structure.pend_names if subsystem == "pendulum" else structure.servo_names):
        raise AssertionError(f"the {subsystem} shooting protocol does not free its whole kernel vector: "
                             f"{proto.param_names}")
    return proto



class _ShootData:
    """One subsystem's multiple shooting over a set of experiments, run by the protocol object
    (:attr:`protocol`, :func:`_loop_protocol`): predictions, residuals and fits are its
    ``predict_signal`` / ``residuals`` and :func:`furuta_model.protocols.evaluate`; this class maps
    the loop's named parameters onto its vector (:meth:`x`) and lays predictions out per window
    (:meth:`predict`, :meth:`g`, :attr:`mask`, :attr:`Y`: for the plots of ``furuta-discover``).

    :func:`~furuta_model.discrepancy.fit_shooting` fits :meth:`fit_protocol` (the protocol with the
    fit's parameters free, in the loop's order) by :func:`furuta_model.protocols.fit`. A diverged run
    scores the protocol's way: 10 rad on each of its counted samples.
    """

    def __init__(self, exps: Sequence[Experiment], subsystem: str, horizon: int, smoothing: Any,
                 start_time: float) -> None:
        from ..protocols import Smoothing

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
        self.protocol = pr = _loop_protocol(subsystem, H, sm, self.start_time)
        for e in exps:
            if abs(e.ts - self.ts) > 1e-9 * self.ts:
                raise InvalidInputError(f"experiment {e.name!r} has ts={e.ts}, others {self.ts}: resample")
            if transient_samples(e.ts, start_time) >= e.n - H:
                raise InvalidInputError(f"experiment {e.name!r} ({e.n} samples) is too short for start_time "
                                        f"{start_time} s and horizon {H}")
        self.sig = [self._signals(e) for e in exps]
        self.windows = [pr.windows(e) for e in exps]
        idx, mask, rows = [], [], []
        for i, (e, wins) in enumerate(zip(exps, self.windows)):
            for st, en in wins:
                j = st + np.arange(H)
                mask.append(j < en)
                idx.append(np.minimum(j, e.n - 1))
                rows.append(i)
        self.idx, self.mask, self.rows = np.array(idx), np.array(mask), np.array(rows)
        self.Y = self._gather([d["y"] for d in self.sig])
        self.n_res = int(self.mask.sum())
        self._g: dict[str, NDArray[np.float64]] = {}

    def _signals(self, e: Experiment) -> dict[str, NDArray[np.float64]]:
        """The protocol's drive signals and window start states of one experiment, by the loop's names."""
        s = self.protocol._signals(e)
        if self.subsystem == "pendulum":
            return {"thdd": s.theta_dd, "om": s.omega, "th": s.theta_v, "x0": s.beta_a, "xd0": s.beta_dot,
                    "y": e.beta}
        return {"u": e.u, "be": e.beta, "bd": s.beta_dot, "bdd": s.beta_dd, "x0": s.theta_v, "xd0": s.omega_v,
                "y": e.theta}

    def _gather(self, series: Sequence[NDArray[np.float64]]) -> NDArray[np.float64]:
        """Per-experiment signals laid out per window ``(W, H)``."""
        out = np.empty(self.idx.shape)
        for i, y in enumerate(series):
            r = self.rows == i
            out[r] = np.asarray(y)[self.idx[r]]
        return out

    def g(self, key: str) -> NDArray[np.float64]:
        """Signal ``key`` of :meth:`_signals` per window ``(W, H)``."""
        if key not in self._g:
            self._g[key] = self._gather([d[key] for d in self.sig])
        return self._g[key]

    def x(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """The protocol's parameter vector (the subsystem's kernel vector,
        :data:`~furuta_model._kernels_real.PEND_NAMES` or ``SERVO_NAMES``) from ``p``: a parameter not
        given at its neutral value; the paper's ``k`` is the kernel's ``k_w``."""
        q = {n: float(p[n]) if n in p else _neutral(n) for n in self.protocol.param_names}
        if self.subsystem == "pendulum":
            q["k_w"] = float(p.get("k", 0.0))
        return np.array([q[n] for n in self.protocol.param_names])

    def fit_protocol(self, names: Sequence[str], bounds: NDArray[np.float64], fixed: Mapping[str, float]) -> Any:
        """A copy of :attr:`protocol` whose free parameters are ``names`` in this order (the loop's
        names; ``k`` is the kernel's ``k_w``) within ``bounds``, every other entry of its vector held at
        its neutral value or at ``fixed``: ``protocol.residuals(x)`` is :meth:`residuals` of the same
        named values, bit for bit. The order is the loop's, not the structure's, because trf's steps
        depend on the column order (the figures would move in their last digits)."""
        import copy

        held = {n: _neutral(n) for n in self.protocol.param_names}
        held.update({("k_w" if n == "k" else n): float(v) for n, v in fixed.items()})
        pr = copy.copy(self.protocol)  # shares its cache of signals (they do not depend on the values)
        pr._use(pr.structure.with_values(held))
        pr.param_names = tuple("k_w" if n == "k" else n for n in names)
        pr.bounds = np.asarray(bounds, dtype=np.float64)
        return pr

    def series(self, p: Mapping[str, float]) -> list[NDArray[np.float64]]:
        """Per experiment the protocol's prediction on the whole record (measured before the start
        sample; NaN from it on where the run diverged)."""
        x = self.x(p)
        out = []
        for e in self.experiments:
            y, ok = self.protocol.predict_signal(x, e)
            if not ok:
                y[self.protocol._k0(e):] = np.nan
            out.append(y)
        return out

    def predict(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """:meth:`series` per window ``(W, H)`` (entries where :attr:`mask` is False are not predictions)."""
        return self._gather(self.series(p))

    def residuals(self, p: Mapping[str, float]) -> NDArray[np.float64]:
        """The protocol's residuals over every counted sample (window order is time order); a diverged
        run's are 10 rad each."""
        return self.protocol.residuals(self.x(p), self.experiments)

    def fits(self, p: Mapping[str, float]) -> dict[str, Any]:
        """Mean and per-experiment fit % of the predicted angle (:func:`furuta_model.protocols.evaluate`)
        beside the constant-velocity baseline on the same windows."""
        from ..protocols import evaluate

        sig = "beta" if self.subsystem == "pendulum" else "theta"
        sc = evaluate(self.protocol, self.x(p), self.experiments)
        f = [float(getattr(s, sig + "_fit")) for s in sc]
        b = [float(getattr(s, sig + "_fit_baseline")) for s in sc]
        return {"fit": float(np.mean(f)), "fits": f, "baseline_fit": float(np.mean(b)), "baseline_fits": b}
