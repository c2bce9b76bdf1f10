"""Data checks: units, signs and scales that would give a silent wrong fit.

One implementation, used by ``log info`` (as warnings), by ``log import`` (on the
converted CSV columns, before anything is written) and by every command that reads logs
(``fit``, ``compare``, ``diagnose``: ``enforce`` refuses the obvious cases unless
``--force``). Each finding is a ``DataProblem`` naming the log, the field, what looks
wrong (with the value) and the fix:

=====================================  ==============================  ==================
finding                                rule                            fix
=====================================  ==============================  ==================
x in millimetres                       ``|x|`` > 20 track_half_length  ``--scale x=0.001``
                                       (or > ``X_MM`` m without it)
theta in degrees                       ``|theta|`` > 2 pi + 0.5 and    ``--scale theta=pi/180``
                                       impossible in radians
                                       (``theta_units``: turn rate,
                                       gravity, hanging angle)
u not normalised                       ``|u|`` > ``U_REFUSE``          ``--scale u=1/max|u|``
time in ms (or us)                     median frame interval >         ``--scale time=0.001``
                                       ``FRAME_INTERVAL_REFUSE_S``,
                                       or an episode longer than
                                       ``EPISODE_REFUSE_S``
theta sign flipped                     the importer's physics check    ``--sign theta=-1``
                                       (``check_signs``,
                                       ``x_ddot cos(theta)`` term)
                                       contradicts in most frames
theta offset by pi (hanging at 0)      the gravity term says the pole  ``--offset theta=pi``
                                       hangs at theta = 0 in most      (and ``--sign
                                       frames where it is identified,  theta=-1`` if the
                                       or a balancing controller holds coupling agreed)
                                       it at +-pi while the coupling
                                       term contradicts
=====================================  ==============================  ==================

Milder findings are warnings only (``refuse`` False): x beyond the track but within 20
times its half length, ``1 < |u| <= U_REFUSE``. Of the importer's three physics checks
the theta-sign (coupling) one and the gravity one are applied to MCAP logs, only in
episodes where the cart check agrees (theta's sign is defined relative to +x); the cart
check itself is confounded by slow frames. The gravity check is used only where it is
identifiable (``gravity_identifiable``: a balancing controller makes the cart follow the
angle and confounds it). Over the virtual rig's presets and experiments and the bundled
INI recordings the coupling check never contradicted correct data and always contradicted
flipped data, and the gravity check where identifiable told a pi offset from a flip.

Sample times: the physics checks take derivatives of x and theta over the frames' sample
times (``Episode.t_sample``: the rig's ``publish_time`` where every frame has one, else the
host's arrival time). Arrival times carry the host's read jitter, common to x and theta, which
shows as a coupling of either sign (a served chirp falling from upright was called "sign
flipped") or hides a real flip when it drowns the cart check.

Degrees or continuous radians: a wrapped angle stays within +-pi, but the contract also
allows a continuous theta, which a pole that goes over the top takes anywhere. Beyond
``THETA_DEG`` the data decide (``theta_units``) by what radians cannot do: turn faster
than ``OMEGA_MAX`` between frames, obey gravity only once multiplied by pi/180, or
start hanging at 180.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from s2r_sysid.errors import S2RError
from s2r_sysid.sim.commands import CommandSignal

#: ``|x|`` (m) beyond which x looks like millimetres when no track length is known.
X_MM = 5.0
#: ``|x|`` beyond this many track half lengths looks like millimetres.
X_MM_TRACKS = 20.0
#: ``|theta|`` (rad) within this is never taken for degrees (a wrapped angle stays within
#: +-pi); beyond it, ``theta_units`` tells continuous radians from degrees by the data.
THETA_DEG = 2 * math.pi + 0.5
#: A turn rate (rad/s) no cart-pole reaches: about 10 turns/s (a pole falling over the top
#: passes the bottom at sqrt(6 g / L), 11 rad/s for 0.5 m, 24 rad/s for 0.1 m).
OMEGA_MAX = 60.0
#: Fraction of the frame steps faster than ``OMEGA_MAX`` that calls theta degrees.
FAST_FRACTION = 0.05
#: A step this close (rad) to one or two whole turns is an unwrapping jump, not a rate.
TURN_JUMP_TOL = 0.25
#: Units (degrees) within which an episode's first half second hangs at 180 (mod 360).
HANG_DEG_TOL = 15.0
#: Seconds at an episode's start whose median is its starting angle.
HANG_WINDOW_S = 0.5
#: ``|corr(x_ddot cos(theta), sin(theta))|`` above which the gravity term is confounded
#: (a balancing controller makes the cart follow the angle) and not used for the pi offset.
GRAVITY_COLLINEAR = 0.8
#: ``|u|`` beyond this is refused (a scale, not an overshoot); beyond 1 it is warned.
U_REFUSE = 1.5
#: ``|u|`` up to ``1 + U_TOLERANCE`` counts as in [-1, 1] (rounding of a scale factor).
U_TOLERANCE = 1e-6
#: A median frame interval (s) beyond this looks like time in ms (50 Hz in ms: 20 "s").
FRAME_INTERVAL_REFUSE_S = 0.9
#: An episode (s) longer than this looks like time in ms.
EPISODE_REFUSE_S = 1e4
#: Fraction of the frames (in conclusive episodes) where the theta-sign check must
#: contradict for a flipped theta to be reported.
SIGN_MAJORITY = 2.0 / 3.0

DEG = math.pi / 180.0
#: Verdicts of a sign check.
OK, CONTRADICTS, INCONCLUSIVE = "ok", "contradicts", "inconclusive"
#: |t statistic| needed to call a regression coefficient's sign.
T_SIGNIFICANT = 3.0


class DataProblem(NamedTuple):
    """One finding: ``log`` (path or CSV), ``field`` (``x``, ``theta``, ``u``, ``time``),
    ``value`` (the offending value), ``problem`` (what looks wrong), ``fix`` (the option
    that repairs it, e.g. ``--scale x=0.001``) and ``refuse`` (obvious: commands that read
    logs refuse it unless ``--force``)."""

    log: str
    field: str
    value: float
    problem: str
    fix: str
    refuse: bool = True

    @property
    def text(self) -> str:
        """``FIELD: PROBLEM; fix: FIX`` (without the log: ``log info`` lists per file)."""
        return f"{self.field}: {self.problem}; fix: {self.fix}"

    def line(self, *, hint: str = "") -> str:
        """One line naming the log, the field, the value and the fix."""
        return f"{self.log}: {self.text}{hint}"


def check_values(log: str, *, t: Iterable[np.ndarray], x: np.ndarray, theta: np.ndarray, u: np.ndarray,
                 track_half_length: float | None = None, recordings=None) -> list[DataProblem]:
    """Unit and scale checks of pooled samples (SI units expected). ``t``: the frame times
    (s) of each episode or recording, for the frame-interval and span checks.
    ``recordings``: ``(t, x, theta, u)`` per episode, u at the frame times (or None), or a
    function returning them, for telling continuous radians from degrees (``theta_units``,
    only called when ``|theta|`` exceeds ``THETA_DEG``); without it they are cut from
    the pooled ``x``, ``theta`` (and ``u`` when it has one value per frame) by ``t``."""
    out: list[DataProblem] = []
    t = [np.asarray(tt, float) for tt in t]
    x_all, th_all, u_all = (np.asarray(a, float) for a in (x, theta, u))
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    th = np.asarray(theta, float)
    th = th[np.isfinite(th)]
    u = np.asarray(u, float)
    u = u[np.isfinite(u)]
    half = track_half_length
    if x.size:
        xmax = float(np.max(np.abs(x)))
        if half is not None and xmax > X_MM_TRACKS * half:
            out.append(DataProblem(log, "x", xmax, f"reaches {xmax:.4g} m, more than {X_MM_TRACKS:g} times "
                                   f"track_half_length_m {half:g}: looks like millimetres (expected m)",
                                   "--scale x=0.001"))
        elif half is not None and xmax > 2.0 * half:
            out.append(DataProblem(log, "x", xmax, f"reaches {xmax:.4g} m, more than twice track_half_length_m "
                                   f"{half:g}", "check the x offset (--offset x=...) and track_half_length_m",
                                   refuse=False))
        elif half is None and xmax > X_MM:
            out.append(DataProblem(log, "x", xmax, f"reaches {xmax:.4g}: looks like millimetres "
                                   "(expected m, 0 at track centre)", "--scale x=0.001"))
        elif half is not None:
            beyond = int(np.count_nonzero(np.abs(x) > half * 1.02))
            if beyond:
                out.append(DataProblem(log, "x", xmax, f"{beyond} frames beyond the track "
                                       f"(|x| > track_half_length_m {half:g} m)",
                                       "check the x offset (--offset x=...) and track_half_length_m", refuse=False))
    if th.size:
        amax = float(np.max(np.abs(th)))
        if amax > THETA_DEG:
            if recordings is None:
                recs = _split_recordings(t, x_all, th_all, u_all)
            else:
                recs = recordings() if callable(recordings) else recordings
            why = theta_units(recs)
            if why is not None:
                out.append(DataProblem(log, "theta", amax, f"reaches {amax:.4g}: looks like degrees, not "
                                       f"continuous radians ({why})", f"--scale theta={DEG!r}"))
    if u.size:
        umax = float(np.max(np.abs(u)))
        outside = int(np.count_nonzero(np.abs(u) > 1.0 + U_TOLERANCE))
        if outside:
            rng = f"{outside} commands outside [-1, 1] (range {u.min():.4g} .. {u.max():.4g})"
            if umax > U_REFUSE:
                out.append(DataProblem(log, "u", umax, f"{rng}: not normalised", f"--scale u={1.0 / umax!r} "
                                       f"(1/{umax:.4g})"))
            else:
                out.append(DataProblem(log, "u", umax, rng, f"--scale u={1.0 / umax!r} to normalise",
                                       refuse=False))
    intervals, longest = [], 0.0
    for tt in t:
        tt = np.asarray(tt, float)
        tt = tt[np.isfinite(tt)]
        if tt.size > 1:
            d = np.diff(tt)
            intervals.append(d[d > 0])
            longest = max(longest, float(tt[-1] - tt[0]))
    d = np.concatenate(intervals) if intervals else np.zeros(0)
    med = float(np.median(d)) if d.size else math.nan
    if d.size and med > FRAME_INTERVAL_REFUSE_S:
        scale = 1e-3 if med < 1e3 * FRAME_INTERVAL_REFUSE_S else 1e-6
        unit = "ms" if scale == 1e-3 else "us"
        out.append(DataProblem(log, "time", med, f"median frame interval {med:.4g} s "
                               f"({1.0 / med:.3g} Hz): looks like {unit} (expected s)", f"--scale time={scale:g}"))
    elif longest > EPISODE_REFUSE_S:
        out.append(DataProblem(log, "time", longest, f"one episode spans {longest:.4g} s without a break: "
                               "looks like ms (expected s)", "--scale time=0.001"))
    return out


def _split_recordings(t: Sequence[np.ndarray], x: np.ndarray, theta: np.ndarray, u: np.ndarray) -> list:
    """``(t, x, theta, u)`` per recording, cut from pooled arrays by the lengths of ``t``
    (``x`` and ``u`` None where they do not have one value per frame)."""
    n = sum(tt.size for tt in t)
    if theta.size != n:
        return []
    cut = np.cumsum([tt.size for tt in t])[:-1]
    ths = np.split(theta, cut)
    xs = np.split(x, cut) if x.size == n else [None] * len(t)
    us = np.split(u, cut) if u.size == n else [None] * len(t)
    return list(zip(t, xs, ths, us))


def gravity_identifiable(t: np.ndarray, x: np.ndarray, theta: np.ndarray) -> bool:
    """Whether the importer's gravity check can be trusted on this recording: the
    regressors ``sin(theta)`` and ``x_ddot cos(theta)`` are not collinear beyond
    ``GRAVITY_COLLINEAR`` (a balancing controller makes the cart follow the angle, and the
    regression then cannot tell gravity from the cart)."""

    t, x, th = (np.asarray(a, float) for a in (t, x, theta))
    keep = np.concatenate([[True], np.diff(t) > 0])
    t, x, th = t[keep], x[keep], np.unwrap(th[keep])
    if t.size < 10:
        return False
    _, ax = _derivatives(t, x)
    a, b = np.sin(th[1:-1]), ax * np.cos(th[1:-1])
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    if a.size < 10 or np.std(a) == 0 or np.std(b) == 0:
        return False
    return abs(float(np.corrcoef(a, b)[0, 1])) < GRAVITY_COLLINEAR


def theta_units(recordings: Iterable[tuple]) -> str | None:
    """Why ``theta`` (beyond ``THETA_DEG`` somewhere) cannot be radians, or None when it can
    (continuous radians). ``recordings``: ``(t, x, theta, u)`` per episode, ``u`` at the
    frame times (``x``, ``u`` may be None: no physics check). A range says nothing about
    continuous radians, so the tests are what radians cannot do:

    1. turn rate: at least ``FAST_FRACTION`` of the frame steps (and 3) would turn the pole
       faster than ``OMEGA_MAX`` rad/s (a step of one or two whole turns, within
       ``TURN_JUMP_TOL``, is an unwrapping jump and is not counted); degrees multiply
       every rate by 57, and a degrees log wrapped to +-180 jumps by 360 at each wrap;
    2. gravity against theta modulo one turn: the importer's gravity check
       (``check_signs``, ``theta_ddot ~ +g sin(theta)``) holds for
       ``theta * pi / 180`` and not for ``theta``, in more frames than the reverse (only in
       recordings where it is identifiable, ``gravity_identifiable``, under both);
    3. the hanging angle: most episodes start (median of their first ``HANG_WINDOW_S`` s)
       within ``HANG_DEG_TOL`` of 180 (mod 360), an angle where a pole cannot rest in
       radians (``|sin| > 0.3``), and the gravity check holds for ``theta`` nowhere.
    """

    steps = fast = 0
    rad_ok = deg_only = 0
    episodes = hanging = 0
    for t, x, th, u in recordings:
        t, th = np.asarray(t, float), np.asarray(th, float)
        ok = np.isfinite(t) & np.isfinite(th)
        if x is not None and u is not None:
            x, u = np.asarray(x, float), np.asarray(u, float)
            ok &= np.isfinite(x) & np.isfinite(u)
        t, th = t[ok], th[ok]
        if t.size == 0:
            continue
        episodes += 1
        start = th[t <= t[0] + HANG_WINDOW_S]
        t_start = float(np.median(start))
        if abs(math.remainder(t_start - 180.0, 360.0)) <= HANG_DEG_TOL and abs(math.sin(t_start)) > 0.3:
            hanging += 1
        dt, d = np.diff(t), np.diff(th)
        keep = dt > 0
        dt, d = dt[keep], np.abs(d[keep])
        jump = np.zeros(d.size, bool)
        for k in (1, 2):
            jump |= np.abs(d - k * 2 * math.pi) < TURN_JUMP_TOL
        steps += int(d.size)
        fast += int(np.count_nonzero((d > OMEGA_MAX * dt) & ~jump))
        if x is None or u is None or t.size < 20:
            continue
        x, u = x[ok], u[ok]
        if not (gravity_identifiable(t, x, th) and gravity_identifiable(t, x, th * DEG)):
            continue
        as_rad = next(c for c in check_signs(t, x, th, u) if "sin" in c.test)
        as_deg = next(c for c in check_signs(t, x, th * DEG, u) if "sin" in c.test)
        if as_rad.verdict == OK:
            rad_ok += int(t.size)
        elif as_deg.verdict == OK:
            deg_only += int(t.size)
    if fast >= 3 and fast >= FAST_FRACTION * steps:
        return (f"{fast} of {steps} frame steps would turn the pole faster than {OMEGA_MAX:g} rad/s, "
                "about 10 turns/s")
    if deg_only > rad_ok:
        return (f"gravity acts on theta * pi / 180, not on theta, in {deg_only} frames "
                f"(on theta in {rad_ok})")
    if rad_ok == 0 and episodes and hanging > episodes / 2:
        return (f"{hanging} of {episodes} episodes start hanging at 180 (mod 360), "
                "where no pole rests in radians")
    return None


def commands_at_frames(t_meas: np.ndarray, t_cmd: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The command holding at each frame (zero-order hold; 0 before the first)."""
    if np.asarray(t_cmd).size == 0:
        return np.zeros(np.asarray(t_meas).size)
    return CommandSignal(t_cmd, u).value_at(t_meas)


# --- physics sign checks -----------------------------------------------------------------


@dataclass(frozen=True)
class SignCheck:
    """One physics check of the sign conventions."""

    quantity: str
    test: str
    coefficient: float
    t_stat: float
    expected: str
    verdict: str
    message: str


def _ols(X: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least squares: coefficients, their t statistics, R^2."""
    ok = np.isfinite(y) & np.all(np.isfinite(X), axis=1)
    X, y = X[ok], y[ok]
    n, k = X.shape
    if n <= k + 2:
        return np.zeros(k), np.zeros(k), 0.0
    coef, *_ = np.linalg.lstsq(X, y, rcond=None)
    r = y - X @ coef
    dof = max(n - k, 1)
    s2 = float(r @ r) / dof
    try:
        cov = s2 * np.linalg.inv(X.T @ X)
        se = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    except np.linalg.LinAlgError:
        return coef, np.zeros(k), 0.0
    var = float(np.var(y))
    r2 = 1.0 - float(np.var(r)) / var if var > 0 else 0.0
    return coef, coef / se, r2


def _derivatives(t, v):
    """Central first and second differences on a non-uniform grid, at samples 1..n-2."""
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        d1 = np.diff(v) / dt
        vel = (v[2:] - v[:-2]) / (t[2:] - t[:-2])
        acc = np.diff(d1) / (0.5 * (dt[1:] + dt[:-1]))
    return vel, acc


def _verdict(coef, tstat, want_positive: bool) -> str:
    if abs(tstat) < T_SIGNIFICANT:
        return INCONCLUSIVE
    return OK if (coef > 0) == want_positive else CONTRADICTS


def check_signs(t: np.ndarray, x: np.ndarray, theta: np.ndarray, u: np.ndarray,
                *, max_lag: int = 3) -> tuple[SignCheck, ...]:
    """Physics checks of the sign conventions of one recording (see the module docstring).

    Splits on non-increasing time; the command lag (0..``max_lag`` frames) that explains
    the cart acceleration best is used for the cart check."""
    t = np.asarray(t, float)
    order_ok = np.all(np.diff(t) > 0)
    if not order_ok:
        keep = np.concatenate([[True], np.diff(t) > 0])
        t, x, theta, u = t[keep], x[keep], theta[keep], u[keep]
    th = np.unwrap(theta)
    n = t.size
    checks = []
    if n < 10:
        msg = f"only {n} frames: too few to check the signs"
        return (SignCheck("x", "cart accelerates with u", 0.0, 0.0, "> 0", INCONCLUSIVE, msg),)
    vx, ax = _derivatives(t, x)
    vth, ath = _derivatives(t, th)
    best = None
    for lag in range(0, max_lag + 1):
        idx = np.arange(1, n - 1)
        src = idx - lag
        ok = src >= 0
        X = np.c_[u[src[ok]], vx[ok], np.ones(ok.sum())]
        coef, ts, r2 = _ols(X, ax[ok])
        if best is None or r2 > best[3]:
            best = (lag, coef[0], ts[0], r2)
    lag, c, ts, r2 = best
    v = _verdict(c, ts, True)
    # pole: theta_ddot = a sin(theta) + b x_ddot cos(theta) + c theta_dot + d
    s, cth = np.sin(th[1:-1]), np.cos(th[1:-1])
    X = np.c_[s, ax * cth, vth, np.ones(s.size)]
    coef, tsv, r2 = _ols(X, ath)
    g_c, g_t = float(coef[0]), float(tsv[0])
    k_c, k_t = float(coef[1]), float(tsv[1])
    vk = _verdict(k_c, k_t, False)
    # theta's sign is defined relative to +x: a flipped x fails both checks
    if v == OK:
        msg = f"cart accelerates the way u pushes (coefficient {c:.3g} m/s^2 per unit u, t = {ts:.1f}, lag {lag} frames)"
    elif v == CONTRADICTS:
        fix = ("try --sign x=-1 (and x_dot): theta then agrees too" if vk == CONTRADICTS else
               "try flipping u (--sign u=-1), or both x and theta")
        msg = (f"cart accelerates AGAINST u (coefficient {c:.3g} m/s^2 per unit u, t = {ts:.1f}): "
               f"x or u has the wrong sign; {fix}")
    else:
        msg = f"cart acceleration vs u inconclusive (t = {ts:.1f}); u may not vary enough"
    checks.append(SignCheck("x", "cart acceleration ~ u", float(c), float(ts), "> 0", v, msg))
    if vk == OK:
        msg = (f"pole tips against the cart's acceleration, as theta > 0 toward +x requires "
               f"(x_ddot cos(theta) coefficient {k_c:.3g} 1/m, t = {k_t:.1f})")
    elif vk == CONTRADICTS:
        vg0 = _verdict(g_c, g_t, True)
        if vg0 == CONTRADICTS:
            fix = "theta = 0 looks like hanging (see the gravity check)"
        elif v == CONTRADICTS:
            fix = "flip x (see the x check)"
        else:
            fix = "try --sign theta=-1 (and theta_dot)"
        msg = (f"theta sign contradicts x: the pole tips WITH the cart's acceleration "
               f"(x_ddot cos(theta) coefficient {k_c:.3g} 1/m, t = {k_t:.1f}); {fix}")
    else:
        msg = f"theta vs cart acceleration inconclusive (t = {k_t:.1f})"
    checks.append(SignCheck("theta", "theta_ddot ~ -x_ddot cos(theta)", k_c, k_t, "< 0", vk, msg))
    vg = _verdict(g_c, g_t, True)
    if vg == OK:
        length = 3 * 9.81 / (2 * g_c) if g_c > 0 else math.nan
        msg = (f"gravity term has the upright sign (sin(theta) coefficient {g_c:.3g} 1/s^2, t = {g_t:.1f}; "
               f"a uniform pole of about {length:.3g} m)")
    elif vg == CONTRADICTS:
        fix = ("try --offset theta=3.141592653589793" if vk != OK else
               "try --offset theta=3.141592653589793 and --sign theta=-1 (the coupling term then agrees too)")
        msg = (f"theta = 0 looks like HANGING, not upright (sin(theta) coefficient {g_c:.3g} 1/s^2, "
               f"t = {g_t:.1f}); {fix}")
    else:
        msg = f"gravity term inconclusive (t = {g_t:.1f}): the pole may not move enough"
    checks.append(SignCheck("theta", "theta_ddot ~ +g sin(theta)", g_c, g_t, "> 0", vg, msg))
    return tuple(checks)


def check_theta_sign(log: str, recordings: Iterable[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]
                     ) -> DataProblem | None:
    """The importer's theta-sign physics checks (``check_signs``) over
    ``(t, x, theta, u)`` recordings (u at the frame times), in the recordings where the
    cart check agrees:

    * a pi offset (theta = 0 hanging), when the gravity term says the pole hangs at
      theta = 0 (``sin(theta)`` coefficient significantly negative) in at least
      ``SIGN_MAJORITY`` of the frames where it is conclusive and identifiable
      (``gravity_identifiable``): fix ``--offset theta=pi``, with ``--sign theta=-1`` too
      when the coupling term agreed (as ``pi - theta`` makes it);
    * a pi offset too when, where the gravity term is confounded by a balancing controller
      (the cart follows the angle), the coupling term contradicts in frames resting near
      theta = +-pi in at least ``SIGN_MAJORITY`` of the frames where it contradicts: a
      balanced pole is upright, not hanging;
    * else a flipped sign, when the coupling term contradicts in at least
      ``SIGN_MAJORITY`` of the frames where it is conclusive."""
    agree = against = 0
    worst = None
    hangs = stands = 0  # identifiable frames where gravity says hanging at 0 / upright at 0
    hang_flipped = hang_kept = 0  # of the hanging ones: the coupling term agrees / contradicts
    balanced_at_pi = 0  # contradicting frames of a balancing controller resting near +-pi
    worst_g = None
    for t, x, th, u in recordings:
        t, x, th, u = (np.asarray(a, float) for a in (t, x, th, u))
        ok = np.isfinite(t) & np.isfinite(x) & np.isfinite(th) & np.isfinite(u)
        if ok.sum() < 10:
            continue
        t, x, th, u = t[ok], x[ok], th[ok], u[ok]
        checks = check_signs(t, x, th, u)
        cart = next((c for c in checks if c.quantity == "x"), None)
        sign = next((c for c in checks if c.quantity == "theta" and "x_ddot" in c.test), None)
        grav = next((c for c in checks if c.quantity == "theta" and "sin" in c.test), None)
        if cart is None or sign is None or cart.verdict != OK:
            continue
        n = int(t.size)
        identifiable = gravity_identifiable(t, x, th)
        if grav is not None and grav.verdict != INCONCLUSIVE and identifiable:
            if grav.verdict == CONTRADICTS:
                hangs += n
                if sign.verdict == OK:
                    hang_flipped += n
                elif sign.verdict == CONTRADICTS:
                    hang_kept += n
                if worst_g is None or abs(grav.t_stat) > abs(worst_g.t_stat):
                    worst_g = grav
            else:
                stands += n
        if sign.verdict == INCONCLUSIVE:
            continue
        if sign.verdict == CONTRADICTS:
            against += n
            if not identifiable and float(np.median(np.cos(th))) < -0.5:
                balanced_at_pi += n
            if worst is None or abs(sign.t_stat) > abs(worst.t_stat):
                worst = sign
        else:
            agree += n
    pi_fix = f"--offset theta={math.pi!r}"
    if worst_g is not None and hangs >= SIGN_MAJORITY * (hangs + stands):
        fix, also = pi_fix, ""
        if hang_flipped > hang_kept:
            fix += " --sign theta=-1"
            also = "; the coupling term then says the sign is flipped too"
        return DataProblem(log, "theta", float(worst_g.coefficient),
                           f"looks offset by pi: the pole hangs at theta = 0 (gravity pulls it back to 0 in {hangs} "
                           f"of {hangs + stands} frames: sin(theta) coefficient {worst_g.coefficient:.3g} 1/s^2, "
                           f"t = {worst_g.t_stat:.1f}); the contract puts hanging at +-pi{also}", fix)
    if worst is None or against < SIGN_MAJORITY * (agree + against):
        return None
    if balanced_at_pi >= SIGN_MAJORITY * against:
        return DataProblem(log, "theta", float(worst.coefficient),
                           f"looks offset by pi: a balancing controller (the cart follows theta) holds the pole "
                           f"near theta = +-pi in {balanced_at_pi} of {agree + against} frames, and the pole tips WITH "
                           f"the cart's acceleration there (x_ddot cos(theta) coefficient {worst.coefficient:.3g} 1/m, "
                           f"t = {worst.t_stat:.1f}); the contract puts upright at 0, hanging at +-pi", pi_fix)
    return DataProblem(log, "theta", float(worst.coefficient),
                       f"sign looks flipped: the pole tips WITH the cart's acceleration in {against} of "
                       f"{agree + against} frames (x_ddot cos(theta) coefficient {worst.coefficient:.3g} 1/m, "
                       f"t = {worst.t_stat:.1f}; theta > 0 must lean toward +x)", "--sign theta=-1")


def check_episodes(log: str, episodes: Sequence, *, track_half_length: float | None = None,
                   signs: bool = True) -> list[DataProblem]:
    """``check_values`` and ``check_theta_sign`` over the episodes of one log."""
    eps = list(episodes)

    def pooled(name):
        return np.concatenate([np.asarray(getattr(e, name), float) for e in eps]) if eps else np.zeros(0)

    # the physics checks take derivatives: over the rig's sample times where the log has them
    # (Episode.t_sample), not over the host's arrival times (its read jitter is common to x
    # and theta and shows as a coupling of either sign, or as a turn rate no pole has)
    def recordings():  # for telling continuous radians from degrees, only if theta needs it
        return [(e.t_sample, e.x, e.theta, commands_at_frames(e.t_sample, e.t_cmd, e.u) if e.t_cmd.size else None)
                for e in eps]

    out = check_values(log, t=[e.t_meas for e in eps], x=pooled("x"), theta=pooled("theta"), u=pooled("u"),
                       track_half_length=track_half_length, recordings=recordings)
    # the sign check needs SI data: skip it when the units are already refused
    if signs and not any(p.refuse for p in out):
        p = check_theta_sign(log, ((e.t_sample, e.x, e.theta_unwrapped,
                                    commands_at_frames(e.t_sample, e.t_cmd, e.u)) for e in eps if e.t_cmd.size))
        if p is not None:
            out.append(p)
    return out


def check_log(log) -> list[DataProblem]:
    """Every check of a read ``Log`` (``logio.reader.Log``)."""
    return check_episodes(log.path, log.episodes, track_half_length=log.rig_value("track_half_length_m"))


#: How a command that reads logs says where the fix goes.
READ_FIX_HINT = ", when importing (log import), or correct the recording"
FORCE_HINT = "; --force to go on anyway"


def enforce(problems: Iterable[DataProblem], *, force: bool = False, fix_hint: str = READ_FIX_HINT,
            force_hint: str = FORCE_HINT) -> list[str]:
    """Refuse the first obvious problem unless ``force``: an ``S2RError``, one line naming
    the log, the field, the value and the fix (``fix_hint``, ``force_hint`` appended).
    Returns the warning lines of the others (with ``force``, of the refused ones too)."""
    problems = list(problems)
    if not force:
        for p in problems:
            if p.refuse:
                raise S2RError(p.line(hint=fix_hint + force_hint))
    return [p.line(hint=fix_hint) for p in problems]


__all__ = ["CONTRADICTS", "DEG", "DataProblem", "EPISODE_REFUSE_S", "FAST_FRACTION", "FRAME_INTERVAL_REFUSE_S",
           "GRAVITY_COLLINEAR", "HANG_DEG_TOL", "HANG_WINDOW_S", "INCONCLUSIVE", "OK", "OMEGA_MAX", "SIGN_MAJORITY",
           "SignCheck", "T_SIGNIFICANT", "THETA_DEG", "TURN_JUMP_TOL", "U_REFUSE", "X_MM", "X_MM_TRACKS",
           "check_episodes", "check_log", "check_signs", "check_theta_sign", "check_values",
           "commands_at_frames", "enforce", "gravity_identifiable", "theta_units"]
