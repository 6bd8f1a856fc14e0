"""Shared reciprocals: ``a/d, b/d, ...`` computed as ``a*r, b*r, ...`` with ``r = 1/d`` once.

A division costs the processor several multiplications (on the project's machine ~13 cycles
of latency against 3), and the plant's sample step divides 201 times by six of its
parameters: each RK4 stage divides by the masses, inertia and inductance again.
:func:`share_reciprocals` rewrites an SX function so that each denominator divided by more
than once is inverted once, and every division by it becomes a multiplication; a constant
denominator becomes a multiplication by its reciprocal. The simulation's plant step runs so
(:func:`eha_design.sim.simulation.plant_sample_function`).

The numbers change by rounding only: ``a*(1/d)`` and ``a/d`` differ by at most about one
unit in the last place (two roundings against one), so the function is not bit-equal to
the original. Divisions by a power of two are exact either way and are left alone.

Measured (2026-12-18): the plant's step 201 -> 1 division, its C step 1.30 -> 1.05 us a
sample, states within 1e-14 of their range over 1000 open-loop samples. The exact-mode VDC's
step divides 537 times by 53 denominators; shared, its exported C step ran 1.57 -> 1.44 us,
not applied there: the controller's graph is what the shipped gains were tuned through.
"""

from __future__ import annotations

import math
from collections import Counter

import casadi as ca


def _power_of_two(x: float) -> bool:
    m, _ = math.frexp(x)
    return x != 0 and math.isfinite(x) and abs(m) == 0.5


def share_reciprocals(f: ca.Function) -> ca.Function:
    """``f`` (an SX function) with each repeated or constant denominator inverted once.

    Same inputs, outputs and names; see the module's docstring for what changes in the
    numbers. A function without such a division comes back with the same algorithm.
    """
    if not f.is_a("SXFunction"):
        raise TypeError(f"{f.name()}: only an SX function can be rewritten (got {f.class_name()})")
    n = f.n_instructions()
    ops = [f.instruction_id(k) for k in range(n)]
    ins = [f.instruction_input(k) for k in range(n)]
    outs = [f.instruction_output(k) for k in range(n)]
    # A value is named by the instruction that computed it (work slots are reused, so
    # the slot alone does not name it); a denominator's uses are counted by that name.
    writer: dict[int, int] = {}
    den_of: dict[int, int] = {}
    for k in range(n):
        if ops[k] == ca.OP_DIV:
            den_of[k] = writer[ins[k][1]]
        if ops[k] != ca.OP_OUTPUT:
            writer[outs[k][0]] = k
    uses = Counter(den_of.values())

    args = f.sx_in()
    res = [ca.SX.zeros(f.sparsity_out(i)) for i in range(f.n_out())]
    w: dict[int, ca.SX] = {}
    inverse: dict[int, ca.SX] = {}
    for k in range(n):
        op, i_in, i_out = ops[k], ins[k], outs[k]
        if op == ca.OP_INPUT:
            v = args[i_in[0]].nz[i_in[1]]
        elif op == ca.OP_OUTPUT:
            res[i_out[0]].nz[i_out[1]] = w[i_in[0]]
            continue
        elif op == ca.OP_CONST:
            v = ca.SX(f.instruction_constant(k))
        elif op in (ca.OP_PARAMETER, ca.OP_CALL):
            raise TypeError(f"{f.name()}: instruction {k} (op {op}) cannot be re-run")
        elif op == ca.OP_DIV:
            a, d, j = w[i_in[0]], w[i_in[1]], den_of[k]
            if d.is_constant():
                c = float(d)
                v = a / d if c == 0 or _power_of_two(c) else a * (1.0 / c)
            elif uses[j] < 2:
                v = a / d
            else:
                if j not in inverse:
                    # (CasADi folds a*(1/d) back into a/d when it builds the product;
                    # copysign(1/d, d) is 1/d, bit for bit, and is not folded)
                    inverse[j] = ca.SX.binary(ca.OP_COPYSIGN, 1 / d, d)
                v = a * inverse[j]
        elif len(i_in) == 1:
            v = ca.SX.unary(op, w[i_in[0]])
        else:
            v = ca.SX.binary(op, w[i_in[0]], w[i_in[1]])
        w[i_out[0]] = v
    return ca.Function(f.name(), args, res, f.name_in(), f.name_out())
