"""Optimal-reaching third-order sliding-mode controller (Dinuzzo & Ferrara 2009).

Worst-case minimum-time feedback for e_dddot = h + g*u, |h| <= C, Km <= g <= KM, |u| <= alpha:
Feldbaum's synthesis for the triple integrator with jerk bound alpha_r = alpha*Km - C.

    u1 = sgn(e_ddot),  u2 = sgn(e_dot + e_ddot*|e_ddot|/(2 alpha_r))
    s  = e + e_ddot^3/(3 alpha_r^2)
           + u2*[ (u2*e_dot + e_ddot^2/(2 alpha_r))^(3/2)/sqrt(alpha_r) + e_dot*e_ddot/alpha_r ]
    U = 0 on M0 (origin); -alpha*u1 on M1\\M0; -alpha*u2 on M2\\M1 (s = 0); -alpha*sgn(s) else
    M1 = { e - e_ddot^3/(6 alpha_r^2) = 0 and e_dot + e_ddot|e_ddot|/(2 alpha_r) = 0 }

Corrections of the seed (laws.md): alpha_r = alpha*Km - C (Lemma 1 prints alpha*KM - C);
eq (26)'s e_ddot^3*u1/(2 alpha_r) is e_ddot^3/(3 alpha_r^2) and M1's e_ddot^3/(6 alpha_r) is
e_ddot^3/(6 alpha_r^2); eq (52)'s bracket has e_ddot^2/(2 alpha_r); eq (53) has
e_ddot|e_ddot| (not e_dot|e_dot|). The radicand is clamped at 0 against round-off.

Anti-windup: no state (u is a function of the current e, e_dot, e_ddot and the gains);
nothing to hold while the valve does not follow (ehs_ros.control.Controller.hold).
"""

import math

import numba as nb

from ..config import ConfigError
from . import LawParameter, LawSpec, register
from ..numerics import cold_path, sqrt2
from ._common import sgn


@nb.njit(cache=True, _nrt=False, inline="always", error_model="numpy")
def optimal_reaching_surface(e, e_dot, e_ddot, alpha_r):
    """(s, u1, u2, m1_residual_e, m1_residual_edot) of the switching structure.

    The divisions by alpha_r on the sample's dependency chain are multiplications by its
    reciprocals (1/alpha_r and 1/(2 alpha_r) = 0.5/alpha_r, computed from the gains alone,
    off the chain); cube/3 and cube/6 stay divisions (off the chain, and exact where M1's
    test needs them exact).

    s is computed for both u2 = +1 and u2 = -1 while u2 itself is being found (u2*x is x or
    -x exactly, so each is the formula's value bit for bit) and u2 picks one: the square root
    no longer waits for sgn(e_dot + a2). u2 = 0 (e_dot + a2 exactly 0, or NaN) takes the
    formula as written, on a branch of its own (ehs_ros.numerics.cold_path)."""
    inv_ar = 1.0 / alpha_r
    inv_2ar = 0.5 / alpha_r
    u1 = sgn(e_ddot)
    a2 = e_ddot * abs(e_ddot) * inv_2ar
    u2 = sgn(e_dot + a2)
    half_square = e_ddot * e_ddot * inv_2ar
    cube = e_ddot * e_ddot * e_ddot * (inv_ar * inv_ar)
    base = e + cube / 3.0
    cross = e_dot * e_ddot * inv_ar
    # The radicand of the u2 the sign picks is > 0 (u2 = +1: e_dot + a2 > 0 and a2 is
    # +-half_square exactly, so e_dot + half_square >= e_dot + a2 > 0; u2 = -1 likewise), so
    # its clamp at 0 never binds and is left out: one max less on the chain, the same bits.
    # The other one may be negative; its root is NaN and the select below drops it.
    radicand_p = e_dot + half_square                    # u2 = +1
    radicand_m = -e_dot + half_square                   # u2 = -1
    root_p, root_m = sqrt2(radicand_p * inv_ar, radicand_m * inv_ar)
    s_p = base + (radicand_p * root_p + cross)
    s_m = base + -(radicand_m * root_m + cross)
    s = s_p if u2 > 0.0 else s_m
    if u2 == 0.0:
        cold_path()
        radicand = max(u2 * e_dot + half_square, 0.0)
        s = base + u2 * (radicand * math.sqrt(radicand * inv_ar) + cross)
    return s, u1, u2, e - cube / 6.0, e_dot + a2


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def optimal_reaching(e, e_dot, e_ddot, params, memory, tau):
    alpha = params[0]
    alpha_r = alpha * params[1] - params[3]
    s, u1, u2, r1, r2 = optimal_reaching_surface(e, e_dot, e_ddot, alpha_r)
    # U = 0 at the origin, -alpha*u1 on M1, -alpha*u2 on M2 (s = 0), else -alpha*sgn(s):
    # selects, not branches (the sign of s is a coin toss from sample to sample). -alpha*sgn(s)
    # is picked among its three values (-alpha*1 = -alpha, -alpha*-1 = alpha, -alpha*0 = -0
    # for s NaN, all exact), so s is one compare from u.
    neg_alpha = -alpha
    u = alpha if s < 0.0 else neg_alpha * 0.0
    u = neg_alpha * u2 if s == 0.0 else u
    u = neg_alpha if s > 0.0 else u
    u = neg_alpha * u1 if (r1 == 0.0) & (r2 == 0.0) else u
    origin = (e == 0.0) & (e_dot == 0.0) & (e_ddot == 0.0)
    return 0.0 if origin else u


def _check(g: dict[str, float]) -> None:
    alpha_r = g["alpha"] * g["Km"] - g["C"]
    if g["KM"] < g["Km"]:
        raise ConfigError(f"law 'optimal_reaching': KM={g['KM']!r} must be >= Km={g['Km']!r}")
    if alpha_r <= 0.0:
        raise ConfigError(
            f"law 'optimal_reaching': alpha_r = alpha*Km - C = {g['alpha']!r}*{g['Km']!r} - {g['C']!r} "
            f"= {alpha_r!r} m/s^3 must be > 0 (raise alpha or Km, or lower C)")


def alpha_r(gains: dict[str, float]) -> float:
    """Worst-case jerk authority alpha*Km - C [m/s^3]."""
    return gains["alpha"] * gains["Km"] - gains["C"]


register(LawSpec(
    name="optimal_reaching",
    kernel=optimal_reaching,
    summary="Dinuzzo-Ferrara 2009 optimal-reaching 3-SMC",
    parameters=(
        LawParameter("alpha", 100.0, "V", "control magnitude", 0.0, False),
        LawParameter("Km", 1000.0, "m/(s^3 V)", "lower bound of the input gain g", 0.0, False),
        LawParameter("KM", 3000.0, "m/(s^3 V)", "upper bound of the input gain g", 0.0, False),
        LawParameter("C", 30000.0, "m/s^3", "bound of the drift |h|", 0.0, True),
    ),
    cross_check=_check,
))
