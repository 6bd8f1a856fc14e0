"""The derivation documents (eha_design.vdc.documents, ``eha-design derive``).

The committed ``derivations/*.md`` are regenerated into a temporary folder and compared:
a change of the model, a design or the engine that is not followed by
``eha-design derive --out derivations/`` fails here. The content checks compare the
documents with the engine's objects (verify(), compute_errata()), not with typed answers.

SymPy's printers (LaTeX, str) write every formula of the documents, and their output
changes between SymPy releases (term order, spacing, brackets) without any change of the
mathematics. Two measures keep that from failing the suite for the wrong reason:

* ``pyproject.toml`` pins SymPy below the next minor release (``<1.15``): the committed
  documents, and the proof's exact simplifications, are those of the tested series.
* The staleness check is split. The part that does not depend on the printers (the prose,
  the headings, the tables' rows, every number outside a formula: each document with its
  formulas and code spans masked and its whitespace normalised) runs on every SymPy. The
  byte-for-byte comparison, which is also a check of the formulas, runs on the SymPy series
  the documents were rendered with (:data:`RENDERED_WITH`) and is skipped, saying why, on
  another. Parsing the LaTeX back into expressions was the alternative; SymPy's LaTeX
  parser needs ANTLR and is not complete, so it would trade a printer dependence for a
  parser one. The formulas' content is checked on every SymPy by the content tests below,
  which compare the documents with the expressions the renderer is given.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import sympy as sp

from eha_design.cli import main
from eha_design.vdc.documents import DOCUMENT_NAMES, Notation, render_derivations
from eha_design.vdc.design import load_design
from eha_design.vdc.errata import compute_errata
from eha_design.vdc.verification import verify

REPO = Path(__file__).resolve().parent.parent
COMMITTED = REPO / "derivations"


@pytest.fixture(scope="module")
def result():
    return verify(load_design())


@pytest.fixture(scope="module")
def docs(result):
    return render_derivations(result.design, result)


#: The SymPy series (major.minor) the committed documents were rendered with.
RENDERED_WITH = "1.14"

_DISPLAY = re.compile(r"^\$\$\n.*?\n\$\$$", re.M | re.S)
_INLINE = re.compile(r"\$[^$\n]+\$")
_CODE = re.compile(r"`[^`\n]*`")


def _without_formulas(text: str) -> str:
    """``text`` with every formula and code span masked and whitespace normalised: what a
    new SymPy printer cannot change."""
    text = _DISPLAY.sub("<display formula>", text)
    text = _INLINE.sub("<formula>", text)
    text = _CODE.sub("`code`", text)
    return "\n".join(" ".join(line.split()) for line in text.splitlines()).strip()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory):
    out = tmp_path_factory.mktemp("derivations")
    assert main(["derive", "--out", str(out)]) == 0
    return out


def _stale(rendered, same) -> list[str]:
    return [n for n in DOCUMENT_NAMES
            if not (COMMITTED / n).exists()
            or not same((COMMITTED / n).read_text(encoding="utf-8"), (rendered / n).read_text(encoding="utf-8"))]


def test_committed_derivations_are_up_to_date_outside_the_formulas(rendered):
    written = sorted(p.name for p in rendered.iterdir())
    assert written == sorted(DOCUMENT_NAMES)  # nothing else, no temporary files left over
    masked = _without_formulas((COMMITTED / "model.md").read_text(encoding="utf-8"))
    assert "<formula>" in masked and "<display formula>" in masked and "$" not in masked  # the mask bites
    stale = _stale(rendered, lambda a, b: _without_formulas(a) == _without_formulas(b))
    assert not stale, (f"derivations/{', '.join(stale)} out of date: run "
                       "`eha-design derive --out derivations/` and commit the result")


def test_committed_derivations_are_up_to_date(rendered):
    series = ".".join(sp.__version__.split(".")[:2])
    if series != RENDERED_WITH:
        pytest.skip(f"SymPy {sp.__version__} prints formulas differently from SymPy {RENDERED_WITH}, with "
                    "which derivations/ were rendered; the printer-independent check ran")
    stale = _stale(rendered, lambda a, b: a == b)
    assert not stale, (f"derivations/{', '.join(stale)} out of date: run "
                       "`eha-design derive --out derivations/` and commit the result")


def test_output_is_deterministic(docs, result):
    again = render_derivations(result.design, result)
    assert again.files == docs.files
    assert docs.names == DOCUMENT_NAMES


def test_weights_line_holds_the_weights_verify_solved(docs, result):
    proof = docs.text("proof.md")
    line = next(ln for ln in proof.splitlines() if ln.startswith("**Weights:**"))
    nt = Notation.for_design(result.design)
    for k, w in enumerate(result.weights):
        assert w is not None
        assert f"$w_{{{k + 1}}} = {nt.latex(w)}$" in line
    assert "w = [" + ", ".join(str(w) for w in result.weights) + "]" in line
    # the seed's printed (28) weights are not the derived ones, and are not on that line
    assert result.claimed_weights_hold is False
    for w in result.design.claimed_weights[1:]:
        assert nt.latex(w) not in line


def test_proof_has_every_rate_split_and_the_final_inequality(docs, result):
    proof = docs.text("proof.md")
    nt = Notation.for_design(result.design)
    for k, r in enumerate(result.rates):
        block = proof.split(f"### $\\dot{{v}}_{{{k + 1}}}$")[1].split("###")[0]
        assert "\\text{virtual power flow}" in block and "\\text{local}" in block
        assert ("\\text{stabilizing}" in block) == (r.stabilizing != 0)
        assert nt.latex(r.outgoing) in block
        assert "UNCANCELLED" not in block
    final = proof.split("## The final inequality")[1]
    e = result.errors
    rhs = nt.latex(sp.Add(*[-b * e[k] ** 2 for k, b in enumerate(result.dissipation)]))
    assert f"\\dot{{v}}_a \\le {rhs} \\le 0" in final
    for c in ("(30)", "(31)", "(32)", "(33)", "(34)"):
        assert c in final
    assert "### Lemma" in final and "## Assumptions" in final


def test_errata_table_against_the_seed(docs, result):
    errata = compute_errata(result)
    text = docs.text("errata.md")
    rows = [ln for ln in text.splitlines() if ln.startswith("| (")]
    assert len(rows) == len(errata)
    assert text.splitlines().count("| equation | printed | derived | explanation |") == 1
    (row28,) = [r for r in rows if r.startswith("| (28) |")]
    nt = Notation.for_design(result.design)
    assert nt.latex(list(result.weights)).replace("|", "\\vert ") in row28
    assert nt.latex(list(result.design.claimed_weights)) in row28
    # every erratum's equation label, in order
    assert [r.split("|")[1].strip() for r in rows] == [e.equation for e in errata]


def test_model_document_has_the_corrected_balances_and_corrections(docs):
    text = docs.text("model.md")
    # the corrected torque balance J_m dw_e/dt = K_m i_e - B_m w_e - V_p P_e, from the model
    # (compared as an expression, and then as the line the renderer prints for it)
    from eha_design.plant import model as m

    rotor = next(b for b in m.balances(sp.Symbol("u_a", real=True)) if b.flow == m.w_e)
    assert sp.expand(rotor.rhs - (m.K_m * m.i_e - m.B_m * m.w_e - m.V_p * m.P_e)) == 0 and rotor.inertia == m.J_m
    nt = Notation.for_design(load_design())
    assert f"{nt.latex(rotor.inertia)} {nt.name('dw_e')} = {nt.latex(rotor.rhs)}" in text
    corrections = text.split("## Corrections against the seed")[1].split("## Parameters")[0]
    assert "| (1), line 2 |" in corrections and "| (2) |" in corrections
    assert "| (28) |" not in corrections  # only the model's equations (1)-(4) belong here
    # power balance with K_m = K_e: supply u_a i_e, no transformer residual
    after = text.split("With $K_{m} = K_{e}$")[1].split("$$")[1]
    assert "i_{e} u_{a}" in after and "K_{m}" not in after


def test_laws_document_has_every_regressor_and_law(docs, result):
    text = docs.text("laws.md")
    nt = Notation.for_design(result.design)
    for law in result.derivation.laws:
        i = law.subsystem.index
        assert f"Y_{{{i}}} = {nt.latex(sp.Matrix([list(law.regressor.Y)]))}" in text
        assert nt.eq(law.subsystem.next_required, law.next_required) in text
        for p in law.subsystem.parameters:
            assert f"| `{p.name}` |" in text


def test_notation_follows_the_paper():
    nt = Notation.for_design(load_design())
    cases = {
        "w_e": r"\omega_{e}", "dP_ed": r"\dot{P}_{ed}", "ddx_ed": r"\ddot{x}_{ed}",
        "d3x_ed": r"{x_{ed}}^{(3)}", "K_e_hat": r"\hat{K}_{e}", "T_m_e": r"\tilde{\theta}_{m_{e}}",
        "kappa_F_sc": r"\kappa_{F_{sc}}", "k_V_p": r"k_{V_{p}}", "k3": "k_{3}", "e1": "e_{1}",
        "lambda": r"\lambda", "w1": "w_{1}", "dtheta_hat": r"\dot{\hat{\theta}}", "u_max": "u_{max}",
    }
    for name, tex in cases.items():
        assert nt.name(name) == tex, name


def test_cli_other_design_into_another_folder(tmp_path):
    out = tmp_path / "eha3"
    assert main(["derive", "--design", "eha3", "--out", str(out)]) == 0
    proof = (out / "proof.md").read_text(encoding="utf-8")
    r = verify(load_design("eha3"))
    line = next(ln for ln in proof.splitlines() if ln.startswith("**Weights:**"))
    assert "w = [" + ", ".join(map(str, r.weights)) + "]" in line
    assert "motor_torque" not in (out / "decomposition.md").read_text(encoding="utf-8")


def test_cli_broken_design_writes_documents_and_exits_1(tmp_path):
    src = (REPO / "eha_design" / "data" / "design_eha5.toml").read_text(encoding="utf-8")
    assert 'stabilizing_gain = "k5"\n' in src
    f = tmp_path / "broken.toml"
    f.write_text(src.replace('stabilizing_gain = "k5"\n', ""), encoding="utf-8")
    out = tmp_path / "docs"
    assert main(["derive", "--design", str(f), "--out", str(out)]) == 1
    proof = (out / "proof.md").read_text(encoding="utf-8")
    assert "**The proof fails:**" in proof
    assert re.search(r"virtual power flow V_p\*e2\*e3 from 'cylinder' to 'motor_torque' is not cancelled", proof)
    assert "**not cancelled**" in proof


def test_cli_bad_design_exit_2(tmp_path, capsys):
    assert main(["derive", "--design", str(tmp_path / "missing.toml"), "--out", str(tmp_path / "x")]) == 2
    assert "cannot read design file" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
