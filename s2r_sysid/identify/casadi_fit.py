"""CasADi multiple-shooting fit with IPOPT.

Every window is one shooting interval whose initial state is a decision variable; inside
it the analytic model (the same ``s2r_sysid.sim.analytic`` code, run on casadi symbols)
takes RK4 substeps under the logged commands. The window residual function is built once
in SX and mapped over all windows. Latency is continuous: each substep's mean delayed
command is a sum over the commands that can reach it, weighted by their overlap with the
delayed substep (piecewise linear in the latency), inside a latency bracket.

IPOPT gets the Gauss-Newton Hessian of the soft-L1 objective through ``hess_lag`` (the
exact Hessian of a 600-window problem costs several times more per iteration and buys
little for a least-squares fit).
"""

from __future__ import annotations

import sys
from collections import OrderedDict
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from s2r_sysid import interrupt
from s2r_sysid.identify.problem import STATE_SCALE, FitProblem, measured_to_true
from s2r_sysid.identify.result import FitStatus, solver_status
from s2r_sysid.identify.windows import WARMUP_STEPS, WindowSet
from s2r_sysid.sim import analytic
from s2r_sysid.sim.ops import casadi_ops


@dataclass(frozen=True)
class SolverOutput:
    """What a solver returns: the optimum in scaled coordinates."""

    xi: np.ndarray  # (P,) scaled free parameters
    zeta: np.ndarray  # (N, 4) scaled window initial states
    iterations: int
    converged: bool
    message: str
    objective: float
    #: from the solver's status code (``result.solver_status`` / ``scipy_status``)
    status: FitStatus = FitStatus.FAILED


class FunctionCache:
    """The CasADi functions of a window structure, kept between fits.

    ``fit_episodes(..., cache=FunctionCache())`` (and ``solve``/``build_nlp``): fits of
    the same structure reuse the SX window function and its Jacobian expressions (and the
    derivative functions CasADi keeps on them) instead of building them again. The key
    is the structure only, never data: the active effects (names, parameters and the
    identity of their laws), the catalogue's parameter names, the window's intervals,
    substeps and warm-up steps, and the command segments per substep. So any fits may
    share one cache, whatever their logs, starting values, free parameters or loss.
    At most ``max_entries`` structures are kept (the least recently used is dropped).
    Without one a fit keeps its functions between its own stages only.
    """

    def __init__(self, max_entries: int = 8):
        if isinstance(max_entries, bool) or not isinstance(max_entries, int) or max_entries < 1:
            raise ValueError(f"FunctionCache: max_entries = {max_entries!r} must be a positive integer")
        self.max_entries = max_entries
        self._store: OrderedDict = OrderedDict()
        #: lookups that found / did not find their structure (for reports and tests)
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._store)

    def get(self, key):
        """The entry of ``key`` (``None`` if absent); counts a hit or a miss."""
        entry = self._store.get(key)
        if entry is None:
            self.misses += 1
            return None
        self._store.move_to_end(key)
        self.hits += 1
        return entry[1]

    def put(self, key, value, *, keep=()) -> None:
        """Store ``value`` under ``key``; ``keep``: objects the key names by identity (the
        effects' laws), held with the entry so their ids stay unique while it lives."""
        self._store[key] = (tuple(keep), value)
        self._store.move_to_end(key)
        while len(self._store) > self.max_entries:
            self._store.popitem(last=False)


def structure_key(problem: FitProblem, k_sub: int, k_warm: int) -> tuple:
    """What ``build_window_function`` depends on, beyond the data (see ``FunctionCache``)."""
    w = problem.windows
    laws = tuple((e.name, e.kind, e.structural, tuple(p.name for p in e.parameters), id(e.cart_force),
                  id(e.pivot_torque), id(e.command), id(e.measure), id(e.motor_force)) for e in problem.active)
    return (laws, problem.names, w.n_intervals, w.n_sub, w.warmup_starts().shape[1], k_sub, k_warm)


def command_segments(windows: WindowSet, bracket: tuple[float, float]):
    """Raw command segments for every substep and warm-up step of every window.

    Returns ``(sub, warm)``; each is ``(values, s0, s1)`` of shapes ``(N, M*S, K)`` and
    ``(N, W, Kw)`` (times relative to the step start, s).
    """
    d_lo, d_hi = bracket
    a = windows.substep_starts
    b = a + windows.h[..., None]
    aw = windows.warmup_starts()
    n, m, s = a.shape
    parts, wparts = [], []
    for e, ep in enumerate(windows.episodes):
        sel = np.flatnonzero(windows.episode == e)
        if sel.size == 0:
            continue
        sig = ep.commands
        parts.append((sel, sig.segments(a[sel].reshape(sel.size, m * s), b[sel].reshape(sel.size, m * s), d_lo, d_hi)))
        wparts.append((sel, sig.segments(aw[sel], aw[sel] + np.asarray(WARMUP_STEPS), d_lo, d_hi)))

    def assemble(chunks, width):
        k = max(c[1][0].shape[-1] for c in chunks)
        out = [np.zeros((n, width, k)) for _ in range(3)]
        for sel, arrs in chunks:
            kk = arrs[0].shape[-1]
            for o, arr in zip(out, arrs):
                o[sel, :, :kk] = arr
        return tuple(out)

    return assemble(parts, m * s), assemble(wparts, aw.shape[1])


def build_window_function(problem: FitProblem, k_sub: int, k_warm: int):
    """SX function ``(zeta, pfull, guess, h, seg..., warm..., y, mask, t, sigma) -> r``."""
    import casadi as ca

    ops = casadi_ops()
    w = problem.windows
    m, s = w.n_intervals, w.n_sub
    n_w = w.warmup_starts().shape[1]
    effects = problem.active
    names = problem.names
    pfull = ca.SX.sym("p", len(names))
    p = {n: pfull[i] for i, n in enumerate(names)}
    zeta = ca.SX.sym("zeta", 4)
    guess = ca.SX.sym("guess", 4)
    h = ca.SX.sym("h", m)
    su, s0, s1 = (ca.SX.sym(nm, m * s * k_sub) for nm in ("su", "s0", "s1"))
    wu, w0, w1 = (ca.SX.sym(nm, n_w * k_warm) for nm in ("wu", "w0", "w1"))
    y = ca.SX.sym("y", 2 * (m + 1))
    mask = ca.SX.sym("mask", m + 1)
    t = ca.SX.sym("t", m + 1)
    sigma = ca.SX.sym("sigma", 2)
    # The mean command over a substep and one RK4 substep are SX functions of their own,
    # called at every substep: calling an SX function on SX arguments inlines it, so the
    # window's expression is the same, but built in C++ rather than op by op in Python.
    mean_cmd_fn = {k: _mean_command_function(ops, names, effects, k) for k in {k_sub, k_warm}}

    def mean_cmd(vals, a0, a1, base, k, length):
        seg = slice(base * k, (base + 1) * k)
        return mean_cmd_fn[k](vals[seg], a0[seg], a1[seg], length, pfull)

    lag = analytic.has_motor_state(effects)
    step_fn = _substep_function(ops, names, effects)
    force0 = None
    if lag:
        u_warm = [mean_cmd(wu, w0, w1, q, k_warm, WARMUP_STEPS[q]) for q in range(n_w)]
        force0 = analytic.warmup_force(ops, p, u_warm, WARMUP_STEPS)
    state0 = measured_to_true(ops, [guess[i] + STATE_SCALE[i] * zeta[i] for i in range(4)], t[0], p, effects)
    state, force = ca.vertcat(*state0), force0 if lag else ca.SX(0.0)
    nodes = [state0]
    for i in range(m):
        for j in range(s):
            out = step_fn(state, force, mean_cmd(su, s0, s1, i * s + j, k_sub, h[i]), h[i], pfull)
            state, force = out[:4], out[4]
        nodes.append([state[c] for c in range(4)])
    res = []
    for j, st in enumerate(nodes):
        xm, thm = analytic.measure(ops, st[0], st[2], t[j], p, effects)
        res.append(mask[j] * (xm - y[2 * j]) / sigma[0])
        res.append(mask[j] * (thm - y[2 * j + 1]) / sigma[1])
    r = ca.vertcat(*res)
    inputs = [zeta, pfull, guess, h, su, s0, s1, wu, w0, w1, y, mask, t, sigma]
    return ca.Function("window", inputs, [r]), inputs


def _mean_command_function(ops, names, effects, k: int):
    """SX ``(values k, starts k, ends k, length, p) -> mean delayed mapped command`` over
    one substep from its ``k`` command segments (``command_segments``)."""
    import casadi as ca

    vals, a0, a1 = (ca.SX.sym(nm, k) for nm in ("v", "a0", "a1"))
    length = ca.SX.sym("length")
    pfull = ca.SX.sym("p", len(names))
    p = {n: pfull[i] for i, n in enumerate(names)}
    latency = p["latency"] if analytic.has_latency(effects) else 0.0
    acc = 0.0
    for q in range(k):
        ue = analytic.command_map(ops, vals[q], p, effects)
        overlap = ca.fmax(0.0, ca.fmin(length - latency, a1[q]) - ca.fmax(-latency, a0[q]))
        acc = acc + ue * overlap
    return ca.Function("mean_command", [vals, a0, a1, length, pfull], [acc / length])


def _substep_function(ops, names, effects):
    """SX ``(state 4, motor force, mean command, h, p) -> [state 4; motor force]``: one
    substep of ``analytic.integrate`` (the motor's exact lag step when ``motor_lag`` is
    active, then RK4 under the applied force)."""
    import casadi as ca

    st = ca.SX.sym("state", 4)
    force = ca.SX.sym("force")
    u = ca.SX.sym("u")
    h = ca.SX.sym("h")
    pfull = ca.SX.sym("p", len(names))
    p = {n: pfull[i] for i, n in enumerate(names)}
    # the substep of analytic.integrate, step for step
    target = p["force_max"] * u
    if analytic.has_motor_state(effects):
        applied, force_out = analytic.motor_step(ops, force, target, h, p["motor_tau"])
    else:
        applied, force_out = target, force
    nxt = analytic.rk4_step(ops, tuple(st[c] for c in range(4)), applied, h, p, effects)
    return ca.Function("substep", [st, force, u, h, pfull], [ca.vertcat(*nxt, force_out)])


def _data_matrices(problem: FitProblem):
    """Numeric per-window inputs as (rows, N) matrices, in build_window_function order."""
    w = problem.windows
    (su, s0, s1), (wu, w0, w1) = command_segments(w, problem.latency_bracket)
    n = w.n
    cols = lambda a: np.ascontiguousarray(a.reshape(n, -1).T)  # noqa: E731
    data = [cols(problem.guess), cols(w.h), cols(su), cols(s0), cols(s1), cols(wu), cols(w0), cols(w1),
            cols(w.y), cols(w.mask.astype(float)), cols(w.t), np.tile(problem.sigma[:, None], (1, n))]
    return data, su.shape[-1], wu.shape[-1]


class _Progress:
    """IPOPT iteration callback: one progress line per iteration on stderr."""

    def __init__(self, nx: int, label: str, stream):
        import casadi as ca

        outer = self

        class Cb(ca.Callback):
            def __init__(self):
                ca.Callback.__init__(self)
                self.construct("s2r_progress", {})

            def get_n_in(self):
                return ca.nlpsol_n_out()

            def get_n_out(self):
                return 1

            def get_name_in(self, i):
                return ca.nlpsol_out(i)

            def get_name_out(self, i):
                return "ret"

            def get_sparsity_in(self, i):
                name = ca.nlpsol_out(i)
                if name == "f":
                    return ca.Sparsity.dense(1, 1)
                if name in ("x", "lam_x"):
                    return ca.Sparsity.dense(nx, 1)
                return ca.Sparsity(0, 0)

            def eval(self, arg):
                outer.iterations += 1
                f = float(arg[ca.nlpsol_out().index("f")])
                outer.history.append(f)
                if outer.stream is not None:
                    outer.stream.write(f"\r  {outer.label}: IPOPT iteration {outer.iterations:3d}  "
                                       f"objective {f:.6g}   ")
                    outer.stream.flush()
                return [1 if outer.stalled() or interrupt.requested() else 0]  # 1: stop IPOPT

        self.label = label
        self.stream = stream
        self.iterations = 0
        self.history: list[float] = []
        self.callback = Cb()

    def stalled(self, *, rel: float = 1e-8, span: int = 4) -> bool:
        """True when the objective changed by less than ``rel`` over ``span`` iterations
        (the fit has converged in objective even if IPOPT's dual tolerance is not met)."""
        h = self.history
        if len(h) <= span:
            return False
        return abs(h[-1 - span] - h[-1]) <= rel * max(1.0, abs(h[-1]))

    def done(self):
        if self.stream is not None:
            self.stream.write("\n")
            self.stream.flush()


@dataclass(frozen=True)
class _Nlp:
    x: object
    obj: object
    hess: object
    #: ``(inputs, outputs)`` of ``fjac``, built only when asked for (the solver never is)
    fjac_expr: tuple
    data: list
    start: np.ndarray
    sel_scale: np.ndarray

    @cached_property
    def fjac(self):
        """SX ``(zeta, pfull, data...) -> (r, d r / d xi, d r / d zeta)`` of one window
        (``jacobian_blocks``); built on first use: creating it cost a third of the
        Function building of every IPOPT solve, which never calls it."""
        import casadi as ca

        return ca.Function("window_jacobian", *self.fjac_expr)


def build_nlp(problem: FitProblem, *, threads: int = 2, cache: FunctionCache | None = None) -> _Nlp:
    """The NLP over ``x = [xi; vec(zeta)]``: objective and Gauss-Newton ``hess_lag``;
    ``cache`` gives (and keeps) the window function and its Jacobian expressions."""
    import casadi as ca

    w = problem.windows
    n, npar = w.n, problem.n_free
    data, k_sub, k_warm = _data_matrices(problem)
    key = structure_key(problem, k_sub, k_warm)
    hit = cache.get(key) if cache is not None else None
    if hit is None:
        fwin, _ = build_window_function(problem, k_sub, k_warm)
        # per-window Jacobian expressions, built in SX on the window function (the
        # Gauss-Newton blocks below are built from them for each problem)
        z_s = ca.SX.sym("z", 4)
        p_s = ca.SX.sym("pf", len(problem.names))
        d_s = [ca.SX.sym(f"d{i}", dm.shape[0]) for i, dm in enumerate(data)]
        r_s = fwin(z_s, p_s, *d_s)
        jp_all, jz = ca.jacobian(r_s, p_s), ca.jacobian(r_s, z_s)
        hit = (fwin, z_s, p_s, d_s, r_s, jp_all, jz)
        if cache is not None:
            cache.put(key, hit, keep=problem.active)
    fwin, z_s, p_s, d_s, r_s, jp_all, jz = hit
    names = problem.names
    free_idx = [names.index(f) for f in problem.free]

    free_scale = ca.DM([problem.scales[f] for f in problem.free])
    # d r / d xi: chain rule through p = start + scale * xi
    jp = jp_all[:, free_idx] * ca.repmat(free_scale.T, r_s.shape[0], 1)
    c = problem.loss_scale
    jw = ca.horzcat(jp, jz)
    if c is not None:
        # curvature of the soft-L1 loss along each residual (rho''), not rho'/r: the
        # Gauss-Newton matrix then matches the true Hessian up to the residuals' own curvature
        wts = (1.0 + (r_s / c) ** 2) ** -1.5
        jw = jw * ca.repmat(ca.sqrt(wts), 1, npar + 4)
    hw = ca.mtimes(jw.T, jw)  # (P+4) x (P+4)
    # nonzeros of this window's part of the upper-triangular global Hessian, column-major:
    pp = [hw[i, j] for j in range(npar) for i in range(j + 1)]
    ps = []
    for cz in range(4):
        ps += [hw[i, npar + cz] for i in range(npar)]
        ps += [hw[npar + i, npar + cz] for i in range(cz + 1)]
    fblocks = ca.Function("blocks", [z_s, p_s] + d_s, [ca.vertcat(*pp), ca.vertcat(*ps)])
    fjac_expr = ([z_s, p_s] + d_s, [r_s, jp, jz])

    xi = ca.MX.sym("xi", npar)
    zeta = ca.MX.sym("zeta", 4, n)
    x = ca.vertcat(xi, ca.vec(zeta))
    start = np.array([problem.start[nm] for nm in names])
    sel_scale = np.zeros((len(names), npar))
    for col, (k, nm) in enumerate(zip(free_idx, problem.free)):
        sel_scale[k, col] = problem.scales[nm]
    pfull = ca.DM(start) + ca.mtimes(ca.DM(sel_scale), xi)
    dms = [ca.DM(dm) for dm in data]
    r_all = fwin.map(n, "thread", threads)(zeta, ca.repmat(pfull, 1, n), *dms)
    rv = ca.vec(r_all)
    loss = ca.sumsqr(rv) if c is None else ca.sum1(2 * c**2 * (ca.sqrt(1 + (rv / c) ** 2) - 1))
    p_idx, p_a, p_c = problem.prior_rows()
    prior_res = ca.vertcat(*[float(a) * (xi[int(j)] - float(cc)) for j, a, cc in zip(p_idx, p_a, p_c)]) \
        if p_idx.size else ca.MX(0, 1)
    obj = loss + ca.sumsqr(prior_res)

    pp_all, ps_all = fblocks.map(n, "thread", threads)(zeta, ca.repmat(pfull, 1, n), *dms)
    p_diag = np.zeros(npar)
    np.add.at(p_diag, p_idx, p_a**2)
    prior_diag = [float(p_diag[j]) if i == j else 0.0 for j in range(npar) for i in range(j + 1)]
    nz = ca.vertcat(2 * (ca.sum2(pp_all) + ca.DM(prior_diag)), 2 * ca.vec(ps_all))
    lam_f = ca.MX.sym("lam_f")
    hess = ca.Function("hess_lag", [x, ca.MX.sym("p", 0, 1), lam_f, ca.MX.sym("lam_g", 0, 1)],
                       [lam_f * ca.MX(_hessian_sparsity(npar, n), nz)],
                       ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"])
    return _Nlp(x, obj, hess, fjac_expr, data, start, sel_scale)


def solve(problem: FitProblem, *, xi0: np.ndarray | None = None, zeta0: np.ndarray | None = None,
          max_iter: int = 100, tol: float = 1e-7, threads: int = 2, progress=sys.stderr,
          label: str = "fit", warm: bool = False, cache: FunctionCache | None = None) -> SolverOutput:
    """Solve ``problem`` with IPOPT from ``(xi0, zeta0)``; ``warm`` starts the barrier
    small, for a start that is already near the optimum (a later stage); ``cache``
    (a ``FunctionCache``) keeps the window function between stages of one fit, or between
    fits of the same structure (other data)."""
    import casadi as ca

    n, npar = problem.windows.n, problem.n_free
    nlp = build_nlp(problem, threads=threads, cache=cache)
    prog = _Progress(npar + 4 * n, label, progress)
    opts = {
        "ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0, "ipopt.max_iter": max_iter,
        "ipopt.tol": tol, "ipopt.acceptable_tol": 1e-3, "ipopt.acceptable_iter": 3,
        "ipopt.acceptable_obj_change_tol": 1e-8,
        # objective per residual, so the tolerances mean the same for any amount of data
        "ipopt.obj_scaling_factor": 1.0 / max(1, int(problem.windows.mask.sum()) * 2),
        "ipopt.mu_strategy": "adaptive", "hess_lag": nlp.hess, "iteration_callback": prog.callback,
        "ipopt.nlp_scaling_method": "none",
        # a trial step can overflow the dynamics; IPOPT then cuts the step: no warning
        "show_eval_warnings": False,
    }
    if warm:
        opts.update({"ipopt.mu_init": 1e-5, "ipopt.bound_push": 1e-6, "ipopt.bound_frac": 1e-6,
                     "ipopt.warm_start_init_point": "yes"})
    solver = ca.nlpsol("s2r_fit", "ipopt", {"x": nlp.x, "f": nlp.obj}, opts)
    lo, hi = problem.xi_bounds()
    lbx = np.concatenate([lo, np.full(4 * n, -np.inf)])
    ubx = np.concatenate([hi, np.full(4 * n, np.inf)])
    x0 = np.concatenate([np.zeros(npar) if xi0 is None else np.clip(xi0, lo, hi),
                         np.zeros(4 * n) if zeta0 is None else np.asarray(zeta0).reshape(-1)])
    sol = solver(x0=x0, lbx=lbx, ubx=ubx)
    prog.done()
    interrupt.check()  # CasADi swallows a Ctrl-C or SIGTERM during the solve: raise it again
    stats = solver.stats()
    xs = np.asarray(sol["x"]).ravel()
    xi_opt, zeta_opt = xs[:npar], xs[npar:].reshape(n, 4)
    status = str(stats.get("return_status", ""))
    if status == "User_Requested_Stop" and prog.stalled():
        status = "Objective_Stalled"
    fit_status = solver_status(status, success=bool(stats.get("success", False)))
    ok = fit_status in (FitStatus.CONVERGED, FitStatus.ACCEPTABLE)
    return SolverOutput(xi_opt, zeta_opt, int(stats.get("iter_count", prog.iterations)), ok, status,
                        float(sol["f"]), fit_status)


def jacobian_blocks(problem: FitProblem, nlp: _Nlp, xi: np.ndarray, zeta: np.ndarray, *, threads: int = 2):
    """Residuals (N, R) and Jacobian blocks (N, R, P), (N, R, 4) at ``(xi, zeta)``."""
    n, npar = problem.windows.n, problem.n_free
    pf = nlp.start + nlp.sel_scale @ np.asarray(xi, float)
    r, jpv, jzv = nlp.fjac.map(n, "thread", threads)(np.asarray(zeta).T, np.tile(pf[:, None], (1, n)), *nlp.data)
    r = np.asarray(r).T
    rr = r.shape[1]
    jpv = np.asarray(jpv).reshape(rr, n, npar).transpose(1, 0, 2)
    jzv = np.asarray(jzv).reshape(rr, n, 4).transpose(1, 0, 2)
    return r, jpv, jzv


def _hessian_sparsity(npar: int, n: int):
    """Upper-triangular sparsity: dense param block, param-state and state-state blocks."""
    import casadi as ca

    rows, cols = [], []
    for j in range(npar):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    for w in range(n):
        for cz in range(4):
            col = npar + 4 * w + cz
            for i in range(npar):
                rows.append(i)
                cols.append(col)
            for i in range(cz + 1):
                rows.append(npar + 4 * w + i)
                cols.append(col)
    nx = npar + 4 * n
    sp = ca.Sparsity.triplet(nx, nx, rows, cols)
    # triplet() sorts column-major; our construction is already in that order
    return sp
