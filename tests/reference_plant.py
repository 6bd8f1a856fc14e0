"""An independent, hand-written NumPy statement of the EHA plant, for reference solutions.

Deliberately typed from the physics (not generated from eha_design.plant.model), so that a
comparison against it checks the model, the bridge and the integrator together.
"""

import numpy as np


def applied_voltage(u, p):
    u = min(max(u, -p.u_max), p.u_max)
    if u >= p.b_p:
        return p.m_p * (u - p.b_p)
    if u <= p.b_n:
        return p.m_n * (u - p.b_n)
    return 0.0


def rhs(t, s, u, p, F_load=0.0):
    x, v, P, w, i = s
    Ff = (p.F_c + (p.F_s - p.F_c) * np.exp(-abs(v) / p.alpha) + p.K_vis * abs(v)) * np.tanh(v / p.beta)
    ua = applied_voltage(u, p)
    return np.array([
        v,
        (p.A_e * P - p.B_e * v - F_load - Ff) / p.m_e,
        4 * p.E_e / p.V_e * (p.V_p * w - p.C_el * P - p.A_e * v),
        (p.K_m * i - p.B_m * w - p.V_p * P) / p.J_m,
        (ua - p.R_e * i - p.K_e * w) / p.L_e,
    ])
