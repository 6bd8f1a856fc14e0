"""The parameter-only part of a per-sample function, computed once instead of every sample.

A sampled controller's step recomputes, at every sample, values that depend only on its
gains and the plant's nominal parameters: the discrete filters' coefficients
``exp(-omega Ts)``, ``1/A_e``, ``V_p/(k3 k5)`` and the like (VDC, filter derivatives: 21 of
its 25 ``exp`` and 235 of its 2 015 operations). An embedded engineer computes those once,
when the gains are loaded. :func:`split_parametric` does it for any SX function:
``f(x..., par...) = core(x..., par..., prep(par...))``, the same operations on the same
operands in the same order (CasADi's ``extract_parametric``), so the same bits.

The C export runs its step so (:mod:`eha_design.export.consistent`; its C step 22 % faster
on the project's machine, and on a microcontroller without a double-precision FPU each
``exp`` costs far more). The simulation's loop does not: split there, its compiled loop ran
no faster (2.77 against 2.78 us a sample, alternating in one process), because the
plant's RK4 chain is latency-bound and the processor runs the independent parameter terms
beside it for free.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca


@dataclass(frozen=True)
class Split:
    """``f`` as ``core(*args, prep(*args[-n_par:]))``.

    Attributes
    ----------
    core : casadi.Function
        ``f``'s inputs and one more, ``prepared``: ``f``'s outputs.
    prep : casadi.Function
        ``f``'s last ``n_par`` inputs -> ``prepared`` (a column; empty when nothing is parameter-only).
    n_par : int
        How many trailing inputs of ``f`` are parameters.
    """

    core: ca.Function
    prep: ca.Function
    n_par: int

    @property
    def n_prepared(self) -> int:
        return self.prep.size1_out(0)


def split_parametric(f: ca.Function, n_par: int, core_name: str | None = None,
                     prep_name: str | None = None) -> Split:
    """Split ``f`` (an SX function) at its last ``n_par`` inputs, the parameters; the parts
    are named ``core_name`` and ``prep_name`` (default ``<f>_core``, ``<f>_prep``).

    Raises ``TypeError`` for a function that is not SX (an MX graph has no scalar operations
    to move).
    """
    if not f.is_a("SXFunction"):
        raise TypeError(f"{f.name()}: only an SX function can be split (got {f.class_name()})")
    args = f.sx_in()
    par = list(args[len(args) - n_par:])
    core_out, prepared, exprs = ca.extract_parametric(f.call(args), par)
    h = ca.vertcat(*prepared) if prepared else ca.SX(0, 1)
    e = ca.vertcat(*exprs) if exprs else ca.SX(0, 1)
    core = ca.Function(core_name or f"{f.name()}_core", [*args, h], core_out, [*f.name_in(), "prepared"],
                       f.name_out())
    prep = ca.Function(prep_name or f"{f.name()}_prep", par, [e], f.name_in()[len(args) - n_par:], ["prepared"])
    return Split(core, prep, n_par)
