"""Levant's nested third-order sliding-mode controller (Levant 2001; seed eq 50).

    u = -alpha * sgn( e_ddot + beta2*(J^3|e_dot|^3 + J^4 e^2)^(1/6)
                        * sgn( e_dot + beta1*J^(1/3)*|e|^(2/3)*sgn e ) )

J [m/s^3] is the jerk scale that the printed form fixes silently at 1 m/s^3 (laws.md).

Anti-windup: no state (u is a function of the current e, e_dot, e_ddot); nothing to hold
while the valve does not follow (ehs_ros.control.Controller.hold).
"""

import numba as nb

from . import LawParameter, LawSpec, register
from ._common import sgn, signed_power


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def levant(e, e_dot, e_ddot, params, memory, tau):
    alpha = params[0]
    beta1 = params[1]
    beta2 = params[2]
    jerk = params[3]
    inner = e_dot + beta1 * jerk ** (1.0 / 3.0) * signed_power(e, 2.0 / 3.0)
    scale = (jerk ** 3 * abs(e_dot) ** 3 + jerk ** 4 * e * e) ** (1.0 / 6.0)
    return -alpha * sgn(e_ddot + beta2 * scale * sgn(inner))


register(LawSpec(
    name="levant",
    kernel=levant,
    summary="Levant 2001 nested 3-SMC",
    parameters=(
        LawParameter("alpha", 100.0, "V", "control magnitude", 0.0, False),
        LawParameter("beta1", 3.0, "1", "inner gain (Levant's standard value 1)", 0.0, False),
        LawParameter("beta2", 20.0, "1", "outer gain (Levant's standard value 2)", 0.0, False),
        LawParameter("jerk_scale", 1.0, "m/s^3", "jerk scale J making the law dimensionally consistent", 0.0, False),
    ),
))
