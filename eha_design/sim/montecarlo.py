"""Monte-Carlo campaigns: how often does a controller fail over the plant's spread and the noise?

A campaign runs ``samples`` closed loops of one controller (its gains and nominal model
fixed) on one case. Sample ``i`` draws its true plant from a :class:`Spread` and its sensor
noise seed, both from ``numpy.random.SeedSequence([seed, i])``: a sample is reproducible on
its own (:meth:`Campaign.draw`, then :func:`~eha_design.sim.simulation.simulate_closed_loop`
with that plant as the true one), whatever the chunking or the cluster.

The drawn plant *is* the true plant: a case's own true-plant modification (Case 5's fixed
factors) is not applied on top; the default spread is that modification made a range
(:data:`~eha_design.sim.cases.ROBUST_RANGES`, log-uniform, as the robust tuner draws).

Samples go in chunks (:meth:`Campaign.chunks`) to Dask workers; a worker runs its chunk as
one batch (:func:`~eha_design.sim.batch.simulate_batch`: each run one call of the compiled C
sample loop, or one ``map`` in CasADi's VM without a compiler). Each finished chunk is
written atomically to ``DIR/chunks/chunk_XXXXX.csv`` by the client, so an interrupted
campaign keeps them and a rerun with the same arguments (``DIR/campaign.json``) computes
only what is missing. A sample that diverges, or whose run raises, is a row with status
``diverged`` or ``failed``, never a crash of the campaign; one whose drawn plant breaks the
plant's rules is an ``invalid_plant`` row, left out of the failure probabilities.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

from ..controllers.sensors import SensorProfile
from ..errors import CaseError, EHAInputError, OutputError, ParameterError, parse_input_text, read_input_text
from ..io import atomic_write_text, make_folders, remove_folders
from ..limits import MAX_MC_CHUNK, MAX_MC_SAMPLES
from ..plant.params import PARAMETER_INFO, PARAMETER_NAMES, PlantParams, outside_domain
from .cases import FRICTION_GROUP, ROBUST_RANGES, Case
from .metrics import METRIC_UNITS, compute_metrics
from .simulation import N_SUB_DEFAULT

#: A campaign of fewer run-samples than this runs in CasADi's VM: compiling its loop (once,
#: then from the on-disk cache) would cost more than it saves.
JIT_MIN_SAMPLES = 10000

DISTRIBUTIONS = ("uniform", "loguniform", "normal")
#: Keys a spread file's table may hold, per distribution (besides ``dist`` and ``together``).
_BOUND_KEYS = {"uniform": ({"low", "high"}, {"rel"}),
               "loguniform": ({"low", "high"}, {"factor_low", "factor_high"}),
               "normal": ({"std"}, {"rel_std"})}
_OPTIONAL_KEYS = {"normal": {"mean"}}
#: Columns of the results table besides the parameters and the estimates.
METRIC_COLUMNS = tuple(METRIC_UNITS)
STATUS_FAILED = "failed"
#: A sample whose drawn plant breaks the plant's rules (a normal's tail below 0, a dead zone
#: drawn past ``b_p``): not run, and no failure of the controller's, so out of the probabilities.
STATUS_INVALID = "invalid_plant"
#: z of a two-sided 95 % normal interval (Wilson's score interval of a failure share).
Z95 = 1.959963984540054


class SpreadError(ParameterError):
    """A spread file is malformed (unknown key or parameter, bad bound)."""


# --- the spread ---------------------------------------------------------------------------
@dataclass(frozen=True)
class Distribution:
    """How one plant parameter is drawn.

    ``kind`` ``uniform`` on ``[a, b]``, ``loguniform`` on ``[a, b]`` (``0 < a``), or
    ``normal`` with mean ``a`` and standard deviation ``b``; ``together``: parameters scaled
    by the same factor (drawn / nominal), as the friction forces move together."""

    name: str
    kind: str
    a: float
    b: float
    together: tuple[str, ...] = ()

    def draw(self, rng: np.random.Generator) -> float:
        if self.kind == "uniform":
            return float(rng.uniform(self.a, self.b))
        if self.kind == "loguniform":
            return float(np.exp(rng.uniform(np.log(self.a), np.log(self.b))))
        return float(rng.normal(self.a, self.b))

    def to_dict(self) -> dict[str, Any]:
        keys = ("mean", "std") if self.kind == "normal" else ("low", "high")
        return {"dist": self.kind, keys[0]: self.a, keys[1]: self.b,
                **({"together": list(self.together)} if self.together else {})}


@dataclass(frozen=True)
class Spread:
    """The distributions of the varied plant parameters, drawn in this order."""

    distributions: tuple[Distribution, ...]
    source: str = "<python>"

    @property
    def parameters(self) -> tuple[str, ...]:
        """Every parameter a draw changes (including those moved ``together``)."""
        return tuple(n for d in self.distributions for n in (d.name, *d.together))

    def draw(self, nominal: PlantParams, rng: np.random.Generator) -> dict[str, float]:
        """The drawn values of :attr:`parameters` (not checked: a draw may be unphysical)."""
        out = {}
        for d in self.distributions:
            v = d.draw(rng)
            out[d.name] = v
            factor = v / getattr(nominal, d.name)
            out.update({n: getattr(nominal, n) * factor for n in d.together})
        return out

    def to_dict(self) -> dict[str, Any]:
        return {d.name: d.to_dict() for d in self.distributions}


def default_spread(nominal: PlantParams) -> Spread:
    """The uncertain plant's ranges around ``nominal``: :data:`~eha_design.sim.cases.ROBUST_RANGES`,
    log-uniform, the friction moved as one (what the robust tuner draws)."""
    dists = tuple(Distribution(name, "loguniform", getattr(nominal, name) * lo, getattr(nominal, name) * hi,
                               FRICTION_GROUP[1:] if name == FRICTION_GROUP[0] else ())
                  for name, (lo, hi) in ROBUST_RANGES.items())
    return Spread(dists, "default (Case 5 ranges, log-uniform)")


def _number(source, name: str, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SpreadError(f"{source}: [{name}] {key} = {value!r} is not a finite number")
    return float(value)


def parse_spread(data: Mapping[str, Any], nominal: PlantParams, source: str = "<mapping>") -> Spread:
    """A :class:`Spread` from a spread file's tables (see :func:`load_spread`), checked."""
    if not data:
        raise SpreadError(f"{source}: no parameter to vary (give a table per parameter, e.g. [m_e])")
    dists, seen = [], set()
    for name, table in data.items():
        if name not in PARAMETER_NAMES:
            raise SpreadError(f"{source}: unknown plant parameter {name!r} (known: {', '.join(PARAMETER_NAMES)})")
        if not isinstance(table, dict):
            raise SpreadError(f"{source}: {name} = {table!r} must be a table ([{name}] with dist = ...)")
        kind = table.get("dist", "uniform")
        if kind not in DISTRIBUTIONS:
            raise SpreadError(f"{source}: [{name}] dist = {kind!r} is not one of {', '.join(DISTRIBUTIONS)}")
        absolute, relative = _BOUND_KEYS[kind]
        known = {"dist", "together"} | absolute | relative | _OPTIONAL_KEYS.get(kind, set())
        for key in table:
            if key not in known:
                raise SpreadError(f"{source}: [{name}] unknown key {key!r} for dist {kind!r} "
                                  f"(known: {', '.join(sorted(known))})")
        given = set(table) & (absolute | relative)
        if given not in (absolute, relative):
            raise SpreadError(f"{source}: [{name}] dist {kind!r} needs {' and '.join(sorted(absolute))} "
                              f"or {' and '.join(sorted(relative))} (got {', '.join(sorted(given)) or 'none'})")
        v = {k: _number(source, name, k, table[k]) for k in given | (set(table) & {"mean"})}
        nom = getattr(nominal, name)
        if kind == "normal":
            a = v.get("mean", nom)
            b = v["std"] if "std" in v else v["rel_std"] * abs(nom)
            key, bad = ("std", b < 0) if "std" in v else ("rel_std", v["rel_std"] < 0)
            if bad:
                raise SpreadError(f"{source}: [{name}] {key} = {table[key]!r} must be >= 0")
            # (inside it, the tails may still cross the domain's edge: those draws are invalid plants)
            if "mean" in v and (why := outside_domain(name, a)):
                raise SpreadError(f"{source}: [{name}] mean = {table['mean']!r} {why}")
        else:
            if "rel" in v:
                if not 0 <= v["rel"] <= 1:
                    raise SpreadError(f"{source}: [{name}] rel = {table['rel']!r} must be in [0, 1]")
                a, b = sorted((nom * (1 - v["rel"]), nom * (1 + v["rel"])))
            elif "factor_low" in v:
                for k in ("factor_low", "factor_high"):
                    if v[k] <= 0:
                        raise SpreadError(f"{source}: [{name}] {k} = {table[k]!r} must be positive")
                a, b = nom * v["factor_low"], nom * v["factor_high"]
            else:
                a, b = v["low"], v["high"]
            if not a <= b:
                raise SpreadError(f"{source}: [{name}] low {a!r} is above high {b!r}")
            rule = PARAMETER_INFO[name][0]
            floor_ok = a > 0 if (kind == "loguniform" or rule == "pos") else a >= 0 if rule == "nonneg" else True
            if not floor_ok:
                need = "positive" if (kind == "loguniform" or rule == "pos") else ">= 0"
                raise SpreadError(f"{source}: [{name}] lower bound {a!r} must be {need} "
                                  f"({PARAMETER_INFO[name][2]}" + (", log-uniform)" if kind == "loguniform" else ")"))
        together = table.get("together", [])
        if not (isinstance(together, list) and all(isinstance(t, str) for t in together)):
            raise SpreadError(f"{source}: [{name}] together = {together!r} must be a list of parameter names")
        for t in together:
            if t not in PARAMETER_NAMES:
                raise SpreadError(f"{source}: [{name}] together: unknown plant parameter {t!r}")
        for n in (name, *together):
            if n in seen:
                raise SpreadError(f"{source}: parameter {n!r} is drawn twice (own table or together)")
            seen.add(n)
        if getattr(nominal, name) == 0 and together:
            raise SpreadError(f"{source}: [{name}] together needs a nominal {name} other than 0 (a factor)")
        for t in together:  # scaled by drawn / nominal: the ends (a normal's mean) in t's domain too
            for end in ((a,) if kind == "normal" else (a, b)):
                moved = getattr(nominal, t) * end / nom
                if why := outside_domain(t, moved):
                    raise SpreadError(f"{source}: [{name}] together: {t} = {moved!r} at {name} = {end!r} {why}")
        dists.append(Distribution(name, kind, a, b, tuple(together)))
    return Spread(tuple(dists), str(source))


def load_spread(path: str | Path | None, nominal: PlantParams) -> Spread:
    """The spread of a TOML file (``None``: :func:`default_spread`). One table per parameter::

        [m_e]
        dist = "uniform"      # low/high, or rel = 0.2 (nominal +-20 %)
        low = 40.0
        high = 60.0
        [E_e]
        dist = "loguniform"   # low/high, or factor_low/factor_high (times nominal)
        factor_low = 0.6
        factor_high = 1.6667
        [F_c]
        dist = "normal"       # std, or rel_std (times |nominal|); mean defaults to nominal
        rel_std = 0.1
        together = ["F_s", "K_vis"]   # scaled by the same factor

    :class:`SpreadError` (one line naming file, key and value) on anything else."""
    if path is None:
        return default_spread(nominal)
    path = Path(path)
    text = read_input_text(path, "spread file", SpreadError)
    return parse_spread(parse_input_text(text, path, "spread file", SpreadError), nominal, str(path))


#: The VDC's column of the parameters a sample draws outside the gains' projection bounds
#: (space-separated; empty: none): there its adaptation runs outside the stability proof's
#: premise (:func:`eha_design.controllers.vdc.outside_bounds`).
BOUNDS_COLUMN = "outside_bounds"
#: ... and of the parameters its laws take as exactly known (the design's ``known``, the dead
#: zone it inverts) that a sample draws away from the controller's model
#: (:func:`eha_design.controllers.vdc.differs_from_model`): its cancellations then leave a residue.
EXACT_COLUMN = "model_differs"


# --- the campaign ---------------------------------------------------------------------------
#: Samples drawn when a campaign is made, to see that its spread gives some valid plant.
PROBE_DRAWS = 64


@dataclass(frozen=True)
class Campaign:
    """Everything that decides a campaign's results (sent to the workers; picklable).

    ``gains``: the gain values by name; ``options``: the controller's build options;
    ``chunk``: samples per task (and per batch); ``jit``: run the batch compiled
    (``None``: when the campaign's samples exceed :data:`JIT_MIN_SAMPLES`).
    """

    case: Case
    controller: str
    gains: Mapping[str, float]
    sensors: SensorProfile
    nominal: PlantParams
    spread: Spread
    samples: int
    seed: int = 0
    chunk: int = 8
    options: Mapping[str, Any] = field(default_factory=dict)
    n_sub: int = N_SUB_DEFAULT
    jit: bool | None = None

    def __post_init__(self) -> None:
        for name, value, top in (("samples", self.samples, MAX_MC_SAMPLES), ("chunk", self.chunk, MAX_MC_CHUNK)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= top:
                raise CaseError(f"{name} = {value!r} must be a whole number in [1, {top}] "
                                f"(eha_design.limits.MAX_MC_{name.upper()})")
        if isinstance(self.seed, bool) or not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise CaseError(f"seed = {self.seed!r} must be a whole number >= 0")
        if self.jit is None:
            object.__setattr__(self, "jit", self.samples * (self.case.n_samples + 1) > JIT_MIN_SAMPLES)
        self._check_some_plant_is_valid()

    def _check_some_plant_is_valid(self) -> None:
        """:class:`SpreadError` when none of the first :data:`PROBE_DRAWS` samples draws a plant
        that keeps the plant's rules: such a campaign would run nothing and state 0/0 (seen:
        b_n uniform in [0.6, 0.9] against b_p 0.5, every row invalid_plant)."""
        first = None
        for i in range(min(self.samples, PROBE_DRAWS)):
            try:
                self.nominal.replace(**self.draw(i)[0])
                return
            except ParameterError as exc:
                first = first or exc
        raise SpreadError(f"{self.spread.source}: none of the first {min(self.samples, PROBE_DRAWS)} drawn plants "
                          f"keeps the plant's rules (sample 0: {first}); the spread gives no plant to run")

    def draw(self, i: int) -> tuple[dict[str, float], int]:
        """Sample ``i``'s drawn parameter values and its noise seed."""
        plant_seed, noise_seed = np.random.SeedSequence([int(self.seed), int(i)]).generate_state(2)
        return self.spread.draw(self.nominal, np.random.default_rng(int(plant_seed))), int(noise_seed)

    def chunks(self) -> list[range]:
        """The samples of each chunk, in order."""
        return [range(k, min(k + self.chunk, self.samples)) for k in range(0, self.samples, self.chunk)]

    def identity(self) -> dict[str, Any]:
        """A JSON-ready record of everything that decides the results (``campaign.json``):
        two runs with equal identities compute the same table."""
        digest = hashlib.sha256(self.case.reference.tobytes() + self.case.F_load.tobytes()).hexdigest()[:16]
        return {
            "case": self.case.number, "case_title": self.case.title, "duration_s": self.case.duration,
            "case_digest": digest, "controller": self.controller, "controller_options": dict(self.options),
            "gains": {k: float(v) for k, v in self.gains.items()}, "sensors": self.sensors.to_dict(),
            "nominal_plant": self.nominal.as_dict(), "spread": self.spread.to_dict(),
            "samples": int(self.samples), "seed": int(self.seed), "chunk": int(self.chunk),
            "n_sub": int(self.n_sub), "jit": bool(self.jit),
        }


_CONTROLLERS: dict = {}


def _worker_controller(campaign: Campaign):
    """The campaign's controller, built once per worker process (its derivation takes seconds)."""
    from ..controllers import get_controller

    key = (campaign.controller, repr(sorted(campaign.options.items())), repr(campaign.sensors.to_dict()))
    if key not in _CONTROLLERS:
        _CONTROLLERS[key] = get_controller(campaign.controller, sensors=campaign.sensors, **campaign.options)
    return _CONTROLLERS[key]


def _metric_row(traj, case: Case, name: str, plant: PlantParams) -> dict[str, Any]:
    m = compute_metrics(traj, case, name, plant)
    row = {k: getattr(m, k) for k in METRIC_COLUMNS}
    row.update({f"est_{k}": v for k, v in m.estimates.items()})
    row.update(status=m.status, message="" if m.status == "ok" else m.message)
    return row


def _failed(exc: BaseException) -> dict[str, Any]:
    return {k: None for k in METRIC_COLUMNS} | {"status": STATUS_FAILED,
                                                "message": f"{type(exc).__name__}: {exc}".splitlines()[0]}


def run_chunk(campaign: Campaign, k: int) -> tuple[list[dict[str, Any]], float]:
    """The rows of chunk ``k`` (runs on a worker) and the worker's CPU time for them [s]: one
    batch of closed loops; a sample whose drawn plant breaks the plant's rules is an
    ``invalid_plant`` row (not run), one whose run raises a ``failed`` row. (CPU time beside
    wall time: on a shared machine the wall time measures the neighbours too.)"""
    cpu0 = time.process_time()
    return _chunk_rows(campaign, k), time.process_time() - cpu0


def _chunk_rows(campaign: Campaign, k: int) -> list[dict[str, Any]]:
    from ..controllers.vdc import differs_from_model, exact_parameters, outside_bounds
    from .batch import simulate_batch
    from .simulation import simulate_closed_loop

    ctrl = _worker_controller(campaign)
    gains = [campaign.gains[n] for n in ctrl.gain_names]
    rows, runs = [], []
    for i in campaign.chunks()[k]:
        values, noise_seed = campaign.draw(i)
        row = {"sample": i, "noise_seed": noise_seed, **values}
        rows.append(row)
        try:
            plant = campaign.nominal.replace(**values, source=f"{campaign.nominal.source} sample {i}")
        except ParameterError as exc:  # a normal's tail below 0, b_n drawn above b_p, ...
            row.update(_failed(exc), status=STATUS_INVALID)
            continue
        try:
            if campaign.controller == "vdc":  # draws outside the proof's premises
                design = campaign.options.get("design")
                row[BOUNDS_COLUMN] = " ".join(n for n, *_ in outside_bounds(campaign.gains, plant, design))
                row[EXACT_COLUMN] = " ".join(differs_from_model(campaign.nominal, plant, exact_parameters(
                    design, campaign.options.get("dead_zone_compensation", True))))
            runs.append((row, plant))
        except EHAInputError as exc:
            row.update(_failed(exc))
    if runs:
        try:
            trajs = simulate_batch(ctrl, [p for _, p in runs], campaign.case, gains, campaign.nominal,
                                   [r["noise_seed"] for r, _ in runs], campaign.n_sub, campaign.sensors,
                                   campaign.jit, size=campaign.chunk, readings=False, logs="final")
        except Exception:  # one run's exception must not take the others: run them one by one
            trajs = None
        case = campaign.case
        for b, (row, plant) in enumerate(runs):
            try:
                traj = trajs[b] if trajs is not None else simulate_closed_loop(
                    ctrl, plant, _without_true_plant(case), gains, plant_nominal=campaign.nominal,
                    n_sub=campaign.n_sub, sensors=campaign.sensors, seed=row["noise_seed"], jit=campaign.jit)
                row.update(_metric_row(traj, case, campaign.controller, plant))
            except Exception as exc:
                row.update(_failed(exc))
    return rows


def _without_true_plant(case: Case) -> Case:
    """``case`` whose true plant is the one given (a campaign draws it)."""
    import dataclasses

    return dataclasses.replace(case, true_plant_factors={})


# --- the table ------------------------------------------------------------------------------
def columns(campaign: Campaign, rows: Sequence[Mapping[str, Any]] = ()) -> list[str]:
    """The results table's columns: sample, noise seed, the drawn parameters, the metrics,
    the final estimates the rows have, status and message."""
    est = sorted({k for r in rows for k in r if k.startswith("est_")})
    bounds = [BOUNDS_COLUMN, EXACT_COLUMN] if campaign.controller == "vdc" else []
    return ["sample", "noise_seed", *campaign.spread.parameters, *bounds, *METRIC_COLUMNS, *est, "status", "message"]


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # round-trips exactly
    return str(v)


def table_text(cols: Sequence[str], rows: Sequence[Mapping[str, Any]]) -> str:
    """CSV text of ``rows`` (empty cells for missing values; floats exact)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    return buf.getvalue()


def read_table(path: Path) -> list[dict[str, Any]]:
    """Rows of a table written by :func:`table_text` (numbers back as int/float, empty as None)."""
    with open(path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    out = []
    for r in rows:
        row: dict[str, Any] = {}
        for k, v in r.items():
            if k in ("status", "message", BOUNDS_COLUMN, EXACT_COLUMN):
                row[k] = v
            elif k in ("sample", "noise_seed"):
                row[k] = int(v)
            else:
                row[k] = float(v) if v != "" else None
        out.append(row)
    return out


def chunk_path(out: Path, k: int) -> Path:
    return Path(out) / "chunks" / f"chunk_{k:05d}.csv"


def _finished_chunk(campaign: Campaign, out: Path, k: int) -> list[dict[str, Any]] | None:
    """Chunk ``k``'s rows from disk, or ``None`` when it is missing or not this chunk's."""
    path = chunk_path(out, k)
    if not path.is_file():
        return None
    try:
        rows = read_table(path)
    except (OSError, ValueError, csv.Error, UnicodeDecodeError):
        return None
    if [r.get("sample") for r in rows] != list(campaign.chunks()[k]):
        return None
    return rows


# --- running -----------------------------------------------------------------------------
def check_campaign_folder(campaign: Campaign, out: Path) -> bool:
    """Whether ``out`` already holds this campaign (``campaign.json`` equal); :class:`OutputError`
    when it holds another one, naming the first argument that differs, or, without a
    ``campaign.json``, anything at all (an unrelated folder). Writes nothing."""
    path = Path(out) / "campaign.json"
    if not path.exists():
        # Without the record, anything in the folder is someone else's: not ours to mix in
        # (an empty chunks/ aside, as an interrupted first run may leave it).
        chunks = Path(out) / "chunks"
        if chunks.is_dir() and any(chunks.iterdir()):
            raise OutputError(f"{out}: holds chunks/ but no campaign.json; give another --out or remove it")
        other = sorted(p.name for p in Path(out).iterdir() if p != chunks or not p.is_dir()) \
            if Path(out).is_dir() else []
        if other:
            more = f" and {len(other) - 1} more" if len(other) > 1 else ""
            raise OutputError(f"{out}: not empty ({other[0]!r}{more}) and not an earlier campaign "
                              "(no campaign.json); give an empty or new --out")
        return False
    try:
        old = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise OutputError(f"{path}: not a campaign record ({exc}); give another --out") from None
    if not isinstance(old, dict):
        raise OutputError(f"{path}: not a campaign record (a JSON {type(old).__name__}); give another --out")
    new = json.loads(json.dumps(campaign.identity()))
    if old != new:
        key = next((k for k in new if old.get(k) != new[k]), next(iter(set(old) - set(new)), "?"))
        raise OutputError(f"{out}: holds a campaign with other arguments ({key}: {_short(old.get(key))} "
                          f"there, {_short(new.get(key))} now); give another --out or remove it")
    return True


def _short(v) -> str:
    text = json.dumps(v)
    return text if len(text) <= 60 else text[:57] + "..."


@dataclass
class CampaignResult:
    rows: list[dict[str, Any]]
    columns: list[str]
    computed: int  # samples run by this call (the rest came from finished chunks)
    elapsed_s: float
    cpu_s: float = 0.0  # the workers' CPU time for them (their controller build and compile included)

    @property
    def runs_per_s(self) -> float:
        return self.computed / self.elapsed_s if self.elapsed_s > 0 else float("nan")


def run_campaign(campaign: Campaign, out: str | Path, client=None,
                 progress: Callable[[str], None] | None = None) -> CampaignResult:
    """Run ``campaign`` into ``out`` (``campaign.json``, ``chunks/``): the chunks not finished
    yet, on the Dask ``client`` (``None``: in this process, one after the other).

    Each finished chunk is written atomically as it arrives; ``progress`` receives one line
    per finished chunk. Interrupted (Ctrl-C), the finished chunks stay and no partial file
    is left; run again to complete. Returns the rows of every sample, in order."""
    out = Path(out)
    resumed = check_campaign_folder(campaign, out)
    created = make_folders(out)
    atomic_write_text(out / "campaign.json", json.dumps(campaign.identity(), indent=2) + "\n")
    try:
        return _run_pending(campaign, out, client, progress)
    except BaseException:
        # Interrupted before a chunk was kept, a new campaign leaves nothing: its record alone
        # (it did) keeps no result, yet made the folder refuse other arguments.
        if not resumed and not any(chunk_path(out, k).exists() for k in range(len(campaign.chunks()))):
            (out / "campaign.json").unlink(missing_ok=True)
            remove_folders([*created, out / "chunks"])  # (a folder not there, or not empty, stays)
        raise


def _run_pending(campaign: Campaign, out: Path, client, progress) -> CampaignResult:
    """:func:`run_campaign`'s work, its record written: the chunks not finished yet."""
    chunks = campaign.chunks()
    done = {k: rows for k in range(len(chunks)) if (rows := _finished_chunk(campaign, out, k)) is not None}
    pending = [k for k in range(len(chunks)) if k not in done]
    n_done = sum(len(r) for r in done.values())
    if progress and done:
        progress(f"{len(done)} of {len(chunks)} chunks already finished in {out / 'chunks'}; "
                 f"running {len(pending)}")
    t0, computed, cpu = time.perf_counter(), 0, 0.0

    def finished(k: int, result: tuple[list[dict[str, Any]], float]) -> None:
        nonlocal n_done, computed, cpu
        rows, cpu_k = result
        cpu += cpu_k
        atomic_write_text(chunk_path(out, k), table_text(columns(campaign, rows), rows))
        done[k] = rows
        n_done += len(rows)
        computed += len(rows)
        if progress:
            rows_all = [r for rs in done.values() for r in rs]
            bad = sum(r["status"] not in ("ok", STATUS_INVALID) for r in rows_all)
            failed = sum(r["status"] in ("diverged", STATUS_FAILED) for r in rows_all)
            invalid = sum(r["status"] == STATUS_INVALID for r in rows_all)
            rate = computed / (time.perf_counter() - t0)
            progress(f"chunk {k + 1}/{len(chunks)}: {n_done}/{campaign.samples} runs, {rate:.2f} runs/s "
                     f"({computed / cpu:.2f} per worker CPU-second), {bad} not ok ({failed} diverged or failed)"
                     + (f", {invalid} invalid plants" if invalid else ""))

    if client is None:
        for k in pending:
            finished(k, run_chunk(campaign, k))
    elif pending:
        from distributed import as_completed

        shared = client.scatter(campaign, broadcast=True)
        futures = {client.submit(run_chunk, shared, k, pure=False, key=f"mc-chunk-{k}-{time.time_ns()}"): k
                   for k in pending}
        try:
            for fut in as_completed(futures):
                finished(futures[fut], fut.result())
        finally:
            client.cancel(list(futures))
    rows = [r for k in range(len(chunks)) for r in done[k]]
    return CampaignResult(rows, columns(campaign, rows), computed, time.perf_counter() - t0, cpu)


@contextmanager
def dask_client(scheduler: str | None = None, workers: int = 2) -> Iterator[Any]:
    """A Dask client: to the scheduler at ``scheduler``, or to a ``LocalCluster`` of
    ``workers`` single-threaded processes (one closed-loop batch per core), closed on exit."""
    import logging
    import shutil
    import tempfile

    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError, ValueError) as exc:
            raise OutputError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    import dask

    # The workers' statistical profiler samples every thread every 10 ms: measured, 15 % more
    # CPU per run (0.49 s against 0.42 s of a Case 1 VDC run); nobody reads it here.
    # The workers' scratch space (lock files, spills) in a private folder removed on exit,
    # finished or interrupted, instead of Dask's shared $TMPDIR/dask-scratch-space.
    scratch = tempfile.mkdtemp(prefix="eha_design_dask_")
    cluster = None
    try:
        # A terminal's Ctrl-C goes to the whole process group: the workers died of it
        # mid-import with a traceback each (seen), instead of being closed by this process.
        # Started while this process ignores SIGINT, they ignore it for good (an ignored
        # signal stays ignored through exec; a blocked one does not: CPython unblocks it).
        # This process then misses a Ctrl-C meanwhile; a watcher process catches it for it.
        with _ctrl_c_ignored(), dask.config.set({"distributed.worker.profile.enabled": False,
                                                 "temporary-directory": scratch}):
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                   dashboard_address="127.0.0.1:0",  # a free port: no clash with other clusters
                                   # Only CRITICAL: what goes wrong in a campaign comes back through
                                   # its futures (raised here, or a sample's row); what Dask logged at
                                   # ERROR here was its own shutdown (seen once: a worker's heartbeat
                                   # to the closing scheduler, a traceback after a Ctrl-C under load).
                                   silence_logs=logging.CRITICAL, local_directory=scratch)
        with Client(cluster) as client:
            yield client
    finally:
        if cluster is not None:
            cluster.close()
        shutil.rmtree(scratch, ignore_errors=True)


#: The interrupt watcher (:func:`_ctrl_c_ignored`): in the caller's process group, with
#: SIGINT and SIGTERM blocked (a blocked signal stays pending, an ignored one is discarded), it
#: waits for its stdin to close (the caller done, or dead) and exits 1 if one is pending, else 0.
_WATCHER = """
import os, signal
stop = {signal.SIGINT, signal.SIGTERM}
signal.pthread_sigmask(signal.SIG_BLOCK, stop)
while os.read(0, 1):
    pass
os._exit(1 if stop & signal.sigpending() else 0)
"""


@contextmanager
def _ctrl_c_ignored() -> Iterator[None]:
    """SIGINT ignored by this process (and by the processes it starts meanwhile); a Ctrl-C
    to the process group meanwhile is raised as KeyboardInterrupt once the block has run.

    Ignored, this process never sees that Ctrl-C: a watcher process in the same group,
    started before, records it. Any exit of the watcher but its clean 0 (killed by a SIGINT
    before its mask was set, say) counts as an interrupt. A SIGINT sent to this process
    alone (``kill -INT PID``) in the block reaches neither and is still lost; SIGTERM is not
    ignored and stops it as ever."""
    import signal
    import subprocess
    import sys
    import threading

    from ..errors import note_interrupt

    if threading.current_thread() is not threading.main_thread():  # only the main thread may set it
        yield
        return
    watcher = subprocess.Popen([sys.executable, "-I", "-S", "-c", _WATCHER], stdin=subprocess.PIPE,
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)  # from here on, this process sees a Ctrl-C itself
        watcher.stdin.close()
        hit = watcher.wait() != 0
    finally:  # (interrupted or failed: the watcher must not outlive the block)
        if watcher.poll() is None:
            watcher.kill()
            watcher.wait()
        if not watcher.stdin.closed:
            watcher.stdin.close()
    if hit:
        note_interrupt()
        raise KeyboardInterrupt


# --- summary --------------------------------------------------------------------------------
def wilson_interval(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson's score interval of a share ``k/n`` (95 % by default); ``(0, 1)`` for ``n = 0``."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    # at k = 0 (k = n) the bound is 0 (1) exactly; the formula leaves a rounding residue
    return (0.0 if k == 0 else max(0.0, centre - half)), (1.0 if k == n else min(1.0, centre + half))


def summarise(campaign: Campaign, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """``summary.json``: counts per status, 5/50/95 % quantiles of the RMS and peak error over
    the runs that have them, the failure probability (share not ``ok``) and the divergence
    probability (``diverged`` or ``failed``) with Wilson 95 % intervals, and the worst sample
    (the first diverged or failed one, else the largest RMS error) with its parameters.

    The shares are of the samples whose drawn plant is valid: an ``invalid_plant`` row says
    nothing of the controller (``invalid_plants`` counts them, of all samples)."""
    n_all = len(rows)
    valid = [r for r in rows if r["status"] != STATUS_INVALID]
    n = len(valid)
    counts = {s: sum(r["status"] == s for r in rows) for s in sorted({r["status"] for r in rows})}
    measured = [r for r in rows if r.get("rms_error_m") is not None]

    def quantiles(key: str) -> dict[str, float] | None:
        v = np.array([r[key] for r in measured], dtype=float)
        if not v.size:
            return None
        return {"q05": float(np.quantile(v, 0.05)), "q50": float(np.quantile(v, 0.5)),
                "q95": float(np.quantile(v, 0.95)), "max": float(v.max())}

    def share(k: int) -> dict[str, Any]:
        lo, hi = wilson_interval(k, n)
        return {"count": k, "of": n, "p": k / n if n else None, "wilson95": [lo, hi]}

    broken = [r for r in valid if r["status"] in ("diverged", STATUS_FAILED)]
    worst = broken[0] if broken else max(measured, key=lambda r: r["rms_error_m"], default=None)
    return {
        "samples": n_all,
        "plant": campaign.nominal.source,  # (the campaign's record holds its values, not its name)
        "status_counts": counts,
        "invalid_plants": {"count": n_all - n, "of": n_all},
        "rms_error_m": quantiles("rms_error_m"),
        "max_abs_error_m": quantiles("max_abs_error_m"),
        "failure_probability": share(sum(r["status"] != "ok" for r in valid)),
        "divergence_probability": share(len(broken)),
        **({"outside_projection_bounds": share(sum(bool(r.get(BOUNDS_COLUMN)) for r in valid)),
            "exact_parameters_differ": share(sum(bool(r.get(EXACT_COLUMN)) for r in valid))}
           if campaign.controller == "vdc" else {}),
        "worst_sample": None if worst is None else {
            "sample": worst["sample"], "noise_seed": worst["noise_seed"], "status": worst["status"],
            "rms_error_m": worst.get("rms_error_m"), "message": worst.get("message", ""),
            "parameters": {p: worst[p] for p in campaign.spread.parameters}},
        "campaign": campaign.identity(),
    }
