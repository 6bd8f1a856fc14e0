"""VDC design: the virtual decomposition as data, and what follows from it symbolically.

A design file (TOML, see ``data/design_eha5.toml``) lists the subsystems from the load
to the control input. :func:`load_design` parses and validates it; :func:`derive`
derives, from the design and the plant model alone,

* the regressor ``Y_i`` and parameter vector ``theta_i`` of each subsystem, with
  ``Y_i theta_i + known_i`` identical to the model terms the control law compensates;
* the control law of each subsystem (seed (7), (12), (17), (22), corrected) and the
  required value it hands to the next subsystem;
* the update functions ``s_i = e_i Y_i^T`` of the P-function adaptation (Definition 1);
* the accompanying function ``v_i`` of each subsystem.

The proof that these laws are stable is :mod:`eha_design.vdc.verification`.

Sign conventions (the seed's): the error of subsystem ``i`` is
``e_i = required_i - flow_i`` (e.g. ``e_1 = v_er - v_e``, ``e_2 = P_ed - P_e``), and
the error of the control input ``e_{n+1} = command - control_input`` (``u_ed - u_e``).
"""

from __future__ import annotations

import ast
import math
import re
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import sympy as sp
from sympy.parsing.sympy_parser import parse_expr

from ..plant import model
from ..plant.signals import REFERENCE_NAMES
from ..errors import DesignError, parse_input_text, read_input_text

# --- symbols shared by every design --------------------------------------------------------
#: Reference position and its first five time derivatives (a controller uses what it needs).
REFERENCE = sp.symbols(" ".join(REFERENCE_NAMES), real=True)
x_ed, dx_ed, ddx_ed, d3x_ed, d4x_ed, d5x_ed = REFERENCE

#: Time derivative of the symbols whose derivative is known exactly: the reference chain
#: and the piston position (``dx_e/dt = v_e`` is kinematics, not a model assumption).
TIME_DERIVATIVE: dict[sp.Symbol, sp.Expr] = {
    **{REFERENCE[k]: REFERENCE[k + 1] for k in range(5)},
    model.x_e: model.v_e,
}

#: Named model expressions a design may use in its dynamics.
MACROS: dict[str, sp.Expr] = {"F_f": model.friction(model.v_e), "T_e": model.T_e}

_GAIN_NAME = re.compile(r"^(lambda|k\d+)$")
_IDENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")

_SAFE_FUNCTIONS = {
    "exp": sp.exp, "log": sp.log, "sqrt": sp.sqrt, "tanh": sp.tanh, "Abs": sp.Abs,
    "sin": sp.sin, "cos": sp.cos, "pi": sp.pi, "sign": sp.sign,
}


def gain_symbol(name: str) -> sp.Symbol:
    """The symbol of a feedback gain (``lambda``, ``k1``, ...), declared positive."""
    return sp.Symbol(name, positive=True)


@dataclass(frozen=True)
class DesignParameter:
    """One uncertain parameter of a subsystem, estimated by the P-function (Definition 1).

    Attributes
    ----------
    name : str
        Identifier used for the estimate (``theta_hat``) in code, CSV and JSON.
    theta : sympy.Expr
        The true parameter as an expression of plant symbols (e.g. ``V_e/(4*E_e)``).
    a, b : float
        Projection bounds, ``a < b``, in the unit of ``theta``.
    k, c : float
        Update gain ``k > 0`` and correction gain ``c > 0`` of the P-function.
    """

    name: str
    theta: sp.Expr
    a: float
    b: float
    k: float
    c: float

    def __post_init__(self) -> None:
        for f in ("a", "b", "k", "c"):
            v = getattr(self, f)
            if not math.isfinite(v):
                raise DesignError(f"parameter {self.name}: {f} = {v!r} is not finite")
        if not self.a < self.b:
            raise DesignError(f"parameter {self.name}: bounds need a < b, got a = {self.a!r}, b = {self.b!r}")
        if self.k <= 0:
            raise DesignError(f"parameter {self.name}: update gain k = {self.k!r} must be positive")
        if self.c <= 0:
            raise DesignError(f"parameter {self.name}: correction gain c = {self.c!r} must be positive")

    # Symbols of this parameter in the laws and the proof.
    @property
    def hat(self) -> sp.Symbol:
        """The estimate ``theta_hat``."""
        return sp.Symbol(f"{self.name}_hat", real=True)

    @property
    def true(self) -> sp.Symbol:
        """A placeholder for the true value (the proof keeps ``theta - theta_hat`` symbolic)."""
        return sp.Symbol(f"{self.name}_true", real=True)

    @property
    def k_sym(self) -> sp.Symbol:
        return sp.Symbol(f"k_{self.name}", positive=True)

    @property
    def c_sym(self) -> sp.Symbol:
        return sp.Symbol(f"c_{self.name}", positive=True)

    @property
    def kappa(self) -> sp.Symbol:
        """The projection term ``kappa`` of Definition 1."""
        return sp.Symbol(f"kappa_{self.name}", real=True)

    @property
    def a_sym(self) -> sp.Symbol:
        return sp.Symbol(f"a_{self.name}", real=True)

    @property
    def b_sym(self) -> sp.Symbol:
        return sp.Symbol(f"b_{self.name}", real=True)


@dataclass(frozen=True)
class Subsystem:
    """One subsystem of the virtual decomposition: ``inertia * d(flow)/dt = dynamics``.

    ``input = coupling * next_flow`` is the effort received from the next subsystem
    (for the last one, from the control input). ``local_gain`` and ``stabilizing_gain``
    are expressions of the (positive) gain symbols. ``known`` lists the plant parameters
    the law uses as known exactly (not estimated); the proof checks that every plant
    parameter in the law is either estimated or listed here.
    """

    index: int
    name: str
    description: str
    flow: sp.Symbol
    required: sp.Symbol
    inertia: sp.Expr
    dynamics: sp.Expr
    input: sp.Expr
    next_flow: sp.Symbol
    next_required: sp.Symbol
    coupling: sp.Expr
    local_gain: sp.Expr
    stabilizing_gain: sp.Expr
    parameters: tuple[DesignParameter, ...]
    known: tuple[sp.Symbol, ...] = ()

    @property
    def d_required(self) -> sp.Symbol:
        """The time derivative of the required value (``dP_ed`` for ``P_ed``)."""
        return sp.Symbol(f"d{self.required.name}", real=True)

    @property
    def error(self) -> sp.Expr:
        """``e_i = required - flow``."""
        return self.required - self.flow

    @property
    def d_flow(self) -> sp.Symbol:
        """The measured rate of the flow (``dv_e`` for ``v_e``), in the prediction regressor."""
        return sp.Symbol(f"d{self.flow.name}", real=True)


@dataclass(frozen=True)
class Design:
    """A parsed, validated VDC design (see the module docstring)."""

    name: str
    description: str
    control_input: sp.Symbol
    command: sp.Symbol
    required_velocity: sp.Symbol
    required_velocity_definition: sp.Expr
    subsystems: tuple[Subsystem, ...]
    claimed_weights: tuple[sp.Expr, ...] | None
    gains: tuple[sp.Symbol, ...]
    source: str

    @property
    def parameters(self) -> tuple[DesignParameter, ...]:
        """All uncertain parameters, subsystem by subsystem."""
        return tuple(p for s in self.subsystems for p in s.parameters)


# --- parsing -----------------------------------------------------------------------------
def _namespace(required_names: list[str], control_input: str, command: str, source: str) -> dict[str, sp.Basic]:
    ns: dict[str, sp.Basic] = dict(_SAFE_FUNCTIONS)
    ns.update({n: s for n, s in model.P.items()})
    ns.update({n: s for n, s in zip(model.STATE_NAMES, model.STATE)})
    ns.update({"F_e": model.F_e, "u_e": model.u_e})
    ns.update({s.name: s for s in REFERENCE})
    ns.update(MACROS)
    for r in required_names + [command]:
        ns[r] = sp.Symbol(r, real=True)
        ns["d" + r] = sp.Symbol("d" + r, real=True)
    if control_input not in ns:
        raise DesignError(f"{source}: control_input = {control_input!r} is not a symbol of the plant model")
    return ns


#: Limits on a design's expressions (a design is data, not a program): characters, AST nodes,
#: nesting depth of brackets and calls, digits of an integer literal, and the size of a
#: power's exponent, which must be a number written out (``x**2``, ``x**-1``, ``x**0.5``):
#: ``0*9**9**9`` would have SymPy (and Python's big integers) compute 9**387420489 first.
MAX_EXPRESSION_CHARS = 2000
MAX_EXPRESSION_NODES = 500
MAX_EXPRESSION_DEPTH = 24
MAX_INTEGER_DIGITS = 30
MAX_EXPONENT = 16

_AST_OPERATORS = (ast.Add, ast.Sub, ast.Mult, ast.Div, ast.Pow, ast.UAdd, ast.USub)


def _literal_number(node: ast.AST) -> float | None:
    """The value of a number written out (``2``, ``-1``, ``0.5``), else ``None``."""
    if isinstance(node, ast.UnaryOp) and isinstance(node.op, (ast.UAdd, ast.USub)):
        v = _literal_number(node.operand)
        return None if v is None else (-v if isinstance(node.op, ast.USub) else v)
    if isinstance(node, ast.Constant) and type(node.value) in (int, float):
        return float(node.value)
    return None


def _check_expression_limits(src: str, where: str, text: str, functions: set[str]) -> None:
    """Refuse an expression whose parsing or evaluation could run away (see the limits above)."""
    def bad(why: str) -> DesignError:
        return DesignError(f"{where} = {_shown(text)}: {why}")

    if len(src) > MAX_EXPRESSION_CHARS:
        raise bad(f"longer than {MAX_EXPRESSION_CHARS} characters")
    depth = 0
    for ch in src:
        depth += (ch in "([{") - (ch in ")]}")
        if depth > MAX_EXPRESSION_DEPTH:
            raise bad(f"nested deeper than {MAX_EXPRESSION_DEPTH} brackets")
    try:
        tree = ast.parse(src.strip(), mode="eval")
    except (SyntaxError, ValueError, RecursionError, MemoryError):
        raise bad("cannot parse") from None
    nodes = list(ast.walk(tree))
    if len(nodes) > MAX_EXPRESSION_NODES:
        raise bad(f"more than {MAX_EXPRESSION_NODES} terms and operators")
    for node in nodes:
        if isinstance(node, (ast.Expression, ast.Load, ast.BinOp, ast.UnaryOp, ast.Name) + _AST_OPERATORS):
            pass
        elif isinstance(node, ast.Constant) and type(node.value) in (int, float):
            if type(node.value) is int and len(str(abs(node.value))) > MAX_INTEGER_DIGITS:
                raise bad(f"an integer literal longer than {MAX_INTEGER_DIGITS} digits")
        elif isinstance(node, ast.Call):
            if not (isinstance(node.func, ast.Name) and node.func.id in functions) or node.keywords:
                raise bad("only calls of " + ", ".join(sorted(functions)) + " are allowed")
        else:
            raise bad(f"{type(node).__name__} is not allowed in an expression")
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
            e = _literal_number(node.right)
            if e is None or abs(e) > MAX_EXPONENT:
                raise bad(f"exponents must be numbers within +-{MAX_EXPONENT} written out, "
                          f"got {ast.unparse(node.right)!r}")


def _shown(value: Any, limit: int = 80) -> str:
    """``repr`` of a file's value for a one-line message, shortened if long."""
    r = repr(value)
    return r if len(r) <= limit else r[:limit - 3] + "..."


def _parse(text: Any, where: str, ns: Mapping[str, sp.Basic], allow_gains: bool = False) -> sp.Expr:
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        if not math.isfinite(text):
            raise DesignError(f"{where} = {text!r} is not finite")
        return sp.nsimplify(text)
    if not isinstance(text, str) or not text.strip():
        raise DesignError(f"{where}: expected an expression string, got {_shown(text)}")
    src = re.sub(r"\blambda\b", "lambda_", text)
    _check_expression_limits(src, where, text, {n for n, f in _SAFE_FUNCTIONS.items() if callable(f)})
    local = dict(ns)
    names = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", src))
    for n in names:
        gname = "lambda" if n == "lambda_" else n
        if allow_gains and _GAIN_NAME.match(gname) and n not in local:
            local[n] = gain_symbol(gname)
    unknown = sorted(n for n in names if n not in local)
    if unknown:
        bad = "lambda" if unknown[0] == "lambda_" else unknown[0]
        raise DesignError(f"{where}: unknown symbol {bad!r} in {_shown(text)}")
    try:
        expr = parse_expr(src, local_dict=local, global_dict={"Integer": sp.Integer,
                          "Float": sp.Float, "Rational": sp.Rational, "Symbol": sp.Symbol})
    except Exception as exc:  # SymPy raises many types for bad syntax
        raise DesignError(f"{where}: cannot parse {_shown(text)} ({type(exc).__name__})") from None
    if not isinstance(expr, sp.Expr):
        raise DesignError(f"{where}: {_shown(text)} is not an expression")
    return expr


def _gain_expression(raw: Any, where: str) -> sp.Expr:
    """A gain term of a law: ``"0"`` or an expression of gain symbols and numbers only."""
    if raw in ("0", 0):
        return sp.Integer(0)
    names = set(re.findall(r"[A-Za-z_][A-Za-z0-9_]*", raw)) if isinstance(raw, str) else {None}
    if not names or not all(n is not None and _GAIN_NAME.match(n) for n in names):
        raise DesignError(f"{where} = {_shown(raw)} must be an expression of gain symbols "
                          "(lambda, k1, k2, ...) or \"0\"")
    return _parse(raw, where, {}, allow_gains=True)


def _check_keys(table: Mapping[str, Any], allowed: set[str], required: set[str], where: str) -> None:
    if not isinstance(table, Mapping):
        raise DesignError(f"{where}: expected a table, got {table!r}")
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise DesignError(f"{where}: unknown key {unknown[0]!r}")
    missing = sorted(required - set(table))
    if missing:
        raise DesignError(f"{where}: missing key {missing[0]!r}")


def _number(v: Any, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise DesignError(f"{where} = {v!r} is not a number")
    return float(v)


_TOP_KEYS = {"name", "description", "control_input", "command", "required_velocity",
             "claimed_weights", "subsystem"}
_SUB_KEYS = {"name", "description", "flow", "required", "inertia", "dynamics", "input",
             "local_gain", "stabilizing_gain", "parameters", "known"}
_PAR_KEYS = {"name", "theta", "bounds", "k", "c"}


def parse_design(data: Mapping[str, Any], source: str = "<design>") -> Design:
    """Build a :class:`Design` from the parsed TOML mapping; raises :class:`DesignError`."""
    _check_keys(data, _TOP_KEYS, {"name", "control_input", "command", "required_velocity", "subsystem"}, source)
    subs_raw = data["subsystem"]
    if not isinstance(subs_raw, list) or not subs_raw:
        raise DesignError(f"{source}: [[subsystem]] must be a non-empty array of tables")
    rv = data["required_velocity"]
    _check_keys(rv, {"name", "definition"}, {"name", "definition"}, f"{source}: [required_velocity]")
    required_names = [s.get("required") if isinstance(s, Mapping) else None for s in subs_raw]
    for k, r in enumerate(required_names):
        if not isinstance(r, str) or not _IDENT.match(r):
            raise DesignError(f"{source}: subsystem {k + 1}: 'required' must be an identifier, got {r!r}")
    command = data["command"]
    control_input = data["control_input"]
    for key, val in (("command", command), ("control_input", control_input)):
        if not isinstance(val, str) or not _IDENT.match(val):
            raise DesignError(f"{source}: {key} must be an identifier, got {val!r}")
    ns = _namespace(required_names, control_input, command, source)
    rv_name = rv["name"]
    if rv_name != required_names[0]:
        raise DesignError(f"{source}: required_velocity.name {rv_name!r} must be the first subsystem's "
                          f"required value {required_names[0]!r}")
    rv_def = _parse(rv["definition"], f"{source}: required_velocity.definition", ns, allow_gains=True)
    try:
        time_derivative(rv_def)  # validates: only the reference and x_e may appear
    except DesignError as exc:
        raise DesignError(f"{source}: {exc}") from None
    u_sym = ns[control_input]

    flows = []
    for k, s in enumerate(subs_raw):
        where = f"{source}: subsystem {k + 1}"
        _check_keys(s, _SUB_KEYS, {"name", "flow", "required", "inertia", "dynamics", "input",
                                   "local_gain", "parameters"}, where)
        f = ns.get(s["flow"]) if isinstance(s["flow"], str) else None
        if f not in model.STATE[1:]:
            raise DesignError(f"{where}: flow {s['flow']!r} must be one of v_e, P_e, w_e, i_e")
        flows.append(f)
    if len(set(flows)) != len(flows):
        raise DesignError(f"{source}: two subsystems have the same flow variable")

    subsystems = []
    names_seen: set[str] = set()
    for k, s in enumerate(subs_raw):
        where = f"{source}: subsystem {k + 1} ({s['name']})"
        if s["name"] in names_seen:
            raise DesignError(f"{where}: duplicate subsystem name")
        names_seen.add(s["name"])
        inertia = _parse(s["inertia"], f"{where}: inertia", ns)
        dynamics = _parse(s["dynamics"], f"{where}: dynamics", ns)
        inp = _parse(s["input"], f"{where}: input", ns)
        last = k == len(subs_raw) - 1
        next_flow = u_sym if last else flows[k + 1]
        next_req = ns[command] if last else ns[required_names[k + 1]]
        coupling = sp.simplify(inp / next_flow)
        if coupling.has(next_flow) or coupling.free_symbols & set(model.STATE) or coupling == 0:
            raise DesignError(f"{where}: input {s['input']!r} must be a coefficient times "
                              f"{next_flow} (the next subsystem's flow)")
        # Gains are positive symbols; a gain term may be any expression of them ("k1",
        # "-k1", "2*k3"): whether it dissipates or cancels is the proof's to decide.
        lg = _gain_expression(s["local_gain"], f"{where}: local_gain")
        if lg == 0:
            raise DesignError(f"{where}: local_gain = {_shown(s['local_gain'])} must contain a gain symbol")
        if k == 0:
            if "stabilizing_gain" in s:
                raise DesignError(f"{where}: the first subsystem has no stabilizing_gain")
            sg: sp.Expr = sp.Integer(0)
        else:
            sg = _gain_expression(s.get("stabilizing_gain", "0"), f"{where}: stabilizing_gain")
        known_raw = s.get("known", [])
        if not isinstance(known_raw, list) or not all(isinstance(n, str) and n in model.P for n in known_raw):
            raise DesignError(f"{where}: known = {_shown(known_raw)} must list plant parameter names")
        known = tuple(model.P[n] for n in known_raw)
        params_raw = s["parameters"]
        if not isinstance(params_raw, list):
            raise DesignError(f"{where}: parameters must be an array of tables")
        params = []
        for j, pr in enumerate(params_raw):
            pw = f"{where}: parameter {j + 1}"
            _check_keys(pr, _PAR_KEYS, {"theta", "bounds", "k", "c"}, pw)
            theta = _parse(pr["theta"], f"{pw}: theta", ns)
            if not theta.free_symbols or not theta.free_symbols <= set(model.PARAMS):
                raise DesignError(f"{pw}: theta {pr['theta']!r} must be an expression of plant parameters")
            name = pr.get("name", pr["theta"])
            if not isinstance(name, str) or not _IDENT.match(name):
                raise DesignError(f"{pw}: a compound theta {pr['theta']!r} needs a 'name' identifier")
            bounds = pr["bounds"]
            if not isinstance(bounds, list) or len(bounds) != 2:
                raise DesignError(f"{pw}: bounds must be [a, b], got {bounds!r}")
            # The numbers' own errors name pw already (wrapped below, it was printed twice); they
            # come first: bounds = ["10", 100] was "need [a, b] with a < b", not "'10' is not a number".
            numbers = {f: _number(v, f"{pw}: {f}")
                       for f, v in (("a", bounds[0]), ("b", bounds[1]), ("k", pr["k"]), ("c", pr["c"]))}
            if not numbers["a"] < numbers["b"]:
                raise DesignError(f"{pw} ({name}): bounds = {_shown(bounds)}: need [a, b] with a < b")
            try:
                params.append(DesignParameter(name=name, theta=theta, **numbers))
            except DesignError as exc:
                raise DesignError(f"{pw}: {exc}") from None
        subsystems.append(Subsystem(
            index=k + 1, name=s["name"], description=s.get("description", ""), flow=flows[k],
            required=ns[required_names[k]], inertia=inertia, dynamics=dynamics, input=inp,
            next_flow=next_flow, next_required=next_req, coupling=coupling,
            local_gain=lg, stabilizing_gain=sg, parameters=tuple(params), known=known))

    all_names = [p.name for s in subsystems for p in s.parameters]
    dup = sorted({n for n in all_names if all_names.count(n) > 1})
    if dup:
        raise DesignError(f"{source}: parameter name {dup[0]!r} is used twice")

    claimed = data.get("claimed_weights")
    claimed_t = None
    if claimed is not None:
        if not isinstance(claimed, list) or len(claimed) != len(subsystems):
            raise DesignError(f"{source}: claimed_weights must list one expression per subsystem "
                              f"({len(subsystems)})")
        claimed_t = tuple(_parse(w, f"{source}: claimed_weights[{j}]", ns, allow_gains=True)
                          for j, w in enumerate(claimed))

    gains = {g for g in rv_def.free_symbols if _GAIN_NAME.match(g.name)}
    for s in subsystems:
        gains |= s.local_gain.free_symbols | s.stabilizing_gain.free_symbols
    gain_order = sorted(gains, key=lambda g: (g.name != "lambda", int(g.name[1:]) if g.name[1:].isdigit() else 0))
    local = [g for s in subsystems for g in s.local_gain.free_symbols]
    if len(set(local)) != len(local):
        raise DesignError(f"{source}: two subsystems share a local gain")

    desc = data.get("description", "")
    if not isinstance(data["name"], str) or not isinstance(desc, str):
        raise DesignError(f"{source}: name and description must be strings")
    return Design(
        name=data["name"], description=desc, control_input=u_sym,
        command=ns[command], required_velocity=ns[rv_name], required_velocity_definition=rv_def,
        subsystems=tuple(subsystems), claimed_weights=claimed_t, gains=tuple(gain_order), source=source)


BUILTIN_DESIGNS = ("eha5", "eha3")


def load_design(spec: str | Path | None = None) -> Design:
    """A design from a built-in name (``eha5`` default, ``eha3``) or a TOML file path."""
    if spec is None or str(spec) in BUILTIN_DESIGNS:
        name = "eha5" if spec is None else str(spec)
        text = resources.files("eha_design").joinpath("data", f"design_{name}.toml").read_text("utf-8")
        source = name
    else:
        path = Path(spec)
        text = read_input_text(path, "design file", DesignError)
        source = str(path)
    return parse_design(parse_input_text(text, source, "design file", DesignError), source)


# --- derivation ----------------------------------------------------------------------------
def time_derivative(expr: sp.Expr) -> sp.Expr:
    """Total time derivative using only exactly known derivatives (:data:`TIME_DERIVATIVE`).

    The required velocity may depend on the reference and on ``x_e`` only: the rate of
    any other state would need the (uncertain) model.
    """
    bad = sorted(expr.free_symbols & (set(model.STATE) - {model.x_e}), key=str)
    if bad:
        raise DesignError(f"required velocity {expr} depends on the state {bad[0]}; "
                          "only the reference and x_e are allowed")
    return sp.expand(sum(sp.diff(expr, sym) * d for sym, d in TIME_DERIVATIVE.items()))


@dataclass(frozen=True)
class Regressor:
    """``Y theta + known``: the linear-in-parameters form of a subsystem's model terms."""

    Y: tuple[sp.Expr, ...]
    theta: tuple[sp.Expr, ...]
    known: sp.Expr

    def reproduce(self) -> sp.Expr:
        """``Y theta + known`` with the true parameter expressions."""
        return sp.Add(*[y * t for y, t in zip(self.Y, self.theta)]) + self.known


def parameter_coordinates(params: tuple[DesignParameter, ...], where: str) -> dict[sp.Symbol, sp.Expr]:
    """Plant symbols as expressions of the parameters' ``_true`` coordinates.

    Each compound ``theta`` (e.g. ``F_s - F_c``) is solved for one plant symbol that no
    other parameter uses as its own (``F_s -> F_sc_true + F_c_true``).
    """
    subs: dict[sp.Symbol, sp.Expr] = {}
    singles = {p.theta for p in params if isinstance(p.theta, sp.Symbol)}
    for p in params:
        if isinstance(p.theta, sp.Symbol):
            subs[p.theta] = p.true
    for p in params:
        if isinstance(p.theta, sp.Symbol):
            continue
        cands = sorted((s for s in p.theta.free_symbols if s not in singles and s not in subs), key=str)
        for s in cands:
            sol = sp.solve(sp.Eq(p.true, p.theta), s, dict=True)
            if len(sol) == 1:
                subs[s] = sol[0][s].subs(subs)
                break
        else:
            raise DesignError(f"{where}: cannot make parameter {p.name} = {p.theta} a coordinate "
                              "(no plant symbol of its own to solve for)")
    return subs


def linear_regressor(expr: sp.Expr, params: tuple[DesignParameter, ...], where: str) -> Regressor:
    """Write ``expr`` as ``Y theta + known`` for the uncertain ``params``.

    Each compound ``theta`` (e.g. ``F_s - F_c``) is made a coordinate by solving it
    for one plant symbol that no other parameter uses as its own; ``expr`` must then be
    affine in the coordinates, with coefficients ``Y`` free of every uncertain symbol.
    A parameter that does not appear gets ``Y = 0`` (the proof reports it).
    """
    subs = parameter_coordinates(params, where)
    e = sp.expand(sp.expand(expr).subs(subs))
    coords = [p.true for p in params]
    uncertain = set(subs)
    Y = []
    for p in params:
        y = sp.simplify(sp.diff(e, p.true))
        if y.free_symbols & (set(coords) | uncertain):
            raise DesignError(f"{where}: the model terms are not linear in parameter {p.name} = {p.theta}")
        Y.append(y)
    known = sp.simplify(sp.expand(e - sum(y * c for y, c in zip(Y, coords))))
    if known.free_symbols & (set(coords) | uncertain):
        raise DesignError(f"{where}: the model terms are not linear in the declared parameters")
    return Regressor(Y=tuple(Y), theta=tuple(p.theta for p in params), known=known)


@dataclass(frozen=True)
class SubsystemLaw:
    """What :func:`derive` produces for one subsystem.

    Attributes
    ----------
    subsystem : Subsystem
    model_terms : sympy.Expr
        ``inertia * d_required - (dynamics - input)``: what the control law must supply
        besides feedback, the input effort that makes ``flow`` follow ``required``.
    regressor : Regressor
        ``model_terms == Y theta + known``.
    effort_law : sympy.Expr
        The required input effort ``coupling * next_required = Y theta_hat + known
        + local_gain e_i + stabilizing_gain e_{i-1}``.
    next_required : sympy.Expr
        ``effort_law / coupling``: the required value handed to the next subsystem.
    update : tuple of sympy.Expr
        ``s_i = e_i Y_i^T``, the update functions of the P-function per parameter.
    accompanying : sympy.Expr
        ``v_i = inertia e_i^2 / 2 + sum (theta - theta_hat)^2 / (2 k)``.
    prediction : Regressor
        The balance along the *measured* flow, ``inertia * d_flow - (dynamics - input)
        == Y_p theta + known_p``, which equals ``input`` on the true plant: the
        prediction error ``Y_p theta_hat + known_p - input`` of the composite update
        (:mod:`eha_design.controllers.vdc`) vanishes at the true parameters.
    """

    subsystem: Subsystem
    model_terms: sp.Expr
    regressor: Regressor
    effort_law: sp.Expr
    next_required: sp.Expr
    update: tuple[sp.Expr, ...]
    accompanying: sp.Expr
    prediction: Regressor


@dataclass(frozen=True)
class Derivation:
    """Every subsystem's law, plus the definitions of the required velocity and its rate."""

    design: Design
    laws: tuple[SubsystemLaw, ...]
    definitions: dict

    def required_values(self) -> dict[sp.Symbol, sp.Expr]:
        """``{v_er: ..., P_ed: ..., w_ed: ..., i_ed: ..., u_ed: ...}`` in terms of the symbols
        of the previous levels (required values, their rates, states, estimates)."""
        out = {self.design.required_velocity: self.definitions[self.design.required_velocity]}
        for law in self.laws:
            out[law.subsystem.next_required] = law.next_required
        return out


def derive(design: Design) -> Derivation:
    """Regressors, control laws, update functions and accompanying functions of ``design``."""
    laws = []
    subs = design.subsystems
    for k, s in enumerate(subs):
        where = f"{design.source}: subsystem {s.index} ({s.name})"
        model_terms = sp.expand(s.inertia * s.d_required - (s.dynamics - s.input))
        reg = linear_regressor(model_terms, s.parameters, where)
        e = s.error
        e_prev = subs[k - 1].error if k > 0 else sp.Integer(0)
        est = sp.Add(*[y * p.hat for y, p in zip(reg.Y, s.parameters)])
        effort = est + reg.known + s.local_gain * e + s.stabilizing_gain * e_prev
        accompanying = s.inertia * e**2 / 2 + sp.Add(
            *[(p.theta - p.hat) ** 2 / (2 * p.k_sym) for p in s.parameters])
        pred = linear_regressor(sp.expand(s.inertia * s.d_flow - (s.dynamics - s.input)), s.parameters,
                                where + " (prediction)")
        laws.append(SubsystemLaw(
            subsystem=s, model_terms=model_terms, regressor=reg, effort_law=effort,
            next_required=effort / s.coupling, update=tuple(e * y for y in reg.Y),
            accompanying=accompanying, prediction=pred))
    rv = design.required_velocity
    defs = {rv: design.required_velocity_definition,
            subs[0].d_required: time_derivative(design.required_velocity_definition)}
    return Derivation(design=design, laws=tuple(laws), definitions=defs)
