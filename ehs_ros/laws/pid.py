"""Conventional baseline: PID on the position error with output clamp and anti-windup.

    u = clamp(-(kp*e + ki*integral(e) + kd*e_dot), -alpha, alpha)

The integral (memory[0], [m s]) is advanced by e*tau after each evaluation only while the
output is not saturated, or when integrating would pull it out of saturation (conditional
integration). It shows what the 3-SMC laws buy over a linear loop on the same plant.

Anti-windup against a valve that does not follow (disarmed, e-stop, a bench fault, the
stale-command neutral): the controller holds memory[0], the integral, unchanged
(ehs_ros.control.Controller.hold); e integrated then would drive it to the output clamp
while nothing moves, and the valve would get that when it follows again.
"""

import numba as nb

from . import LawParameter, LawSpec, register


@nb.njit(cache=True, _nrt=False, error_model="numpy")
def pid(e, e_dot, e_ddot, params, memory, tau):
    alpha = params[0]
    raw = -(params[1] * e + params[2] * memory[0] + params[3] * e_dot)
    u = min(max(raw, -alpha), alpha)
    if u == raw or (raw > alpha and e > 0.0) or (raw < -alpha and e < 0.0):
        memory[0] += e * tau
    return u


register(LawSpec(
    name="pid",
    kernel=pid,
    summary="PID baseline with output clamp and conditional-integration anti-windup",
    parameters=(
        LawParameter("alpha", 100.0, "V", "output clamp", 0.0, False),
        LawParameter("kp", 1000.0, "V/m", "proportional gain", 0.0, True),
        LawParameter("ki", 0.0, "V/(m s)", "integral gain", 0.0, True),
        LawParameter("kd", 0.0, "V s/m", "derivative gain", 0.0, True),
    ),
))
