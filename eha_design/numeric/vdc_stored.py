"""The VDC step's functions and names, from the on-disk cache or built (and stored).

Building the step (:func:`eha_design.numeric.vdc_step.build_vdc_step`: the SymPy derivation,
then the CasADi construction) costs seconds, the same seconds for the same inputs. Its
functions are stored serialised (:func:`eha_design.numeric.cache.stored`), keyed by the
design file's text, the options, the package sources that generate them (``numeric/``,
``vdc/``, ``plant/``, the built-in designs) and the CasADi and SymPy versions: a change to
any of them is another entry. A hit imports neither SymPy nor the derivation.
"""

from __future__ import annotations

from functools import lru_cache
from importlib import resources
from pathlib import Path

#: How the rates of the required values are formed (:mod:`eha_design.numeric.vdc_step`).
DERIVATIVE_MODES = ("filter", "exact")


def _design_text(design: str | None) -> str | None:
    """The design file's text, or ``None`` when it cannot be read (then the build says why)."""
    if design is None or design in ("eha5", "eha3"):
        name = design or "eha5"
        return resources.files("eha_design").joinpath("data", f"design_{name}.toml").read_text("utf-8")
    try:
        return Path(design).read_text("utf-8")
    except (OSError, UnicodeDecodeError):
        return None


@lru_cache(maxsize=None)
def vdc_functions(design: str | None, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str,
                  composite: bool = True, fit_velocity: str = "reading", load_filter: bool = True,
                  flat_rates: float = 0.0, rate_shares: bool = True) -> dict:
    """``{"step", "chain", "theta", "init"}`` (CasADi functions, as
    :func:`~eha_design.numeric.vdc_step.build_vdc_step` builds them), ``"balance"`` (the
    measured side of each subsystem's balance, ``b(y, u, q)``), ``"rate"`` (the coefficient of
    its sampled rate, ``c(y, q, theta)``) and ``"names"``: the
    layouts of the gain, state and log vectors (``"layouts"``, as
    :meth:`~eha_design.numeric.layout.Layout.to_json`; read them with :func:`vdc_layouts`),
    the design's parameters (``name, k, c, a, b``) and subsystems."""
    args = (design, mode, float(Ts), bool(dead_zone_comp), friction_velocity, bool(composite), fit_velocity,
            bool(load_filter), float(flat_rates), bool(rate_shares))
    text = _design_text(design)
    if text is None:
        return _build(*args)
    from .cache import generator_digest, stored

    return stored("vdc", [text, repr(args[1:]), generator_digest()], lambda: _build(*args))


def _build(design, mode, Ts, dead_zone_comp, friction_velocity, composite, fit_velocity, load_filter,
           flat_rates=0.0, rate_shares=True) -> dict:
    from .vdc_step import build_vdc_step

    der, b, step, chain, theta_fun, init = build_vdc_step(design, mode, Ts, dead_zone_comp, friction_velocity,
                                                          composite, fit_velocity, load_filter, flat_rates,
                                                          rate_shares)
    d = der.design
    from ..plant import model
    from .bridge import casadi_function

    # The measured side of each subsystem's balance (input - known; eha_design.vdc.design's
    # SubsystemLaw.prediction), for the noise floor of its composite update (balance_noise).
    balance = casadi_function("vdc_balance_input", [("y", model.STATE + (model.F_e,)), ("u", [model.u_e]),
                                                    ("q", model.PARAMS)],
                              [("b", [s.input - law.prediction.known for s, law in zip(d.subsystems, der.laws)])])
    # ... and the coefficient of its sampled rate (m_e of the load's dv_e, J_m of dw_e, ...) at
    # the estimates: that rate is a difference of readings over one sample, the noisiest term.
    import sympy as sp

    rate = casadi_function("vdc_balance_rate", [("y", model.STATE + (model.F_e,)), ("q", model.PARAMS),
                                                 ("theta", [p.hat for p in d.parameters])],
                           [("c", [sum((sp.diff(Y, s.d_flow) * p.hat for Y, p in zip(law.prediction.Y, s.parameters)),
                                       sp.Integer(0)) for s, law in zip(d.subsystems, der.laws)])])
    names = {"layouts": {k: lay.to_json() for k, lay in b.layouts.items()},
             "parameters": [[p.name, float(p.k), float(p.c), float(p.a), float(p.b), p.a_sym.name, p.b_sym.name]
                            for p in d.parameters],
             "subsystems": [s.name for s in d.subsystems],
             "subsystem_flows": [str(s.flow) for s in d.subsystems],
             "subsystem_parameters": [[s.name, [p.name for p in s.parameters]] for s in d.subsystems]}
    return {"step": step, "chain": chain, "theta": theta_fun, "init": init, "balance": balance, "rate": rate,
            "names": names}


def vdc_layouts(fns: dict) -> dict:
    """The layouts (:class:`~eha_design.numeric.layout.Layout`) of the state ``"c"``, the
    ``"log"`` and the gains ``"g"`` of a :func:`vdc_functions` entry (no SymPy)."""
    from .layout import Layout

    return {k: Layout.from_json(v) for k, v in fns["names"]["layouts"].items()}
