"""Levant's quasi-continuous third-order sliding-mode controller (Levant 2005).

    N1 = |e_dot| + b1*|e|^(2/3),       phi1 = e_dot + b1*|e|^(2/3)*sgn e
    phi2 = e_ddot + b2*N1^(-1/2)*phi1, N2 = |e_ddot| + b2*N1^(1/2)
    u = -alpha * phi2 / N2,            b1 = beta1*J^(1/3), b2 = beta2*J^(1/2)

The seed's eq (51) prints a product where the sum phi2 belongs, +1/2 where -1/2 belongs and
a wrong denominator (laws.md). At N1 = 0 the term N1^(-1/2)*phi1 is defined as its limit 0
(|phi1| <= N1); at N2 = 0 (the origin) u = 0. |u| <= alpha everywhere.

Anti-windup: no state (u is a function of the current e, e_dot, e_ddot); nothing to hold
while the valve does not follow (ehs_ros.control.Controller.hold).
"""

import math

import numba as nb

from . import LawParameter, LawSpec, register
from ._common import signed_power


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def quasi_continuous(e, e_dot, e_ddot, params, memory, tau):
    alpha = params[0]
    b1 = params[1] * params[3] ** (1.0 / 3.0)
    b2 = params[2] * math.sqrt(params[3])
    e_23 = abs(e) ** (2.0 / 3.0)
    n1 = abs(e_dot) + b1 * e_23
    phi1 = e_dot + b1 * signed_power(e, 2.0 / 3.0)
    root_n1 = math.sqrt(n1)
    if root_n1 > 0.0:
        phi2 = e_ddot + b2 * phi1 / root_n1
    else:
        phi2 = e_ddot
    n2 = abs(e_ddot) + b2 * root_n1
    if n2 == 0.0:
        return 0.0
    u = -alpha * phi2 / n2
    # Round-off can put |phi2| a hair above N2.
    return min(max(u, -alpha), alpha)


register(LawSpec(
    name="quasi_continuous",
    kernel=quasi_continuous,
    summary="Levant 2005 quasi-continuous 3-SMC",
    parameters=(
        LawParameter("alpha", 100.0, "V", "control magnitude", 0.0, False),
        LawParameter("beta1", 3.0, "1", "gain on |e|^(2/3) (Levant's standard value 1)", 0.0, False),
        LawParameter("beta2", 20.0, "1", "gain on N1^(1/2) (Levant's standard value 2)", 0.0, False),
        LawParameter("jerk_scale", 1.0, "m/s^3", "jerk scale J making the law dimensionally consistent", 0.0, False),
    ),
))
