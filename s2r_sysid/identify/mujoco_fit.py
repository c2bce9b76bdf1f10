"""The third solver: the MJCF's own parameters fitted through ``mujoco.rollout`` with
MuJoCo's system-identification toolbox (``mujoco.sysid``).

Spec. Same problem as the CasADi and scipy solvers (``FitProblem``): unknowns ``xi``
(``value = start + scale * xi``) and every window's initial state ``zeta``; residuals
``(model - measured) / sigma`` at every node, soft-L1 of scale ``loss_scale`` (plain least
squares for ``None``), plus the problem's prior rows (``prior_residuals``, quadratic). The
objective reported is ``sum rho(r) + |prior rows|^2``, as the CasADi solver reports it.

The model is not the analytic one: every evaluation writes the parameters into
``models/cartpole.xml`` (``mujoco_model.write_params`` via ``rollout.compile_models``) and
rolls the compiled MJCF out with ``mujoco.rollout`` (``rollout.rollout_batch``), one
rollout per window from its initial state, at the MJCF's timestep. As in
``mujoco_check``: the controls are the mean command over each physics step; latency and
motor lag are the actuator's native delay and filter (``mujoco_model.actuator_timing_continuous``
for the shipped RK4 model), their history and state filled by the rollout from the commands of the latency plus a
motor warm-up (12 time constants, at most ``WARMUP_S``) before the window; an Euler model is read as leapfrog
(``rollout_batch(leapfrog=True)``; RK4 needs no reading), and its positions at the physics steps are
interpolated to the measurement times (cubic Hermite with the rates). Parameters the
MJCF does not hold are applied around the simulation as the analytic model applies
them: command-side effects (``deadband``, any ``command`` hook) map the logged commands
before they are averaged, sensor-side ones (``gyro_bias``, any ``measure`` hook) map
MuJoCo's states into measurements on episode time (``analytic.measure``). An effect
that adds a force but has no MJCF writer, or a structural effect other than latency
and motor lag, is refused with an S2RError.

How ``mujoco.sysid`` is used. The free parameters are a ``mujoco.sysid.ParameterDict``
(in ``xi`` units, with the problem's bounds; a parameter whose bounds coincide is
``frozen``), the fit is ``mujoco.sysid.optimize`` with its ``"mujoco"`` backend
(``mujoco.minimize.least_squares``: box-bounded Levenberg-Marquardt, ``x_scale="jac"``)
under a soft-L1 ``mujoco.minimize.Norm``. Its stock residual model
(``mujoco.sysid.residual``: one trajectory per ``ModelSequences`` entry, initial states
given, one model compile per trajectory and finite-difference column) does not fit 600
short windows whose initial states are unknowns, so the residual function given to
``optimize`` is our own batched window rollout, and the window states are eliminated
by variable projection: for each trial ``xi`` the residual function first solves every
window's 4 initial states (per-window Levenberg-Marquardt on the same loss,
finite-difference Jacobians, all windows in one batched rollout, warm-started from the
last solution moved along its sensitivity ``d zeta / d xi``); the Jacobian handed to the
optimizer is the projected one ``J_xi - J_zeta (J_zeta' W J_zeta)^-1 J_zeta' W J_xi``
(Kaufman), so MuJoCo's dense optimizer only sees the P parameters. Both Jacobians are
forward differences: ``J_zeta`` from the inner solve, ``J_xi`` one batched rollout of
``P`` perturbed models over all windows. So ``zeta`` is estimated, not held at
``zeta0`` (``zeta0`` is the starting point). ``threads``: ``mujoco.rollout`` threads.
``residuals`` gives this model's residuals in ``scipy_fit.residuals``'s layout.

Stops when ``mujoco.minimize`` meets its step / gradient tolerance (``tol``), when the
objective's relative reduction stays below ``tol`` for two iterations (``Objective_Stalled``),
or after ``max_iter`` iterations. ``warm`` is accepted for the common signature (there is
no barrier to start small); ``cache`` keeps the command tables between stages.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import math
import sys
from collections.abc import Mapping, Sequence

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.identify.casadi_fit import SolverOutput
from s2r_sysid.identify.priors import track_half_length
from s2r_sysid.identify.problem import STATE_SCALE, FitProblem, measured_to_true
from s2r_sysid.identify.result import solver_status
from s2r_sysid.identify.windows import WARMUP_S, WindowSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import NUMPY

#: Effects the MJCF realises natively although they are not forces.
NATIVE_STRUCTURAL = frozenset({"latency", "motor_lag"})
#: Largest number of windows in one ``rollout_batch`` call (bounds its memory).
CHUNK_WINDOWS = 768
#: Forward-difference steps: parameters (``xi`` units), initial states (``zeta`` units).
FD_XI = 1e-6
FD_ZETA = 1e-6
#: Inner (window state) solve: iterations, and the predicted decrease (objective units,
#: per window) below which a window counts as solved.
INNER_ITERATIONS = 12
INNER_TOL = 1e-8
#: ... and below which an accepted step is taken as the window's last (no new Jacobian).
INNER_LAST = 1e-5


def _fd_steps() -> list[np.ndarray]:
    """The four forward-difference steps of a window's initial state."""
    return [FD_ZETA * np.eye(4)[i] for i in range(4)]


class _Stop(Exception):
    """Raised from the optimizer's iteration callback when the objective has stalled."""


def check_realisable(problem: FitProblem) -> None:
    """One-line S2RError for an active effect the MJCF rollout cannot realise."""
    from s2r_sysid.sim.mujoco_model import mjcf_writer

    for e in problem.active:
        force = e.cart_force is not None or e.pivot_torque is not None
        if force and not any(mjcf_writer(p) is not None for p in e.parameters):
            raise S2RError(f"--solver mujoco: effect {e.name!r} adds a force that models/cartpole.xml cannot "
                           "express (none of its parameters has an MJCF writer); use --solver casadi or scipy")
        if e.structural and e.name not in NATIVE_STRUCTURAL:
            raise S2RError(f"--solver mujoco: structural effect {e.name!r} has no MuJoCo realisation; "
                           "use --solver casadi or scipy")
        if force and (e.command is not None or e.measure is not None):
            raise S2RError(f"--solver mujoco: effect {e.name!r} both adds a force and maps commands or "
                           "measurements; the MuJoCo solver cannot split it")


def _track_half_length(windows: WindowSet) -> float:
    """The travel limit for the MJCF: the rig metadata's, widened to the data's reach."""
    from s2r_sysid.sim.mujoco_model import DEFAULT_TRACK_HALF_LENGTH

    half = track_half_length(windows.episodes)
    half = DEFAULT_TRACK_HALF_LENGTH if half is None else half
    reach = float(np.max(np.abs(windows.y[..., 0][windows.mask]))) if windows.mask.any() else 0.0
    return max(half, reach + 0.05)


class WindowRollout:
    """The windows of ``problem`` as MuJoCo rollouts: ``measure(jobs)`` gives the
    predicted measurements for many (parameter values, windows, initial states) at once.

    Holds per-solve tables only (command tables keyed by the command-side parameter
    values); build one per problem (or share through ``cache`` for the same windows)."""

    def __init__(self, problem: FitProblem, *, threads: int = 2):
        from s2r_sysid.sim import mujoco_model as mjm

        self.catalogue = problem.catalogue
        self.windows = problem.windows
        self.active = problem.active
        #: effects the MJCF itself realises; the rest act on commands / measurements
        self.mj_effects = tuple(e.name for e in self.active if e.command is None and e.measure is None)
        self.cmd_effects = tuple(e for e in self.active if e.command is not None)
        self.cmd_params = tuple(p.name for e in self.cmd_effects for p in e.parameters)
        self.threads = int(threads)
        self.track_half_length = _track_half_length(self.windows)
        self.dt = float(mjm.load_spec().option.timestep)
        w = self.windows
        self.t_rel = w.t - w.t[:, :1]
        self.n_steps = int(np.ceil(self.t_rel[:, -1].max() / self.dt - 1e-9)) + 1
        self.n_prior = self.prior_steps(problem, self.dt)
        self._commands: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    @staticmethod
    def prior_steps(problem: FitProblem, dt: float) -> int:
        """Physics steps of commands needed before a window: the largest latency the
        problem allows plus the motor warm-up (the rollout starts the MJCF's motor filter
        and ctrl history where they would be after them), and a few steps of margin."""
        lat_hi = max(float(problem.upper.get("latency", 0.0)), float(problem.start["latency"]))
        lat_hi = lat_hi if analytic.has_latency(problem.active) else 0.0
        return int(np.ceil((lat_hi + WARMUP_S) / dt)) + 4

    def serves(self, problem: FitProblem) -> bool:
        """Whether these tables can be reused for ``problem`` (a later stage of one fit)."""
        return (problem.windows is self.windows and problem.catalogue is self.catalogue
                and problem.active == self.active and self.prior_steps(problem, self.dt) <= self.n_prior)

    def _prior_needed(self, values_list) -> int:
        """Prior steps a batch needs: its largest latency plus a warm-up of 12 motor time
        constants (the filter forgets its start as exp(-12)), at most ``WARMUP_S``; the
        rollout's motor warm-up is a Python loop over these steps, so fewer is faster."""
        lag, lat = analytic.has_motor_state(self.active), analytic.has_latency(self.active)
        tau = max((float(v["motor_tau"]) for v in values_list), default=0.0) if lag else 0.0
        latency = max((float(v["latency"]) for v in values_list), default=0.0) if lat else 0.0
        warm = min(WARMUP_S, 12.0 * tau) + 10 * self.dt
        return int(min(self.n_prior, np.ceil((latency + warm) / self.dt) + 4))

    def commands(self, values: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
        """(N, T) mean command over each physics step of every window after the command
        side effects, and (N, P) the same over the P steps before the window."""
        key = tuple(float(values[n]) for n in self.cmd_params)
        hit = self._commands.get(key)
        if hit is not None:
            return hit
        w, dt = self.windows, self.dt
        ctrl = np.zeros((w.n, self.n_steps))
        prior = np.zeros((w.n, self.n_prior))
        a = w.t[:, :1] + dt * np.arange(self.n_steps)
        b = w.t[:, :1] - dt * np.arange(self.n_prior, 0, -1)
        for e, sig in enumerate(w.signals(values, self.cmd_effects)):
            sel = w.episode == e
            if np.any(sel):
                ctrl[sel] = sig.mean_delayed(a[sel], a[sel] + dt)
                prior[sel] = sig.mean_delayed(b[sel], b[sel] + dt)
        if len(self._commands) > 8:
            self._commands.clear()
        self._commands[key] = (ctrl, prior)
        return ctrl, prior

    def measure(self, jobs: Sequence[tuple[Mapping[str, float], np.ndarray, np.ndarray]]) -> list[np.ndarray]:
        """For each job ``(values, window indices (n,), true initial states (n, 4))``: the
        predicted measurements (n, M+1, 2) at the window nodes."""
        from s2r_sysid.sim.rollout import compile_models, rollout_batch

        jobs = [(v, np.asarray(i, int), np.asarray(s, float)) for v, i, s in jobs]
        k_prior = self._prior_needed([v for v, _, _ in jobs])
        sets, key_of = [], {}
        elem_model, x0, ctrl, prior, win = [], [], [], [], []
        for values, idx, states in jobs:
            ps = self.catalogue.params(values)
            if ps not in key_of:
                key_of[ps] = len(sets)
                sets.append(ps)
            c, pr = self.commands(values)
            elem_model.append(np.full(idx.size, key_of[ps]))
            x0.append(states)
            ctrl.append(c[idx])
            prior.append(pr[idx, -k_prior:])
            win.append(idx)
        mb = compile_models(sets, effects=self.mj_effects, catalogue=self.catalogue,
                            track_half_length=self.track_half_length, sensordata=False)
        elem_model = np.concatenate(elem_model)
        x0, ctrl, prior, win = (np.concatenate(a) for a in (x0, ctrl, prior, win))
        states = np.empty((elem_model.size, self.n_steps + 1, 4))
        for lo in range(0, elem_model.size, CHUNK_WINDOWS):
            sl = slice(lo, min(elem_model.size, lo + CHUNK_WINDOWS))
            ks = elem_model[sl]
            chunk = dataclasses.replace(mb, params=tuple(mb.params[k] for k in ks),
                                        models=tuple(mb.models[k] for k in ks))
            # leapfrog: the second-order reading of MuJoCo's semi-implicit Euler, as in
            # mujoco_check (states continuous-time at the physics steps)
            res = rollout_batch(chunk, x0=x0[sl], controls=ctrl[sl], control_period=self.dt, u_prior=prior[sl],
                                nthread=self.threads, leapfrog=True)
            states[sl] = res.states
        # cubic Hermite interpolation (positions and their rates) at the measurement times
        pos = self.t_rel[win] / self.dt
        i0 = np.clip(np.floor(pos).astype(int), 0, self.n_steps - 1)
        s = (pos - i0)[..., None]
        rows = np.arange(win.size)[:, None]
        a, b = states[rows, i0], states[rows, i0 + 1]
        h00, h10, h01, h11 = 2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2
        at = np.zeros(a.shape[:2] + (4,))
        for q, v in ((0, 1), (2, 3)):
            at[..., q] = (h00[..., 0] * a[..., q] + h10[..., 0] * self.dt * a[..., v]
                          + h01[..., 0] * b[..., q] + h11[..., 0] * self.dt * b[..., v])
        out, lo = [], 0
        for values, idx, _ in jobs:
            s = at[lo:lo + idx.size]
            xm, thm = analytic.measure(NUMPY, s[..., 0], s[..., 2], self.windows.t[idx], values, self.active)
            out.append(np.stack([np.broadcast_to(xm, s.shape[:2]), np.broadcast_to(thm, s.shape[:2])], -1))
            lo += idx.size
        return out


class SoftL1Norm:
    """``mujoco.minimize.Norm``: half the objective ``sum rho(r[:n_data]) + |r[n_data:]|^2``,
    rho the soft-L1 loss of scale ``c`` (``r^2`` for ``c = None``); the prior rows that
    follow the data rows are quadratic."""

    def __init__(self, n_data: int, c: float | None):
        self.n_data = int(n_data)
        self.c = None if c is None else float(c)

    def weights(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Half the loss's first and second derivatives at ``r``."""
        r = np.asarray(r, float).ravel()
        g, h = r.copy(), np.ones_like(r)
        if self.c is not None:
            d = r[:self.n_data]
            q = 1.0 + (d / self.c) ** 2
            g[:self.n_data] = d / np.sqrt(q)
            h[:self.n_data] = q ** -1.5
        return g, h

    def objective(self, r: np.ndarray) -> float:
        """``sum rho + |prior|^2`` (twice ``value``)."""
        r = np.asarray(r, float).ravel()
        d, p = r[:self.n_data], r[self.n_data:]
        c = self.c
        data = float(d @ d) if c is None else float(np.sum(2 * c * c * (np.sqrt(1 + (d / c) ** 2) - 1)))
        return data + float(p @ p)

    def value(self, r):
        return 0.5 * self.objective(r)

    def grad_hess(self, r, proj):
        g, h = self.weights(r)
        return proj.T @ g[:, None], proj.T @ (h[:, None] * proj)


def _mujoco_norm(n_data: int, c: float | None):
    """``SoftL1Norm`` as a subclass of ``mujoco.minimize.Norm`` (its abstract base)."""
    from mujoco import minimize

    cls = type("MujocoSoftL1", (SoftL1Norm, minimize.Norm), {})
    return cls(n_data, c)


@contextlib.contextmanager
def _quiet_absl():
    """``mujoco.sysid`` warns through absl logging (e.g. a start on a bound): keep it off
    the user's stderr for the duration of the fit, then restore the level."""
    try:
        from absl import logging as absl_logging
    except ImportError:  # pragma: no cover - mujoco[sysid] depends on absl
        yield
        return
    old = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.ERROR)
    try:
        yield
    finally:
        absl_logging.set_verbosity(old)


class _Projected:
    """The variable-projection residual and Jacobian of ``problem`` in ``xi``."""

    def __init__(self, problem: FitProblem, sim: WindowRollout, zeta0: np.ndarray):
        self.problem = problem
        self.sim = sim
        w = problem.windows
        self.n = w.n
        self.nr = 2 * (w.n_intervals + 1)
        self.norm = SoftL1Norm(self.n * self.nr, problem.loss_scale)
        self.idx = np.arange(self.n)
        self.z = np.asarray(zeta0, float).reshape(self.n, 4).copy()
        self.base_xi: np.ndarray | None = None
        self.sens: np.ndarray | None = None  # (N, 4, P) d zeta / d xi at base_xi
        self.last: tuple | None = None  # xi, zeta, r, d r / d zeta of the last evaluation
        self.last_jac: tuple | None = None  # xi, Jacobian
        self.evaluations = 0  # window rollouts

    # --- window residuals ---------------------------------------------------------------

    def window_residuals(self, jobs) -> list[np.ndarray]:
        """Jobs ``(xi, window indices, zeta rows)`` -> weighted residuals (n, R) each."""
        p, w = self.problem, self.problem.windows
        mj = []
        if not any(np.size(idx) for _, idx, _ in jobs):
            return [np.zeros((0, self.nr)) for _ in jobs]
        for xi, idx, z in jobs:
            values = p.values(xi)
            g = p.guess[idx] + STATE_SCALE * z
            true = np.stack(measured_to_true(NUMPY, tuple(g.T), w.t[idx, 0], values, p.active), axis=-1)
            mj.append((values, idx, true))
            self.evaluations += idx.size
        preds = self.sim.measure(mj)
        out = []
        for (_, idx, _), pred in zip(jobs, preds):
            r = (pred - w.y[idx]) / p.sigma * w.mask[idx][..., None]
            out.append(r.reshape(idx.size, self.nr))
        return out

    def _window_cost(self, r: np.ndarray) -> np.ndarray:
        c = self.problem.loss_scale
        if c is None:
            return np.sum(r**2, axis=1)
        return np.sum(2 * c * c * (np.sqrt(1 + (r / c) ** 2) - 1), axis=1)

    def _weights(self, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = self.problem.loss_scale
        if c is None:
            return r, np.ones_like(r)
        q = 1.0 + (r / c) ** 2
        return r / np.sqrt(q), q ** -1.5

    def _state_jobs(self, xi, idx, z):
        return [(xi, idx, z)] + [(xi, idx, z + dz) for dz in _fd_steps()]

    def state_jacobian(self, xi, idx, z):
        """Residuals (n, R) and d r / d zeta (n, R, 4) at ``z`` rows of windows ``idx``."""
        rs = self.window_residuals(self._state_jobs(xi, idx, z))
        jz = np.stack([(rs[i + 1] - rs[0]) / FD_ZETA for i in range(4)], axis=-1)
        return rs[0], jz

    def solve_states(self, xi: np.ndarray, z0: np.ndarray):
        """Per-window Levenberg-Marquardt on the 4 initial states, ``xi`` held: the states
        (N, 4), the residuals (N, R) and d r / d zeta (N, R, 4) there."""
        n = self.n
        z = z0.copy()
        r, jz = self.state_jacobian(xi, self.idx, z)
        cost = self._window_cost(r)
        lam = np.full(n, 1e-4)
        todo = np.arange(n)
        finished = np.zeros(n, bool)
        for _ in range(INNER_ITERATIONS):
            g, h = self._weights(r[todo])
            J = jz[todo]
            H = np.einsum("nri,nr,nrj->nij", J, h, J)
            grad = np.einsum("nri,nr->ni", J, g)
            D = np.einsum("nii->ni", H)
            step = -np.linalg.solve(H + (lam[todo, None] * D + 1e-12)[..., None] * np.eye(4),
                                    grad[..., None])[..., 0]
            pred = -(np.einsum("ni,ni->n", grad, step) + 0.5 * np.einsum("ni,nij,nj->n", step, H, step))
            keep = pred > INNER_TOL
            todo, step = todo[keep], step[keep]
            if todo.size == 0:
                break
            z_try = z[todo] + step
            # a step that promises little ends the window if it is accepted: its
            # Jacobian is not recomputed there (it moves by O(step), far below FD error)
            need = pred[keep] > INNER_LAST
            jobs = [(xi, todo, z_try)] + [(xi, todo[need], z_try[need] + dz) for dz in _fd_steps()]
            rs = self.window_residuals(jobs)
            r_try = rs[0]
            c_try = self._window_cost(r_try)
            ok = np.isfinite(c_try) & (c_try <= cost[todo])
            good = todo[ok]
            z[good], r[good], cost[good] = z_try[ok], r_try[ok], c_try[ok]
            jz_new = np.stack([(rr - r_try[need]) / FD_ZETA for rr in rs[1:]], axis=-1)
            upd = ok[need]
            jz[todo[need][upd]] = jz_new[upd]
            finished[todo[ok & ~need]] = True
            lam[good] = np.maximum(lam[good] / 10.0, 1e-9)
            lam[todo[~ok]] *= 10.0
            todo = todo[~finished[todo]]
            if todo.size == 0:
                break
        return z, r, jz

    # --- what the optimizer sees ------------------------------------------------------

    def predict_states(self, xi: np.ndarray) -> np.ndarray:
        """Warm start for the states at ``xi``: the last solution along its sensitivity."""
        if self.base_xi is None or self.sens is None:
            return self.z.copy()
        return self.z + np.einsum("nip,p->ni", self.sens, xi - self.base_xi)

    def residual(self, xi: np.ndarray) -> np.ndarray:
        """Data rows (at each window's own optimal state) then prior rows."""
        xi = np.asarray(xi, float)
        if self.last is None or not np.array_equal(self.last[0], xi):
            z, r, jz = self.solve_states(xi, self.predict_states(xi))
            self.last = (xi.copy(), z, r, jz)
        return np.concatenate([self.last[2].reshape(-1), self.problem.prior_residuals(xi)])

    def jacobian(self, xi: np.ndarray, cols: np.ndarray | None = None) -> np.ndarray:
        """Projected Jacobian (rows of ``residual``, P columns; only the columns ``cols``
        are differenced, the others are 0) at ``xi``; it also moves the warm-start point
        and sensitivity there."""
        p = self.problem
        xi = np.asarray(xi, float)
        if self.last_jac is not None and np.array_equal(self.last_jac[0], xi):
            return self.last_jac[1]
        self.residual(xi)
        _, z, r0, jz = self.last
        npar = xi.size
        _, hi = p.xi_bounds()
        cols = np.arange(npar) if cols is None else np.asarray(cols, int)
        jobs, steps = [], []
        for j in cols:
            e = np.zeros(npar)
            e[j] = FD_XI if xi[j] + FD_XI <= hi[j] else -FD_XI
            steps.append(e[j])
            jobs.append((xi + e, self.idx, z))
        rs = self.window_residuals(jobs) if jobs else []
        jp = np.zeros(r0.shape + (npar,))
        for k, j in enumerate(cols):
            jp[..., j] = (rs[k] - r0) / steps[k]
        _, h = self._weights(r0)
        A = np.einsum("nri,nr,nrj->nij", jz, h, jz) + 1e-12 * np.eye(4)
        B = np.einsum("nri,nr,nrj->nij", jz, h, jp)
        sens = -np.linalg.solve(A, B)  # (N, 4, P): d zeta / d xi at the inner optimum
        jred = jp + np.einsum("nri,nip->nrp", jz, sens)
        self.z, self.base_xi, self.sens = z.copy(), xi.copy(), sens
        idx, a, _ = p.prior_rows()
        jprior = np.zeros((idx.size, npar))
        jprior[np.arange(idx.size), idx] = a
        jac = np.concatenate([jred.reshape(-1, npar), jprior], axis=0)
        self.last_jac = (xi.copy(), jac)
        return jac


#: ``mujoco.minimize`` termination messages -> (status, converged).
_STATUS = {
    "norm(dx) < tol.": ("Solve_Succeeded", True),
    "norm(gradient) < tol.": ("Solve_Succeeded", True),
    # near the optimum the finite-difference model cannot promise a decrease any more
    "insufficient reduction.": ("Insufficient_Reduction", True),
    "maximum iterations reached.": ("Maximum_Iterations_Exceeded", False),
    "factorization failed.": ("Factorization_Failed", False),
}


def _termination(text: str) -> tuple[str, bool]:
    """Status from ``mujoco.minimize``'s final message (``optimize`` returns none)."""
    for line in reversed(text.splitlines()):
        if line.startswith("Terminated after"):
            for msg, out in _STATUS.items():
                if msg in line:
                    return out
    return "Unknown_Termination", False


def residuals(problem: FitProblem, xi: np.ndarray, zeta: np.ndarray, *, threads: int = 2) -> np.ndarray:
    """(N, R) weighted residuals of the MJCF at ``(xi, zeta)``, in the layout of
    ``scipy_fit.residuals`` (for the fit's residual-scale stage on this solver's model)."""
    check_realisable(problem)
    proj = _Projected(problem, WindowRollout(problem, threads=threads), np.asarray(zeta, float))
    return proj.window_residuals([(np.asarray(xi, float), proj.idx, proj.z)])[0]


def solve(problem: FitProblem, *, xi0: np.ndarray | None = None, zeta0: np.ndarray | None = None,
          max_iter: int = 100, tol: float = 1e-7, threads: int = 2, progress=sys.stderr,
          label: str = "fit", warm: bool = False, cache: dict | None = None) -> SolverOutput:
    """Solve ``problem`` on the MJCF with ``mujoco.sysid.optimize`` (see module doc)."""
    try:
        from mujoco import sysid
    except ImportError:  # pragma: no cover - a dependency of the project
        raise S2RError("--solver mujoco needs mujoco.sysid: pip install 'mujoco[sysid]'") from None
    if not hasattr(sysid, "optimize"):
        raise S2RError("--solver mujoco needs the mujoco[sysid] extra (mujoco.sysid is empty without it): "
                       "pip install 'mujoco[sysid]'")
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 0:
        raise S2RError(f"threads = {threads!r} must be an integer >= 0")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)) or max_iter < 1:
        raise S2RError(f"max_iter = {max_iter!r} must be a positive integer")
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise S2RError(f"tol = {tol!r} must be a positive number")
    check_realisable(problem)
    w = problem.windows
    n, npar = w.n, problem.n_free
    lo, hi = problem.xi_bounds()
    xi_start = np.zeros(npar) if xi0 is None else np.clip(np.asarray(xi0, float), lo, hi)
    z_start = np.zeros((n, 4)) if zeta0 is None else np.asarray(zeta0, float).reshape(n, 4)

    key = ("mujoco_fit", int(threads))
    sim = cache.get(key) if cache is not None else None
    if sim is None or not sim.serves(problem):
        sim = WindowRollout(problem, threads=int(threads))
        if cache is not None:
            cache[key] = sim
    proj = _Projected(problem, sim, z_start)

    # the optimizer's decision vector: the free parameters whose bounds do not coincide
    movable = np.flatnonzero(hi - lo > 1e-12)
    pdict = sysid.ParameterDict()
    for j, name in enumerate(problem.free):
        pdict.add(sysid.Parameter(name, float(xi_start[j]), float(lo[j]), float(hi[j]) if hi[j] > lo[j] else
                                  float(lo[j]) + 1.0, frozen=j not in movable))

    def xi_of(x) -> np.ndarray:
        xi = xi_start.copy()
        xi[movable] = np.asarray(x, float).reshape(-1)[:movable.size]
        return xi

    def residual_fn(x, params):
        x = np.asarray(x, float)
        cols = x.reshape(movable.size, -1)
        out = [proj.residual(xi_of(cols[:, k])) for k in range(cols.shape[1])]
        return [np.stack(out, axis=1)], None, None

    def jacobian_fn(x, r):
        return proj.jacobian(xi_of(x), movable)[:, movable]

    trace_info = {"iterations": 0}

    def callback(trace):
        log = trace[-1]
        if float(log.reduction) == 0.0:
            return  # the optimizer's final entry (a regular step always reduces)
        trace_info["iterations"] = len(trace)
        if progress is not None:
            progress.write(f"\r  {label}: mujoco.sysid iteration {len(trace):3d}  "
                           f"objective {2.0 * float(log.objective):.6g}   ")
            progress.flush()
        rel = [float(t.reduction) / max(1.0, float(t.objective)) for t in trace[-2:]]
        if len(rel) == 2 and all(v < tol for v in rel):
            raise _Stop()

    if movable.size == 0:
        proj.residual(xi_start)
        status, ok = "Nothing_To_Fit", True
    else:
        log_text = io.StringIO()
        # optimize() takes its own ``verbose``, so the backend runs at full verbosity:
        # its messages go to log_text (the final one gives the termination status)
        kwargs = dict(norm=_mujoco_norm(proj.norm.n_data, problem.loss_scale), jacobian=jacobian_fn,
                      x_scale="jac", max_iters=max_iter, xtol=tol, gtol=tol, mu_min=1e-8, mu_max=1e6,
                      mu_factor=10.0, iter_callback=callback, output=log_text)
        with _quiet_absl():
            try:
                _, result = sysid.optimize(pdict, residual_fn, optimizer="mujoco", verbose=False, **kwargs)
            except _Stop:
                # raised right after a step was accepted: the last evaluation is the point
                status, ok = "Objective_Stalled", True
            else:
                status, ok = _termination(log_text.getvalue())
                proj.residual(xi_of(result.x))
    if progress is not None:
        progress.write(f"\r  {label}: mujoco.sysid {trace_info['iterations']} iterations, "
                       f"{proj.evaluations} window rollouts, {status}\n")
        progress.flush()
    xi, zeta, r, _ = proj.last
    objective = proj.norm.objective(np.concatenate([r.reshape(-1), problem.prior_residuals(xi)]))
    return SolverOutput(xi, zeta, int(trace_info["iterations"]), ok, status, float(objective),
                        solver_status(status))
