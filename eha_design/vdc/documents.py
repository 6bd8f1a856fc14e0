r"""Derivation documents: the model, the decomposition, the laws and the proof as Markdown.

``eha-design derive --out derivations/`` writes what the engine derives, rendered with
:func:`sympy.latex` (``$...$`` inline, ``$$...$$`` display): no equation in these files
is typed by hand, every one is an expression of :mod:`eha_design.plant.model`,
:func:`eha_design.vdc.design.derive`, :func:`eha_design.vdc.verification.verify` or
:func:`eha_design.vdc.errata.compute_errata`. A change of the model or of a design file
reaches the documents by regenerating them (``tests/test_derive.py`` fails while the
committed ones are out of date).

Files (:data:`DOCUMENT_NAMES`):

``index.md``          what is where, the design and the verdict of the proof
``model.md``          the plant (seed (1)-(4), corrected), its energy balance, its
                      corrections against the seed, the parameters
``decomposition.md``  subsystems, flows, efforts, couplings, errors, virtual power flows
``laws.md``           regressors, control laws (required values), adaptation (Definition 1)
``proof.md``          accompanying functions and their rates split into virtual power
                      flow / stabilizing / local / adaptation terms, the solved weights,
                      the final inequality, lemma, assumptions and conclusions (30)-(34)
``errata.md``         the seed as printed against the derivation

Like pydy's code printers, :func:`render_derivations` returns text and only
:meth:`DerivationDocuments.write` touches the disk (each file atomically). The text is
deterministic: the same engine and design give the same bytes on every run.
"""

from __future__ import annotations

import keyword
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import sympy as sp

from ..plant import model
from . import pfunction
from .design import REFERENCE, Design, load_design
from .errata import Erratum, compute_errata, load_printed
from ..io import atomic_write_text
from ..plant.params import PARAMETER_INFO, PARAMETER_NAMES
from .verification import LEMMA, VerificationResult, verify

#: The generated files, in reading order.
DOCUMENT_NAMES = ("index.md", "model.md", "decomposition.md", "laws.md", "proof.md", "errata.md")

_GREEK = frozenset(
    "alpha beta gamma delta epsilon zeta eta theta iota kappa lambda mu nu xi pi rho sigma "
    "tau upsilon phi chi psi omega".split())

_CAPITAL_GREEK = frozenset("Gamma Delta Theta Lambda Xi Pi Sigma Upsilon Phi Psi Omega".split())

#: Seed equations (1)-(4) are the model; their errata belong to ``model.md``.
_MODEL_EQUATION = re.compile(r"^\(([1-4])\)")


# --- notation ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Notation:
    r"""How the engine's symbol names are printed in LaTeX (presentation only).

    The engine names symbols as plain identifiers (``dP_ed``, ``K_e_hat``, ``T_m_e``,
    ``kappa_m_e``); this maps them to the paper's typography (``\dot{P}_{ed}``,
    ``\hat{K}_{e}``, ``\tilde{\theta}_{m_{e}}``, ``\kappa_{m_{e}}``).

    Attributes
    ----------
    parameters : frozenset of str
        Names of the design's uncertain parameters (they index ``k_``, ``c_``, ``a_``,
        ``b_``, ``kappa_`` and the estimation errors ``T_``).
    signals : frozenset of str
        Names whose ``d``/``dd``/``d<n>`` prefix means a time derivative.
    """

    parameters: frozenset[str]
    signals: frozenset[str]

    @classmethod
    def for_design(cls, design: Design | None = None) -> "Notation":
        """The notation of ``design`` (the plant's signals alone when ``None``)."""
        signals = set(model.STATE_NAMES) | {REFERENCE[0].name, "theta", "theta_hat"}
        params: set[str] = set()
        if design is not None:
            for s in design.subsystems:
                signals |= {s.required.name, s.flow.name}
            signals |= {design.command.name, design.control_input.name}
            params = {p.name for p in design.parameters}
        return cls(frozenset(params), frozenset(signals))

    def name(self, name: str) -> str:
        """LaTeX of one symbol name."""
        m = re.fullmatch(r"d(\d)(.+)", name)
        if m and m.group(2) in self.signals:
            return f"{{{self.name(m.group(2))}}}^{{({m.group(1)})}}"
        accent = ""
        if name.startswith("dd") and name[2:] in self.signals:
            accent, name = r"\ddot", name[2:]
        elif name.startswith("d") and name[1:] in self.signals:
            accent, name = r"\dot", name[1:]
        for prefix, head in (("T_", r"\tilde{\theta}"), ("kappa_", r"\kappa"), ("k_", "k"),
                             ("c_", "c"), ("a_", "a"), ("b_", "b")):
            rest = name[len(prefix):]
            if name.startswith(prefix) and rest in self.parameters:
                return f"{head}_{{{self.name(rest)}}}"
        if name.endswith("_true") and name[:-5] in self.parameters:
            return self.name(name[:-5])
        hat = name.endswith("_hat")
        if hat:
            name = name[:-4]
        head, underscore, tail = name.partition("_")
        m = re.fullmatch(r"([A-Za-z]+?)(\d+)", head)
        if m and not tail:
            head, tail = m.group(1), m.group(2)
        if head == "w" and underscore:  # the paper's omega (w_e, w_ed); w1, w2... are weights
            head_tex = r"\omega"
        elif head in _GREEK or head in _CAPITAL_GREEK:
            head_tex = "\\" + head
        elif len(head) > 1:
            head_tex = rf"\mathrm{{{head}}}"
        else:
            head_tex = head
        if hat:
            head_tex = rf"\hat{{{head_tex}}}"
        if accent:
            head_tex = rf"{accent}{{{head_tex}}}"
        if not tail:
            return head_tex
        return f"{head_tex}_{{{tail.replace('_', ' ')}}}"

    def latex(self, expr: sp.Basic | float | int | Sequence) -> str:
        """``sympy.latex`` of ``expr`` (or of each entry of a sequence) in this notation."""
        if isinstance(expr, (list, tuple)):
            return r"\left[" + ",\\ ".join(self.latex(e) for e in expr) + r"\right]"
        expr = sp.sympify(expr)
        names = {s: self.name(s.name) for s in expr.free_symbols if isinstance(s, sp.Symbol)}
        return sp.latex(expr, symbol_names=names)

    def eq(self, lhs: sp.Basic | str, rhs: sp.Basic) -> str:
        """``lhs = rhs`` (``lhs`` an expression or ready LaTeX)."""
        left = lhs if isinstance(lhs, str) else self.latex(lhs)
        return f"{left} = {self.latex(rhs)}"


def _cell(tex: str) -> str:
    """Inline math fit for a Markdown table cell (a bare ``|`` would end the cell)."""
    return "$" + tex.replace("|", r"\vert ") + "$"


def _code(text: str) -> str:
    """A code span fit for a table cell."""
    text = text.replace("|", r"\|").replace("`", "'")
    return f"`{text}`"


def _display(tex: str) -> list[str]:
    return ["$$", tex, "$$", ""]


def _table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return out + [""]


def _number(v: float) -> str:
    return f"{v:.6g}"


# --- printed expressions (errata) --------------------------------------------------------
_SAFE_TEXT = re.compile(r"^[A-Za-z0-9_ +\-*/().,\[\]=]+$")
_SAFE_FUNCTIONS = {"exp": sp.exp, "tanh": sp.tanh, "Abs": sp.Abs, "sqrt": sp.sqrt, "pi": sp.pi,
                   "log": sp.log}


def _parse_text(text: str) -> tuple | None:
    """An erratum's printed/derived form as SymPy, or ``None`` when it is prose.

    Returns ``("expr", e)``, ``("list", [e, ...])`` or ``("eq", lhs, rhs)``.
    """
    text = text.strip()
    if not _SAFE_TEXT.match(text):
        return None
    idents = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", text))
    if any(keyword.iskeyword(n) or n.startswith("_") for n in idents):
        return None
    ns: dict[str, sp.Basic] = {n: sp.Symbol(n, real=True) for n in idents if n not in _SAFE_FUNCTIONS}
    ns.update({n: f for n, f in _SAFE_FUNCTIONS.items() if n in idents})
    from sympy.parsing.sympy_parser import parse_expr

    def one(t: str) -> sp.Expr:
        e = parse_expr(t, local_dict=ns, global_dict={"Integer": sp.Integer, "Float": sp.Float,
                                                      "Rational": sp.Rational, "Symbol": sp.Symbol})
        if not isinstance(e, sp.Expr):
            raise TypeError(t)
        return e

    try:
        if text.startswith("[") and text.endswith("]"):
            return ("list", [one(t) for t in text[1:-1].split(",")])
        if text.count("=") == 1:
            lhs, rhs = text.split("=")
            return ("eq", one(lhs), one(rhs))
        return ("expr", one(text))
    except Exception:  # prose that happens to pass the character filter
        return None


def _erratum_cell(text: str, nt: Notation) -> str:
    parsed = _parse_text(text)
    if parsed is None:
        return _code(text)
    if parsed[0] == "eq":
        return _cell(f"{nt.latex(parsed[1])} = {nt.latex(parsed[2])}")
    return _cell(nt.latex(parsed[1]))


def _errata_table(errata: Sequence[Erratum], nt: Notation) -> list[str]:
    rows = [(e.equation, _erratum_cell(e.printed, nt), _erratum_cell(e.derived, nt),
             e.explanation.replace("|", r"\|")) for e in errata]
    return _table(("equation", "printed", "derived", "explanation"), rows)


# --- documents ---------------------------------------------------------------------------
@dataclass(frozen=True)
class DerivationDocuments:
    """The generated Markdown files of one design.

    Attributes
    ----------
    design : str
        The design's name (``eha5``, ``eha3``, or a file's ``name``).
    source : str
        Where the design came from (built-in name or file path).
    holds : bool
        Whether the stability proof holds (the documents are written either way).
    files : tuple of (str, str)
        ``(file name, text)`` in :data:`DOCUMENT_NAMES` order.
    """

    design: str
    source: str
    holds: bool
    files: tuple[tuple[str, str], ...]

    def __post_init__(self) -> None:
        names = [n for n, _ in self.files]
        if len(set(names)) != len(names):
            raise ValueError(f"duplicate document names in {names}")

    @property
    def names(self) -> tuple[str, ...]:
        """The file names."""
        return tuple(n for n, _ in self.files)

    def text(self, name: str) -> str:
        """The text of the file ``name``; ``KeyError`` names the files there are."""
        for n, t in self.files:
            if n == name:
                return t
        raise KeyError(f"no document {name!r} (documents: {', '.join(self.names)})")

    def write(self, out_dir: str | Path) -> tuple[Path, ...]:
        """Write every file into ``out_dir`` (created if needed), each atomically."""
        out = Path(out_dir)
        return tuple(atomic_write_text(out / n, t) for n, t in self.files)


def render_derivations(design: Design | str | Path | None = None,
                       result: VerificationResult | None = None,
                       errata: Sequence[Erratum] | None = None) -> DerivationDocuments:
    """Render the derivation documents of ``design`` (default: the seed's ``eha5``).

    Parameters
    ----------
    design : Design, str or Path, optional
        A parsed design, or what :func:`eha_design.vdc.design.load_design` accepts.
    result : VerificationResult, optional
        The verified proof of ``design`` (computed when not given).
    errata : sequence of Erratum, optional
        The comparison with the seed (computed when not given).

    Returns
    -------
    DerivationDocuments
        The texts; nothing is written.
    """
    if not isinstance(design, Design):
        design = load_design(design)
    if result is None:
        result = verify(design)
    elif result.design is not design:
        raise ValueError("result is the verification of another design")
    if errata is None:
        errata = compute_errata(result)
    nt = Notation.for_design(design)
    texts = {
        "index.md": _index(result, errata),
        "model.md": _model(errata, nt),
        "decomposition.md": _decomposition(result, nt),
        "laws.md": _laws(result, nt),
        "proof.md": _proof(result, nt),
        "errata.md": _errata(result, errata, nt),
    }
    return DerivationDocuments(design.name, design.source, result.holds,
                               tuple((n, texts[n]) for n in DOCUMENT_NAMES))


def _header(title: str, result: VerificationResult) -> list[str]:
    d = result.design
    return [f"# {title}", "",
            f"<!-- Generated by `eha-design derive` from design `{d.name}` ({d.source}); "
            "do not edit, regenerate. -->", ""]


def _seed_labels(kind: str) -> dict[int, str]:
    """Subsystem index -> the seed's equation for ``kind`` (``regressor``, ``rate``)."""
    out: dict[int, str] = {}
    for entry in load_printed().get(kind, []):
        out.setdefault(int(entry["subsystem"]), entry["equation"])
    return out


def _index(result: VerificationResult, errata: Sequence[Erratum]) -> str:
    d = result.design
    L = _header(f"Derivation of the VDC design `{d.name}`", result)
    L += [d.description, "",
          f"Design source: `{d.source}`. Subsystems, from the load to the control input "
          f"`{d.control_input}`: " + ", ".join(f"{s.index}. {s.name}" for s in d.subsystems) + ".", "",
          "**Verdict:** " + ("the stability proof holds (every identity simplified to exactly 0)."
                             if result.holds else "the stability proof FAILS: see `proof.md`."), "",
          "Everything here is generated from the engine (`eha_design.plant.model`, `eha_design.vdc.design`, "
          "`eha_design.vdc.verification`, `eha_design.vdc.errata`) and rendered with `sympy.latex`; "
          "no equation is typed by hand. Regenerate with", "",
          "    eha-design derive --out derivations/", "",
          "(`--design FILE --out DIR` for another design).", "",
          "| file | contents |", "|---|---|",
          "| [model.md](model.md) | the plant, seed (1)-(4) corrected; energy balance; corrections; parameters |",
          "| [decomposition.md](decomposition.md) | subsystems, flows, efforts, couplings, errors, "
          "virtual power flows |",
          "| [laws.md](laws.md) | regressors, control laws and required values, adaptation (Definition 1) |",
          "| [proof.md](proof.md) | accompanying functions, their rates, solved weights, the final "
          "inequality, lemma, assumptions, conclusions (30)-(34) |",
          f"| [errata.md](errata.md) | the seed as printed against the derivation ({len(errata)} entries) |",
          "",
          "Hand-written notes on the model's corrections: `derivations/model_notes.md`.", ""]
    return "\n".join(L)


def _model(errata: Sequence[Erratum], nt: Notation) -> str:
    L = ["# The plant model", "",
         "<!-- Generated by `eha-design derive` from `eha_design.plant.model`; do not edit, regenerate. -->", "",
         "The fifth-order EHA of the seed's eq. (1)-(4), as `eha_design.plant.model` states it (corrected, "
         "see below). States " + ", ".join(f"${nt.name(n)}$" for n in model.STATE_NAMES)
         + f"; input ${nt.latex(model.u_e)}$, the commanded voltage; disturbance "
         f"${nt.latex(model.F_e)}$, the load force.", ""]
    u_a = sp.Symbol("u_a", real=True)
    L += ["## Balances (seed (1), corrected)", "",
          f"Each line is `inertia * d(flow)/dt = effort balance`, with ${nt.latex(u_a)}$ the voltage "
          "that reaches the armature:", ""]
    L += _display(nt.eq(sp.Symbol("dx_e", real=True), model.v_e))
    for b in model.balances(u_a):
        L.append(f"*{b.name}*")
        L.append("")
        L += _display(f"{nt.latex(b.inertia)} {nt.name('d' + b.flow.name)} = {nt.latex(b.rhs)}")
    L += [f"Pump load torque: ${nt.eq(sp.Symbol('T_e', real=True), model.T_e)}$.", "",
          "## Friction (seed (4))", ""]
    L += _display(nt.eq(sp.Function("F_f")(model.v_e), model.friction(model.v_e)))
    u = model.u_e
    L += ["## Dead zone (seed (2), corrected) and saturation", "",
          "The dead zone acts on the voltage after the saturation at the DC bus:", ""]
    L += _display(f"{nt.latex(u_a)} = \\operatorname{{DZ}}(\\operatorname{{sat}}({nt.latex(u)}))")
    L += _display(f"\\operatorname{{DZ}}({nt.latex(u)}) = {nt.latex(model.dead_zone(u))}")
    L += _display(f"\\operatorname{{sat}}({nt.latex(u)}) = {nt.latex(model.saturation(u))}")
    F_f = sp.Symbol("F_f", real=True)
    L += ["## State equation", "",
          f"With the friction written ${nt.latex(F_f)}$:", ""]
    L += _display(f"\\frac{{d}}{{dt}}{nt.latex(sp.Matrix(model.STATE))} = "
                  f"{nt.latex(model.state_derivative(u_a, F_f))}")
    E = model.stored_energy()
    rates = model.state_derivative(u_a, F_f)
    # The rate of the stored energy along the model (what tests/test_model.py proves).
    dE = sp.expand(sum(sp.diff(E, s) * r for s, r in zip(model.STATE, rates)))
    L += ["## Stored energy and power balance", ""]
    L += _display(nt.eq(sp.Symbol("E", real=True), E))
    L += ["Its rate along the model:", ""]
    L += _display(f"\\dot{{E}} = {nt.latex(sp.collect(dE, [model.w_e * model.i_e]))}")
    dE_same = sp.expand(dE.subs(model.K_m, model.K_e))
    L += [f"With ${nt.latex(model.K_m)} = {nt.latex(model.K_e)}$ (SI units: the motor is a lossless "
          "transformer, as the pump is with flow $V_p \\omega_e$ for torque $V_p P_e$):", ""]
    L += _display(f"\\dot{{E}} = {nt.latex(dE_same)}")
    L += ["supply minus dissipation; the friction dissipates, "
          f"${nt.latex(F_f * model.v_e)} \\ge 0$, since its bracket is positive for "
          "$F_c, F_s, K_{vis} \\ge 0$.", "",
          "## Corrections against the seed", "",
          "From the comparison of the seed's printed equations with the model "
          "(`eha_design.vdc.errata.compute_errata`):", ""]
    model_rows = [e for e in errata if _MODEL_EQUATION.match(e.equation)]
    L += _errata_table(model_rows, nt) if model_rows else ["(none)", ""]
    L += ["## Parameters", "",
          "The paper's symbols, SI units (`eha_design.plant.params.PARAMETER_INFO`):", ""]
    L += _table(("symbol", "unit", "meaning"),
                [(_cell(nt.latex(model.P[n])), PARAMETER_INFO[n][1], PARAMETER_INFO[n][2])
                 for n in PARAMETER_NAMES])
    return "\n".join(L)


def _decomposition(result: VerificationResult, nt: Notation) -> str:
    d = result.design
    der = result.derivation
    subs = d.subsystems
    L = _header(f"Virtual decomposition of `{d.name}`", result)
    L += [d.description, "",
          f"{len(subs)} subsystems from the load to the control input ${nt.latex(d.control_input)}$. "
          "Each is a balance `inertia * d(flow)/dt = dynamics`; the effort it receives from the next "
          "subsystem is `input = coupling * (next flow)`.", ""]
    rows = []
    for s in subs:
        rows.append((str(s.index), s.name, s.description.replace("|", r"\|"), _cell(nt.latex(s.flow)),
                     _cell(nt.latex(s.required)), _cell(nt.latex(s.inertia)),
                     _cell(nt.latex(s.input)), _cell(nt.latex(s.coupling)),
                     _cell(nt.latex(s.next_flow)), _cell(nt.latex(s.local_gain)),
                     _cell(nt.latex(s.stabilizing_gain)) if s.stabilizing_gain != 0 else "-"))
    L += _table(("#", "subsystem", "what", "flow", "required flow", "inertia", "effort received",
                 "coupling", "next flow", "local gain", "stabilizing gain"), rows)
    rv = d.required_velocity
    L += ["## Required velocity (seed (6))", "",
          "It replaces the desired velocity in the first subsystem; its rate uses only exactly "
          "known derivatives (the reference's and $\\dot{x}_e = v_e$):", ""]
    L += _display(nt.eq(rv, der.definitions[rv]))
    L += _display(nt.eq(subs[0].d_required, der.definitions[subs[0].d_required]))
    L += ["## Errors", ""]
    e = result.errors
    err_rows = [(_cell(nt.latex(e[k])), _cell(f"{nt.latex(s.required)} - {nt.latex(s.flow)}"), s.name)
                for k, s in enumerate(subs)]
    err_rows.append((_cell(nt.latex(e[len(subs)])),
                     _cell(f"{nt.latex(d.command)} - {nt.latex(d.control_input)}"),
                     "control input (command minus applied)"))
    L += _table(("error", "definition", "of"), err_rows)
    L += ["## Balances", ""]
    checks = {c.name: c for c in result.checks}
    for s in subs:
        c = checks.get(f"balance of {s.name}")
        L.append(f"### {s.index}. {s.name}")
        L.append("")
        L += _display(f"{nt.latex(s.inertia)} {nt.name('d' + s.flow.name)} = {nt.latex(s.dynamics)}")
        status = ("is the plant model's balance (checked)" if c is not None and c.holds
                  else "does NOT match the plant model: " + (c.detail if c else "not checked"))
        L += [f"The balance {status}. Effort received from "
              + (f"subsystem {s.index + 1}" if s.index < len(subs) else "the control input")
              + f": ${nt.latex(s.input)} = {nt.latex(s.coupling)} \\cdot {nt.latex(s.next_flow)}$.", ""]
    L += ["## Virtual power flows", "",
          "The cross terms between neighbours in the rates of the accompanying functions "
          "(see `proof.md`); each must be cancelled by the next subsystem's stabilizing term:", ""]
    fl_rows = []
    for f in result.power_flows:
        fl_rows.append((f.source, f.target, _cell(nt.latex(f.term)),
                        _cell(nt.latex(f.cancelled_by)) if f.cancelled_by is not None else "**not cancelled**"))
    if result.rates:
        last = result.rates[-1]
        fl_rows.append((subs[-1].name, "control input", _cell(nt.latex(last.outgoing)),
                        "vanishes when the applied input equals the command"))
    L += _table(("from", "to", "flow", "cancelled by"), fl_rows)
    return "\n".join(L)


def _laws(result: VerificationResult, nt: Notation) -> str:
    d = result.design
    L = _header(f"Regressors, control laws and adaptation of `{d.name}`", result)
    labels = _seed_labels("regressor")
    P, s_, k, a, b, c = sp.symbols("theta_hat s k a b c", real=True)
    L += ["## The P-function (seed Definition 1)", "",
          "Every uncertain parameter's estimate is updated by", ""]
    kappa = pfunction.kappa(P, a, b)
    rate = pfunction.rate(P, s_, k, a, b, c).subs(kappa, sp.Symbol("kappa", real=True))
    L += _display(nt.eq(sp.Symbol("dtheta_hat", real=True), rate))
    L += _display(f"\\kappa = {nt.latex(kappa)}")
    L += ["with the update function $s = e_i Y_i^T$ of its subsystem, update gain $k > 0$, "
          "correction gain $c > 0$ and projection bounds $a < b$.", ""]
    checks = {ch.name: ch for ch in result.checks}
    for law in result.derivation.laws:
        s = law.subsystem
        reg = law.regressor
        i = s.index
        seed = f" (compare seed {labels[i]})" if i in labels else ""
        L += [f"## {i}. {s.name}{seed}", "",
              "Model terms the law compensates (`inertia * d(required)/dt - (dynamics - input)`):", ""]
        L += _display(f"M_{{{i}}} = {nt.latex(law.model_terms)}")
        ok = checks.get(f"regressor of {s.name}")
        known = f"M^{{\\mathrm{{known}}}}_{{{i}}}"
        L += [f"Linear in the uncertain parameters, $M_{{{i}}} = Y_{{{i}}} \\theta_{{{i}}} + {known}$ "
              f"(identity {'checked' if ok is not None and ok.holds else 'FAILS'}):", ""]
        L += _display(f"Y_{{{i}}} = {nt.latex(sp.Matrix([list(reg.Y)]))}")
        L += _display(f"\\theta_{{{i}}} = {nt.latex(sp.Matrix(list(reg.theta)))}")
        L += _display(f"{known} = {nt.latex(reg.known)}")
        L += ["Control law (the required input effort) and the required value handed on:", ""]
        L += _display(f"{nt.latex(s.coupling * s.next_required)} = {nt.latex(law.effort_law)}")
        L += _display(nt.eq(s.next_required, law.next_required))
        L += ["Adaptation, one P-function per parameter:", ""]
        rows = []
        for p, _y, upd in zip(s.parameters, reg.Y, law.update):
            rows.append((f"`{p.name}`", _cell(nt.latex(p.theta)), _cell(nt.latex(upd)),
                         f"[{_number(p.a)}, {_number(p.b)}]"))
        L += _table(("parameter", "true value", "update function s", "bounds [a, b]"), rows)
        pr = law.prediction
        L += ["Composite update (optional, gain `gamma_" + s.name + "`): the balance along the measured flow, "
              f"$Y^p_{{{i}}} \\theta_{{{i}}} + {nt.latex(pr.known)} = {nt.latex(s.input)}$, with", ""]
        L += _display(f"Y^p_{{{i}}} = {nt.latex(sp.Matrix([list(pr.Y)]))}")
        L += ["its prediction error $\\varepsilon_{" + str(i) + "} = Y^p_{" + str(i) + "} \\hat\\theta_{" + str(i)
              + "} + " + nt.latex(pr.known) + " - " + nt.latex(s.input) + "$ (sampled and low-passed, "
              "`eha_design.controllers.vdc`) adds a least-squares step to the estimates.", ""]
    return "\n".join(L)


def _proof(result: VerificationResult, nt: Notation) -> str:
    d = result.design
    subs = d.subsystems
    n = len(subs)
    e = result.errors
    L = _header(f"Stability proof of `{d.name}`", result)
    L += ["Checked by `eha_design.vdc.verification.verify`: along the closed loop (plant model, "
          "control laws, adaptation laws; estimation errors "
          "$\\tilde{\\theta} = \\theta - \\hat{\\theta}$ kept symbolic) every identity below is "
          "established by expansion and simplification to exactly 0.", "",
          "## Accompanying functions", ""]
    for law in result.derivation.laws:
        L += _display(f"v_{{{law.subsystem.index}}} = {nt.latex(law.accompanying)}")
    L += ["## Their rates", "",
          "Each rate is split into the virtual power flow to the next subsystem, the stabilizing "
          "term (this subsystem's gain on the previous error), the local dissipation and the "
          "adaptation terms; any other term would be reported as uncancelled.", ""]
    labels = _seed_labels("rate")
    parts_names = (("outgoing", "virtual power flow"), ("stabilizing", "stabilizing"),
                   ("local", "local"), ("adaptation", "adaptation"), ("other", "UNCANCELLED"))
    for k, r in enumerate(result.rates):
        i = k + 1
        seed = f" (compare seed {labels[i]})" if i in labels else ""
        L += [f"### $\\dot{{v}}_{{{i}}}$, {r.name}{seed}", ""]
        rhs = ""
        for attr, label in parts_names:
            val = getattr(r, attr)
            if val == 0:
                continue
            # A part that prints with a leading minus is shown as "- (its negation)".
            sign = " + "
            if sp.sympify(val).could_extract_minus_sign():
                sign, val = " - ", -val
            rhs += f"{sign}\\underbrace{{{nt.latex(val)}}}_{{\\text{{{label}}}}}"
        if rhs.startswith(" + "):
            rhs = rhs[3:]
        elif rhs.startswith(" - "):
            rhs = "-" + rhs[3:]
        L += _display(f"\\dot{{v}}_{{{i}}} = " + (rhs or "0"))
    L += ["## Weights", "",
          "The weights of $v_a = \\sum_i w_i v_i$ are solved so that every virtual power flow is "
          "cancelled by the next subsystem's stabilizing term (`w1 = 1/coupling_1`, then "
          "`w_{i+1} = -w_i * flow_i / stabilizing_{i+1}`), not assumed:", ""]
    w_tex = ", ".join(f"$w_{{{k + 1}}} = {nt.latex(w)}$" if w is not None else f"$w_{{{k + 1}}}$ none"
                      for k, w in enumerate(result.weights))
    w_code = ", ".join("None" if w is None else str(w) for w in result.weights)
    L += [f"**Weights:** {w_tex} (`w = [{w_code}]`)", ""]
    fl_rows = [(f.source, f.target, _cell(nt.latex(f.term)),
                _cell(nt.latex(f.cancelled_by)) if f.cancelled_by is not None else "**not cancelled**")
               for f in result.power_flows]
    L += _table(("from", "to", "virtual power flow", "stabilizing term that cancels it"), fl_rows)
    if d.claimed_weights is not None:
        verdict = ("equal the derived ones up to a positive scale" if result.claimed_weights_hold
                   else "do **not** cancel the virtual power flows (see `errata.md`, (28))")
        L += [f"The weights the seed prints, ${nt.latex(list(d.claimed_weights))}$, {verdict}.", ""]
    if all(w is not None for w in result.weights) and result.dissipation:
        L += ["## The weighted total", ""]
        a_terms = [sp.Mul(w, law.subsystem.inertia) / 2 for w, law in zip(result.weights, result.derivation.laws)]
        L += ["$v_a$ is bounded below by the errors, $v_a \\ge \\sum_i a_i e_i^2$ with "
              "$a_i = w_i \\cdot \\text{inertia}_i / 2 > 0$:", ""]
        L += _display(", \\quad ".join(f"a_{{{k + 1}}} = {nt.latex(a_)}" for k, a_ in enumerate(a_terms)))
        diss = sp.Add(*[-b_ * e[k] ** 2 for k, b_ in enumerate(result.dissipation)])
        boundary = sp.expand(result.weights[-1] * result.rates[-1].outgoing)
        adapt = sp.Symbol("Phi", real=True)
        L += ["Weighted sum of the rates:", ""]
        L += _display(f"\\dot{{v}}_a = \\sum_i w_i \\dot{{v}}_i = {nt.latex(diss)} + {nt.latex(adapt)} "
                      f"+ {nt.latex(boundary)}")
        L += [f"with the residual {_cell(nt.latex(result.residual))} (nothing else remains), "
              f"$\\Phi$ the weighted adaptation terms and ${nt.latex(boundary)}$ the boundary flow "
              f"to the control input, ${nt.latex(e[n])} = {nt.latex(d.command)} - "
              f"{nt.latex(d.control_input)}$. The dissipation coefficients:", ""]
        L += _display(", \\quad ".join(f"b_{{{k + 1}}} = {nt.latex(b_)}"
                                       for k, b_ in enumerate(result.dissipation)))
    L += ["## Adaptation terms", "",
          "Each weighted adaptation term is $\\le 0$ in every case of the projection, for a true "
          "value within the bounds (inside: $\\kappa = 0$; below: $\\hat{\\theta} < a \\le \\theta$; "
          "above: $\\hat{\\theta} > b \\ge \\theta$):", ""]
    rows = [(f"`{c['parameter']}`", c["subsystem"], _erratum_cell(c["term"], nt),
             "yes" if c["inside"] else "**no**", "yes" if c["below_a"] else "**no**",
             "yes" if c["above_b"] else "**no**") for c in result.adaptation_cases]
    L += _table(("parameter", "subsystem", "term", "inside", "below a", "above b"), rows)
    L += ["## The final inequality", ""]
    if result.holds:
        b_sum = sp.Add(*[-b_ * e[k] ** 2 for k, b_ in enumerate(result.dissipation)])
        L += [f"With the applied input equal to the command (${nt.latex(e[n])} = 0$) and "
              "$\\Phi \\le 0$:", ""]
        L += _display(f"\\dot{{v}}_a \\le {nt.latex(b_sum)} \\le 0")
        L += ["### Lemma", "", LEMMA, "", "### Conclusions", ""]
        L += [f"- {c}" for c in result.conclusions]
        L.append("")
    else:
        L += ["**The proof fails:**", ""]
        L += [f"- {f}" for f in result.failures]
        L.append("")
    if result.filter is not None:
        f = result.filter
        L += ["## The required-velocity filter", "",
              f"With $\\epsilon = x_{{ed}} - x_e$ the first error is $e_1 = v_{{er}} - v_e = {_filter_latex(f)}$, "
              f"a filter of the position error with characteristic polynomial ${nt.latex(f.polynomial)}$; "
              "Routh-Hurwitz: " + ", ".join(f"${nt.latex(c)} > 0$" for c in f.hurwitz) + ".", ""]
    if result.boundedness:
        L += ["## The boundedness chain", "", "Signals shown bounded, in order, and from what:", ""]
        L += _table(("signal", "from"), [(sig, why) for sig, why in result.boundedness])
    L += ["## Assumptions", "", "*shown*: checked by the verifier; *stated*: taken for granted.", ""]
    L += _table(("assumption", "", "used in"),
                [(a_.statement, "shown" if a_.shown else "stated", "; ".join(a_.used_in))
                 for a_ in result.assumptions])
    L += ["", "## Checks", ""]
    L += _table(("check", "holds", "detail"),
                [(c.name, "yes" if c.holds else "**no**", _code(c.detail)) for c in result.checks])
    return "\n".join(L)


def _filter_latex(f) -> str:
    """``e_1`` of the required-velocity filter in ``epsilon`` and its rate."""
    d_eps = sp.Symbol("d" + f.epsilon.name, real=True)
    return sp.latex(f.e1, symbol_names={f.epsilon: r"\epsilon", d_eps: r"\dot{\epsilon}"})


def _errata(result: VerificationResult, errata: Sequence[Erratum], nt: Notation) -> str:
    L = _header("Errata against the seed", result)
    L += ["The seed's printed equations (transcribed as data in `eha_design/data/seed_printed.toml`, "
          "plus the design's `claimed_weights`) compared with what the engine derives "
          f"(`eha_design.vdc.errata.compute_errata`): {len(errata)} discrepancies.", ""]
    L += _errata_table(errata, nt) if errata else ["(none)", ""]
    return "\n".join(L)


__all__ = ["DOCUMENT_NAMES", "DerivationDocuments", "Notation", "render_derivations"]
