"""Gain tuning with CasADi and IPOPT: exact gradients through the sampled-data simulation.

The decision variables are ``log10`` of a controller's positive gains (a gain spanning
decades is then as easy to move as one near 1). The objective is the tracking error
over each case's metric window, normalised by the case's reference amplitude so that no
case dominates, plus a small control-effort term, averaged over cases and plants.
Constraints keep the peaks within the limits: ``|i_e| <= i_max`` and ``|P_e| <= P_max``
over the whole (optimised) horizon, through one log-sum-exp smooth maximum of all peak
ratios, an *upper* bound of the true peak (so a satisfied constraint is satisfied for the
true peak too). ``|u_e| <= u_max`` holds by construction: every controller saturates its
command at the bus voltage.

Robustness of the tuner itself:

* While optimising, the plant is the smooth surrogate of :func:`eha_design.plant.model.plant_rhs`
  (rounded ``|v|``, dead zone and saturation); the result is validated on the exact plant.
* A diverging trial (NaN or inf) makes IPOPT cut its step back; the start is chosen
  among a few scalings of the starting gains as the best finite, feasible one; the
  horizon can be continued from short to long (``short_horizon``, then ``horizon``).
* Horizons are short by default (0.6 s of every case: the start-up, the metric window
  from 0.2 s and a velocity reversal). Measured on VDC: over 1 s horizons the exact
  gradient through the stick-slip friction becomes so large and erratic that IPOPT's
  line search fails from the very first iterations (25 iterations, no progress), while
  0.6 s horizons improve steadily; the validation runs the full cases.
* Robust tuning (``robust > 0``) is continued from the nominal plant: the stages on the
  nominal plant alone first (the nominal recipe's whole budget), then :data:`ROBUST_SHARE`
  of that budget more with the plant samples added. From the starting gains directly, the
  samples' chatter made the start infeasible (limit violation 14.6) and IPOPT ended in a
  chattering region (``--robust 3``, VDC, typical: Case 5 19.6 um, chattering; exit 1).
* Robust tuning runs each plant sample as its own mapped simulation.
  Exact-derivative VDC on mismatched plants chatters and its sensitivities explode (start
  gradients up to 1e37 per decade, measured on cases 1-4 x 3 samples): the tuner reports a
  start gradient above :data:`STEEP_GRADIENT`; filter-mode VDC has gradients of order 1
  there and tunes well (``eha-design bench tune``).
* IPOPT's calls go to :class:`eha_design.tuning.oracle.NLPOracle`: each point's simulations
  run once for the cost and the constraint, and once (a two-direction reverse sweep) for
  both gradients, with CasADi's own numbers to the bit.
* The result is validated by :func:`eha_design.sim.simulation.simulate_closed_loop` on the
  exact plant; a diverged or limit-violating validation is reported as ``infeasible`` and
  no gains are returned.

Everything is seeded: the robust plant samples come from ``numpy.random.default_rng(seed)``
and IPOPT is deterministic, so the same configuration gives the same gains.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import casadi as ca
import numpy as np

# ROBUST_RANGES: the relative ranges of the robust plant samples (log-uniform), stated with
# Case 5 whose uncertainty they are; "F_c" moves the whole FRICTION_GROUP by one factor.
from ..sim.cases import CASE_NUMBERS, FRICTION_GROUP, ROBUST_RANGES, Case, get_case
from ..controllers.base import SampledController
from ..controllers import get_controller, starting_gains
from ..errors import CaseError, GainsError, interrupted
from ..controllers.gains import ESTIMATOR_GAINS, GainSet, gain_spec, is_flat_share
from ..limits import MAX_NOISE_SEEDS, MAX_ROBUST, MAX_TUNE_ITER
from ..plant.params import PlantParams, check_plant
from ..sim.metrics import AT_LIMIT_FLAG, HF_CUTOFF_HZ, HF_FLAG, RunMetrics, compute_metrics
from ..numeric.cache import FLAGS, compiled_chunk
from .oracle import NLPOracle
from .defaults import (CASES, CURRENT_WEIGHT, DU_REF, FLAT_RATES, HF_MAX, HF_WEIGHT, INCREMENT_WEIGHT,
                       TUNE_ADAPTATION, TUNE_FILTER)
from ..controllers.sensors import load_sensors, noise_inputs
from ..sim.simulation import closed_loop_step_function, compiled_loop_step, initial_loop_state, simulate_closed_loop

#: Sharpness of the log-sum-exp peak: it over-estimates the peak by at most log(N)/BETA.
LSE_BETA = 200.0
#: Floor of the normalised mean-square error inside the log (1e-16: 2 nm on 20 mm).
TRACK_FLOOR = 1e-16
#: A trial whose error exceeds this fraction of the amplitude, or whose current or
#: pressure exceeds this multiple of its limit, counts as diverged.
ENVELOPE_ERROR = 0.5
ENVELOPE_LIMIT = 3.0
#: Constraint violation accepted as feasible (the smooth peaks are upper bounds already).
FEAS_TOL = 1e-6
#: IPOPT's initial quasi-Newton curvature (objective units per decade squared), at least;
#: raised where the start's gradient is steeper so that IPOPT's first step is at most
#: :data:`FIRST_STEP` decades (a gradient of 1e4 per decade, as on some mismatched plants,
#: would otherwise jump to the box corner). Measured: at 0.1 decade the nominal VDC
#: tuning (start gradient 56) ended at cost -8.81 instead of -9.1; 1 decade leaves every
#: start gradient below 100 as it was.
LBFGS_INIT = 100.0
FIRST_STEP = 1.0
#: A start gradient above this (per decade of a gain) is reported: measured on exact-mode VDC
#: with robust plant samples, up to 1e37 (sensitivities growing exponentially along a
#: chattering trajectory), against 0.6-2.4 for every (case, plant) in filter mode.
STEEP_GRADIENT = 1e6
#: How often a stage restarts IPOPT after a non-finite gradient.
RESTARTS = 2
#: The chatter term: the mean square of the command's part above :data:`HF_CUTOFF_HZ`,
#: against the RMS above which :mod:`eha_design.sim.metrics` flags a run as chattering
#: (``HF_FLAG`` u_max), so a run at the flag costs ``hf_weight``. The part above the cutoff
#: is ``u`` minus its centred moving average over one period of the cutoff: zero phase,
#: smooth, and a plain sum of shifted copies (an FFT of 6000-sample runs is not in the
#: graph). Its RMS is 1.1-1.2x the periodogram's on the shipped VDC's Case 5.
#: Smooth at-limit share: a logistic of ``(|u| - (1 - AT_LIMIT_BAND) u_max) / (AT_LIMIT_WIDTH u_max)``,
#: about 1/2 at 98 % of the bus voltage and > 0.98 at the limit, where the saturated command sits.
AT_LIMIT_BAND = 0.02
AT_LIMIT_WIDTH = 0.005
#: Noise seeds of the tuning runs and of the validation (disjoint, and neither is the
#: seed 0 that ``simulate`` and ``report`` use by default).
TUNE_SEED_BASE = 1000
VALIDATION_SEED_BASE = 2000
#: ``mapaccum``'s nesting for the tuner's loops: -1 unrolls them completely. By default
#: (base 10) a loop is a tower of nested loops, and every level copies the whole trajectory
#: in and out (memcpy was ~18 % of a gradient's profile). Measured, the two gradients at the
#: start of the default VDC tuning, calls alternating in one process: base 10 3.18 s, 100
#: 2.70 s, -1 2.54 s, bit-equal; on one full 4 s case 5.0 s against 2.4 s (base 100 took
#: 90 s to build there). The price is memory: 685 MB against 602 MB at the default horizon.
UNROLL_BASE = -1
#: Samples per compiled chunk of the tuner's loops (a horizon of a multiple of it runs as a
#: loop of chunks, each a C function with its derivatives; else sample by sample). Measured
#: at the start of the default VDC tuning, calls alternating in one process, bit-equal: 10
#: samples 0.21 / 1.37 s (values / gradients) against 0.27 / 1.61 s sample by sample, and
#: the gradients built in 4.7 s against 6.1 s; 40 samples gained no more.
TUNE_CHUNK = 10
#: Threads of the map that runs a case's runs side by side (the machine's cores).
THREADS = 2
#: The rows of the loop's state that the tuning scores: x_e, P_e and i_e.
SCORED_ROWS = (0, 2, 4)
#: The loop step's inputs the tuning differentiates through: the state (it carries the
#: sensitivities from sample to sample) and the gains. The reference, loads, noise and the
#: plants' parameters are data: declared so (CasADi's ``is_diff_in``), the step's reverse
#: computes no adjoints for them. Measured at the default VDC tuning, calls alternating in one
#: process: the step's two-direction adjoint 9212 -> 7145 instructions, a gradient 0.405 ->
#: 0.341 s (--robust 3: 1.66 -> 1.49 s, its first build 5.6 -> 4.1 s), the gradients the same
#: to the bit.
DIFFERENTIABLE_INPUTS = ("z", "g")
#: Scalings of the starting gains tried for a feasible start (log10 offsets).
START_OFFSETS = (0.0, -0.3, 0.3, -0.6)


#: The budget of robust tuning's last stage (the plant samples added), as a share of the
#: iterations on the nominal plant before it. Measured (VDC, typical, ``--robust 3``, from the
#: shipped gains): 10 iterations with the samples moved every validated figure by under
#: 3.3 % (held-out plants: Case 5 5.05 -> 5.08 um); 30 moved Case 3 from 13.7 to 18.1 um.
ROBUST_SHARE = 1 / 3


def sample_plants(nominal: PlantParams, n: int, seed: int = 0) -> list[PlantParams]:
    """``n`` plants drawn log-uniformly within :data:`ROBUST_RANGES` of ``nominal``."""
    if n < 0:
        raise CaseError(f"robust = {n} must be >= 0")
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        f = {name: float(np.exp(rng.uniform(np.log(lo), np.log(hi)))) for name, (lo, hi) in ROBUST_RANGES.items()}
        changes = {name: getattr(nominal, name) * v for name, v in f.items() if name != "F_c"}
        changes.update({n_: getattr(nominal, n_) * f["F_c"] for n_ in FRICTION_GROUP})
        out.append(nominal.replace(**changes, source=f"{nominal.source} robust sample {k + 1} (seed {seed})"))
    return out


@dataclass(frozen=True)
class TuningConfig:
    """What to tune, on what, with what budget.

    Attributes
    ----------
    controller : str
        ``"vdc"``, ``"pid"`` or ``"rsmc"``.
    cases : tuple of int or None
        Cases of :func:`eha_design.sim.cases.get_case` in the objective (``None``: the
        controller's default, :data:`eha_design.tuning.defaults.CASES`).
    robust : int
        Number of extra plant samples around the nominal one (:func:`sample_plants`),
        added in a last stage of :data:`ROBUST_SHARE` times ``max_iter`` iterations.
    seed : int
        Seed of the plant samples.
    max_iter : int
        IPOPT iterations in all on the nominal plant (split between the horizon stages).
    short_horizon : float
        Horizon of the first stage [s]; ``0`` skips it.
    horizon : float or None
        Horizon of the final stage [s] (each case cut to it; ``None``: the full cases).
        The validation always runs the full cases.
    derivatives : str
        VDC's ``derivatives`` option (ignored by the baselines).
    observer : str or None
        ``"model"``: the controller reads the model observer's estimates
        (:mod:`eha_design.controllers.model_observer`), its gain designed for the nominal plant
        and the sensors and held while the rest is tuned.
    flat_rates : float or None
        VDC, filter mode: the share of the flat trajectory's rates its command filters are fed
        (:func:`eha_design.controllers.vdc.vdc_controller`; ``None``: the default,
        :data:`eha_design.tuning.defaults.FLAT_RATES`; 0 in exact mode).
    tune_filter : bool or None
        VDC: also tune the command-filter bandwidth ``omega_f`` (``None``: the controller's
        default, :data:`eha_design.tuning.defaults.TUNE_FILTER`).
    tune_adaptation : bool or None
        VDC: also tune one common log-scale of all adaptation gains ``k_*`` (``None``: the
        controller's default, :data:`eha_design.tuning.defaults.TUNE_ADAPTATION`).
    tune_shares : bool
        VDC, filter mode: also tune the rate shares ``sigma_<subsystem>`` in (0, 1] (off: they
        keep their start, the starting-gain rule's; measured in ``tests/measure_rate_shares.py``:
        tuned with the rest they land by their start, and neither start beat the rule's held).
    effort_weight : float
        Weight of ``mean((u/u_max)^2)`` against ``log10`` of the normalised mean-square
        tracking error (one unit = a tenfold error).
    decades : float
        Each log10 gain may move this far from its start.
    n_sub : int
        RK4 sub-steps per sample while optimising (5: h = 2e-5 s, inside RK4's stability
        region for the stiffest mode; the validation uses the simulation default).
    jit : bool
        Compile the loop with the C compiler (much faster; falls back when unavailable).
    sensors : str
        Sensor profile of every tuning and validation run (:func:`eha_design.controllers.sensors.load_sensors`:
        a built-in name or a file); the controller is built for it (with the estimators it needs).
    noise_seeds : int
        Noise realisations per (case, plant) while optimising (seeds ``TUNE_SEED_BASE + k``).
    composite_in_loop : bool
        VDC: optimise the loop with the composite update on, as it is validated; by default it
        is held off while optimising (:data:`UNTUNED_OFF`). Its gains are not tuned either way.
    increment_weight : float
        Weight of ``mean((du / DU_REF)^2)``, the voltage's sample-to-sample increments
        against :data:`DU_REF` (one unit = a tenfold tracking error).
    current_weight : float
        Weight of the window's ``mean((i_e/i_max)^2)``, the copper loss (one unit = a
        tenfold tracking error).
    hf_weight : float
        Weight of the chatter term, the mean square of the command above the chatter cutoff
        over its flag level (:func:`hf_mean_square`; a run at the flag costs ``hf_weight``).
    hf_max : float or None
        Largest RMS of the command above the chatter cutoff, as a fraction of the level
        flagged as chattering (a constraint on :func:`hf_mean_square`, each run; 0: no
        constraint; ``None``: the controller's default, :data:`eha_design.tuning.defaults.HF_MAX`,
        none for a controller it does not name). The surrogate reads 1.1-1.2x the periodogram
        of the flag, which leaves 1.0 a margin for fresh noise seeds and plants.
    at_limit_max : float
        Largest fraction of the metric window the command may spend at the bus voltage
        (a smooth surrogate, :func:`_at_limit_share`, is constrained). Default: the share
        above which :mod:`eha_design.sim.metrics` flags a run (Case 3's random load needs the
        limit 1-2 % of the time with any gains tried, so a tighter bound on every case is
        infeasible; the increment penalty keeps the smooth cases well below it).
    min_damping : float
        A floor on the damping ratio of the loop's least damped mode (0: none): a constraint,
        from the loop linearised as :func:`eha_design.analysis.modes.closed_loop_modes` does
        on the nominal plant, differentiated through its eigenvalue
        (:func:`~eha_design.analysis.modes.damping_sensitivity`). A lightly damped loop mode is
        where a load makes the loop ring (the VDC shipped before the flat rates: 79 Hz, 0.34,
        Case 3's current; the shipped one: 74 Hz, 0.57).
    validation_seeds : int
        Fresh noise seeds of the validation on the nominal plant (``VALIDATION_SEED_BASE + k``).
    validation_plants : int
        Fresh plant samples (drawn with ``seed + 1``) of the held-out validation.
    max_time : float
        Wall-clock budget of IPOPT per stage [s] (IPOPT's ``max_wall_time``); a safety
        net only: a run stopped by it depends on the machine's speed, one stopped by
        ``max_iter`` does not.
    """

    controller: str = "vdc"
    cases: tuple[int, ...] | None = None
    robust: int = 0
    seed: int = 0
    max_iter: int = 30
    short_horizon: float = 0.0
    horizon: float | None = 0.6
    derivatives: str = "filter"
    flat_rates: float | None = None
    observer: str | None = None
    tune_filter: bool | None = None
    tune_adaptation: bool | None = None
    tune_shares: bool = False
    effort_weight: float = 0.1
    decades: float = 2.0
    n_sub: int = 5
    jit: bool = True
    max_time: float = 3600.0
    sensors: str = "typical"
    noise_seeds: int = 2
    composite_in_loop: bool = False
    increment_weight: float = INCREMENT_WEIGHT
    current_weight: float = CURRENT_WEIGHT
    hf_weight: float = HF_WEIGHT
    hf_max: float | None = None
    at_limit_max: float = AT_LIMIT_FLAG
    validation_seeds: int = 2
    validation_plants: int = 2
    min_damping: float = 0.0

    def __post_init__(self) -> None:
        if self.cases is None:
            object.__setattr__(self, "cases", CASES.get(self.controller, CASES["vdc"]))
        if self.tune_adaptation is None:
            object.__setattr__(self, "tune_adaptation", TUNE_ADAPTATION.get(self.controller, False))
        if self.tune_filter is None:
            object.__setattr__(self, "tune_filter", TUNE_FILTER.get(self.controller, False))
        if self.hf_max is None:
            object.__setattr__(self, "hf_max", HF_MAX.get(self.controller))
        if self.flat_rates is None:
            object.__setattr__(self, "flat_rates", FLAT_RATES.get(self.controller, 0.0)
                               if self.derivatives == "filter" else 0.0)
        v = self.flat_rates
        if not is_flat_share(v):
            raise CaseError(f"flat_rates = {v!r} must be a share in [0, 1]")
        if self.tune_shares and self.controller == "vdc" and self.derivatives != "filter":
            raise CaseError("tune_shares needs derivatives = 'filter' (exact rates take no share)")
        if v and (self.controller != "vdc" or self.derivatives != "filter"):
            raise CaseError(f"flat_rates = {v!r}: only the VDC in filter mode has command filters to feed")
        object.__setattr__(self, "flat_rates", float(v))
        known = ", ".join(map(str, CASE_NUMBERS))
        try:  # a sequence of case numbers, not a string ("12" was cases 1 and 2) nor a mapping
            if isinstance(self.cases, (str, bytes, Mapping)):
                raise TypeError
            cases = tuple(self.cases)
        except TypeError:
            raise CaseError(f"cases = {self.cases!r} must be a tuple of case numbers (known: {known}), "
                            "e.g. (1, 3)") from None
        if not cases:
            raise CaseError("cases: at least one case is needed")
        for c in cases:  # whole numbers of known cases only (int(1.5) was case 1)
            if (isinstance(c, (bool, np.bool_)) or not isinstance(c, (int, np.integer))
                    or int(c) not in CASE_NUMBERS):
                raise CaseError(f"cases = {cases!r}: {c!r} is not a case number (known: {known})")
        object.__setattr__(self, "cases", tuple(int(c) for c in cases))
        # the bounds of eha_design.limits: name -> (constant, value)
        highs = {"robust": ("MAX_ROBUST", MAX_ROBUST), "max_iter": ("MAX_TUNE_ITER", MAX_TUNE_ITER),
                 "noise_seeds": ("MAX_NOISE_SEEDS", MAX_NOISE_SEEDS),
                 "validation_seeds": ("MAX_NOISE_SEEDS", MAX_NOISE_SEEDS)}
        for name in ("robust", "max_iter", "n_sub", "noise_seeds", "validation_seeds", "validation_plants"):
            v = getattr(self, name)
            low = 1 if name in ("max_iter", "n_sub", "noise_seeds", "validation_seeds") else 0
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < low:
                raise CaseError(f"{name} = {v!r} must be an integer >= {low}")
            if name in highs and v > highs[name][1]:
                raise CaseError(f"{name} = {v!r} must be at most {highs[name][1]} (eha_design.limits."
                                f"{highs[name][0]})")
        if self.hf_max is not None and not (isinstance(self.hf_max, (int, float)) and math.isfinite(self.hf_max)
                                            and self.hf_max >= 0):
            raise CaseError(f"hf_max = {self.hf_max!r} must be a positive fraction of the chatter flag "
                            "(or 0: no constraint)")
        if not (isinstance(self.min_damping, (int, float)) and not isinstance(self.min_damping, bool)
                and 0 <= self.min_damping < 1):
            raise CaseError(f"min_damping = {self.min_damping!r} must be a damping ratio in [0, 1) (0: no floor)")
        if not (isinstance(self.at_limit_max, (int, float)) and 0 < self.at_limit_max <= 1):
            raise CaseError(f"at_limit_max = {self.at_limit_max!r} must be a fraction in (0, 1]")
        for name in ("short_horizon", "effort_weight", "decades", "increment_weight", "current_weight",
                     "hf_weight"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise CaseError(f"{name} = {v!r} must be a finite number >= 0")
        if self.decades <= 0:
            raise CaseError(f"decades = {self.decades!r} must be positive")
        if self.horizon is not None and not (math.isfinite(self.horizon) and self.horizon > 0):
            raise CaseError(f"horizon = {self.horizon!r} must be a positive number of seconds or None")


#: The largest over smallest RMS error across the validation's noise seeds beyond which the
#: tuned gains are called sensitive to the noise realisation. Measured on Case 2: the shipped
#: VDC 1.16 over eight seeds (0.61-0.71 um); a tune with the current weight 1.59 (0.62-0.99 um).
SEED_SPREAD = 1.25


@dataclass(frozen=True)
class CaseReport:
    """Cost and validated figures of one case before and after tuning.

    ``rms_*_m``, ``at_limit_*`` and ``du_rms_*_V`` are means over the validation's fresh
    noise seeds on the nominal plant (``None``: a run diverged); ``held_out_*`` the same
    figures of the tuned gains on fresh plant samples (the worst sample).
    """

    case: int
    cost_before: float
    cost_after: float
    rms_before_m: float | None
    rms_after_m: float | None
    at_limit_before: float | None = None
    at_limit_after: float | None = None
    du_rms_before_V: float | None = None
    du_rms_after_V: float | None = None
    held_out_rms_m: float | None = None
    held_out_at_limit: float | None = None
    validation_cost_before: float | None = None
    validation_cost_after: float | None = None
    #: How :mod:`eha_design.sim.metrics` rates the runs (the first rating other than ``"ok"``
    #: among them, e.g. ``"chattering"``): the start's and the tuned gains' on the nominal
    #: plant, with the latter's flags in words, and the tuned gains' on the held-out plants.
    status_before: str = "ok"
    status_after: str = "ok"
    flags_after: str = ""
    held_out_status: str = "ok"
    #: The tuned gains' smallest and largest RMS error [m] over the validation's seeds.
    rms_after_range_m: tuple[float, float] | None = None

    @property
    def seed_sensitive(self) -> bool:
        """The tuned gains' RMS error differs across the validation's noise seeds by more than
        :data:`SEED_SPREAD` (a controller good on some seeds only: a mean hides it)."""
        r = self.rms_after_range_m
        return r is not None and r[0] > 0 and r[1] > SEED_SPREAD * r[0]

    @property
    def flagged(self) -> bool:
        """The tuned gains' runs are rated other than ``"ok"`` (a divergence aside)."""
        return self.status_after not in ("ok", "diverged")

    @property
    def worse(self) -> bool:
        """The tuned gains validate worse than the start: a divergence where the start did
        not, a run rated other than ``"ok"`` (chattering, at the limit) where the start's were
        ok, or a higher validation cost (:func:`run_cost`, the objective the tuner
        minimises, on the exact plant, the whole case and fresh noise seeds), or, without
        validation costs, a larger RMS error."""
        if self.rms_after_m is None:
            return self.rms_before_m is not None
        if self.rms_before_m is None:
            return False
        if self.flagged and self.status_before == "ok":
            return True
        if self.validation_cost_before is not None and self.validation_cost_after is not None:
            return self.validation_cost_after > self.validation_cost_before
        return self.rms_after_m > self.rms_before_m


@dataclass(frozen=True)
class TuningResult:
    """Outcome of :func:`tune`: status and message, the gains (only when valid), the record."""

    status: str
    message: str
    gains: GainSet | None
    cost_start: float
    cost_final: float
    cases: tuple[CaseReport, ...]
    iterations: int
    wall_time_s: float
    history: tuple[tuple[int, float, float, float], ...] = field(default=())
    #: The optimiser's gains whatever the validation said (``status`` ``infeasible`` keeps
    #: them here, not in ``gains``), so that a failed run can still be examined.
    candidate: GainSet | None = None

    @property
    def ok(self) -> bool:
        """Whether valid gains were found (``gains`` is then not ``None``)."""
        return self.gains is not None


# --- problem construction -------------------------------------------------------------------
def _compiled_step(controller: SampledController, n_sub: int, jit: bool) -> tuple[ca.Function, ca.Function | None]:
    """The loop's step and its :data:`TUNE_CHUNK`-sample chunk (:func:`_scored_chunk`), compiled
    with their first derivatives (IPOPT's gradients call them); without a C compiler (or
    ``jit`` off) the same two in CasADi's virtual machine: the same graph, so the same
    numbers to the bit, slower."""
    full = closed_loop_step_function(controller, n_sub, smooth=True)
    # Only what the objective reads leaves the step: the loop state (carried) and the
    # command. The log and the readings would be stored for every sample and, in the
    # reverse sweep, split, seeded with zeros and copied back for nothing.
    ins = full.sx_in()
    z_next, u = full(*ins)[:2]
    step = ca.Function(full.name(), ins, ca.cse([z_next, u]), full.name_in(), full.name_out()[:2],
                       {"is_diff_in": _differentiable(full.name_in())})
    chunk = _scored_chunk(step, TUNE_CHUNK)
    if not jit:
        return step, chunk
    try:
        return compiled_chunk(step, TUNE_CHUNK, FLAGS, derivatives=True, chunk=chunk)
    except RuntimeError:  # no C compiler: the CasADi VM is slower but gives the same numbers
        return step, chunk


def _scored_chunk(step: ca.Function, n: int) -> ca.Function:
    """``chunk(z0, r, F_true, F_meas, w, g, q, p) -> (z_end, Y, U)``: ``n`` samples of the
    tuner's ``step``, returning the state at the end (carried to the next chunk) and, per
    sample, only the scored rows (:data:`SCORED_ROWS`) and the command. A plain ``mapaccum``
    returns every sample's whole state (93 rows for VDC under typical sensors), which the
    tuner's graph gathered, sliced, and in the reverse sweep split and copied back
    (memmove was 12 % of a gradient's profile)."""
    acc = step.mapaccum(f"{step.name()}_acc", n)
    args = [ca.MX.sym(step.name_in(k), step.size1_in(k), 1 if k in (0, 5, 6, 7) else n) for k in range(step.n_in())]
    Z, U = acc(*args)
    return ca.Function(f"{step.name()}_chunk", args, [Z[:, -1], Z[list(SCORED_ROWS), :], U],
                       step.name_in(), ["z_end", "y", "u"], {"is_diff_in": _differentiable(step.name_in())})


def _differentiable(names) -> list[bool]:
    """``is_diff_in`` of a loop step's (or chunk's) inputs ``names``: :data:`DIFFERENTIABLE_INPUTS`."""
    return [n in DIFFERENTIABLE_INPUTS for n in names]


class _Builder:
    """Assembles the NLP for a configuration (one instance per :func:`tune` call)."""

    def __init__(self, config: TuningConfig, controller: SampledController, g_start: np.ndarray,
                 tunable: list[int], adapt_idx: list[int], plants: list[PlantParams], nominal: PlantParams):
        self.cfg, self.ctrl, self.g_start = config, controller, g_start
        self.tunable, self.adapt_idx = tunable, adapt_idx
        self.plants, self.nominal = plants, nominal
        self.profile = controller.sensors
        self.step, self.chunk = _compiled_step(controller, config.n_sub, config.jit)
        self.nx = len(tunable) + (1 if adapt_idx else 0)
        self._run_functions: dict[tuple[int, int], ca.Function] = {}

    def gains_of(self, lg: ca.MX | np.ndarray):
        """Full gain vector from the decision variables (log10 gains [, log10 adaptation scale])."""
        n = len(self.tunable)
        if isinstance(lg, np.ndarray):
            g = self.g_start.copy()
            g[self.tunable] = 10.0 ** lg[:n]
            if self.adapt_idx:
                g[self.adapt_idx] = self.g_start[self.adapt_idx] * 10.0 ** lg[n]
            return g
        parts = []
        for k in range(len(self.g_start)):
            if k in self.tunable:
                parts.append(10 ** lg[self.tunable.index(k)])
            elif self.adapt_idx and k in self.adapt_idx:
                parts.append(self.g_start[k] * 10 ** lg[n])
            else:
                parts.append(ca.MX(self.g_start[k]))
        return ca.vertcat(*parts)

    def terms(self, lg: ca.MX, horizon: float | None) -> tuple[list[ca.MX], list[ca.MX]]:
        """Cost per (case, plant, noise seed) and the smooth constraints (each must be <= 1):
        the current and pressure peaks, and the share of the window at the bus voltage."""
        g = self.gains_of(lg)
        q = np.asarray(self.nominal.as_vector(), dtype=float)
        seeds = [TUNE_SEED_BASE + k for k in range(self.cfg.noise_seeds)]
        costs, cons = [], []
        for cnum in self.cfg.cases:
            case = get_case(cnum)
            if horizon is not None and horizon < case.duration:
                case = case.truncated(horizon)
            N = case.n_samples
            R = ca.DM(case.reference[:N].T)
            F = ca.DM(case.F_load[None, :N])
            xref = ca.DM(case.reference[1:N + 1, 0]).T
            A = float(np.max(np.abs(case.reference[:, 0])))
            win_np = (case.t[1:N + 1] >= case.window_start - 0.5 * case.Ts).astype(float)
            win = ca.DM(win_np).T
            win_u = ca.DM((case.t[:N] >= case.window_start - 0.5 * case.Ts).astype(float)).T
            nw = float(np.sum(win_np))
            trues = [case.true_plant(plant) for plant in self.plants]
            runs = [(t_, sd) for t_ in trues for sd in seeds]
            P = ca.DM(np.column_stack([t_.as_vector() for t_, _ in runs]))
            W = ca.DM(np.hstack([noise_inputs(N, sd) for _, sd in runs]))
            z0 = ca.DM(self._z0(q, case, W[:, 0]))
            outs = self._runs(N, len(runs))(z0, R, F, W, g, q, P)
            for k, (true, _) in enumerate(runs):
                Y, U = outs[2 * k], outs[2 * k + 1]
                x_e, P_e, i_e = Y[0, :], Y[1, :], Y[2, :]
                e = (x_e - xref) / A
                # log of the normalised mean-square error: every case counts by its relative
                # improvement, whatever its amplitude or how well it already tracks.
                dU = U[:, 1:] - U[:, :-1]
                hf_rel = hf_relative(U, win_u, case.Ts, true.u_max)
                cost = run_cost(ca.sum2(win * e**2) / nw, ca.sumsqr(U / true.u_max) / N,
                                ca.sum2(win_u[:, 1:] * dU**2) / nw, self.cfg, ca.log10, hf_rel,
                                ca.sum2(win * (i_e / true.i_max) ** 2) / nw)
                # Leaving the plausible envelope counts as divergence: NaN makes IPOPT cut
                # its step back before the gradients become meaningless.
                out = ca.logic_or(ca.logic_or(ca.mmax(ca.fabs(e)) > ENVELOPE_ERROR,
                                              ca.mmax(ca.fabs(i_e)) > ENVELOPE_LIMIT * true.i_max),
                                  ca.mmax(ca.fabs(P_e)) > ENVELOPE_LIMIT * true.P_max)
                costs.append(ca.if_else(out, ca.DM.nan(), cost))
                # The drive saturates u_e itself; the limits to respect are the plant's ...
                cons.append(_lse(i_e / true.i_max))
                cons.append(_lse(P_e / true.P_max))
                # ... and a command that sits at the bus voltage is not deployable.
                cons.append(_at_limit_share(U, win_u, nw, true.u_max) / self.cfg.at_limit_max)
                if self.cfg.hf_max:  # ... nor one that chatters
                    cons.append(hf_rel / self.cfg.hf_max**2)
        return costs, cons

    def _runs(self, N: int, n_runs: int) -> ca.Function:
        """``(z0, R, F, W, g, q, P) -> (Y_0, U_0, Y_1, U_1, ...)``: ``n_runs`` closed loops of
        ``N`` samples, one per column of ``P`` (a plant's parameters) and block of ``N``
        columns of ``W`` (a seed's noise), side by side on the machine's cores. ``Y_k`` is
        run k's ``(x_e, P_e, i_e)`` (:data:`SCORED_ROWS`), ``U_k`` its command.

        Built for the speed of the reverse graph (measured, the two gradients' build at the
        default VDC tuning, 2 runs a case, and at ``--robust 3``, 8 runs a case):

        * one function per (N, n_runs), shared by every case of that length: CasADi builds a
          function's derivatives once (a function per case: 18.6 s, shared: 6.6 s);
        * only the scored rows leave each run: the reverse of a slice of all the runs' 93
          states side by side builds a seed as large as all of them (``--robust 3``: 59 s,
          now 9 s)."""
        key = (N, n_runs)
        if key not in self._run_functions:
            if self.chunk is not None and N % TUNE_CHUNK == 0:
                loop = self.chunk.mapaccum("cl", N // TUNE_CHUNK, 1, {"base": UNROLL_BASE})
            else:
                loop = self.step.mapaccum("cl", N, 1, {"base": UNROLL_BASE})
            zs, rs, fs = ca.MX.sym("z0", loop.size1_in(0)), ca.MX.sym("R", loop.size_in(1)), ca.MX.sym("F", 1, N)
            ws = ca.MX.sym("W", loop.size1_in(4), N * n_runs)
            gs, qs = ca.MX.sym("g", loop.size1_in(5)), ca.MX.sym("q", loop.size1_in(6))
            ps = ca.MX.sym("P", loop.size1_in(7), n_runs)
            w1, p1 = ca.MX.sym("w", ws.size1(), N), ca.MX.sym("p", ps.size1())
            out = loop(zs, rs, fs, fs, w1, gs, qs, p1)
            # the chunked loop returns the scored rows itself (_scored_chunk), the step's the whole state
            Y, U = (out[1], out[2]) if len(out) == 3 else (out[0][list(SCORED_ROWS), :], out[1])
            one = ca.Function("run_plant", [zs, rs, fs, w1, gs, qs, p1], [Y, U])
            y, u = (one.map(n_runs, "thread", THREADS) if n_runs > 1 else one)(zs, rs, fs, ws, gs, qs, ps)
            outs = []
            for j in range(n_runs):
                outs += [y[:, j * N:(j + 1) * N], u[:, j * N:(j + 1) * N]]
            self._run_functions[key] = ca.Function("runs", [zs, rs, fs, ws, gs, qs, ps], outs)
        return self._run_functions[key]

    def _z0(self, q: np.ndarray, case: Case, w0) -> np.ndarray:
        """The loop's initial state at the *starting* gains.

        Controllers compute it in NumPy; held fixed while optimising it ignores how the
        command filters' start (VDC, ``derivatives="filter"``) moves with the gains, a
        start-up effect only. The validation simulates with the exact initial state.
        """
        # (the first run's noise: all runs of a case share one start, held fixed)
        return initial_loop_state(self.ctrl, load_sensors(self.profile), case.x0, case.F_load[0],
                                  case.reference[0], self.g_start, q, np.asarray(w0).ravel())


def run_cost(track_ms, effort_ms, du_ms, cfg: TuningConfig, log10=np.log10, hf_rel_ms=0.0, i_rel_ms=0.0):
    """The objective of one run: ``log10`` of the window's mean-square error relative to the
    reference's amplitude, plus ``effort_weight`` times the mean of ``(u/u_max)^2``,
    ``increment_weight`` times the window's mean ``du^2`` over the square of :data:`DU_REF`,
    ``current_weight`` times the window's mean ``(i_e/i_max)^2`` and ``hf_weight`` times the
    chatter's mean square relative to its flag level.
    The same formula in the optimisation (CasADi, ``log10=ca.log10``) and the validation."""
    cost = (log10(track_ms + TRACK_FLOOR) + cfg.effort_weight * effort_ms
            + cfg.increment_weight * du_ms / DU_REF**2)
    # (the optional terms left out, not times 0: 0 * inf would make a finite cost NaN)
    if cfg.current_weight:
        cost = cost + cfg.current_weight * i_rel_ms
    return cost + cfg.hf_weight * hf_rel_ms if cfg.hf_weight else cost


def hf_mean_square(U, win, Ts: float):
    """Mean over the window ``win`` (a 0/1 row) of the square of the command row ``U`` minus
    its centred moving average over one period of :data:`HF_CUTOFF_HZ`: the chatter
    surrogate of the tuner (CasADi MX or DM rows; the window's ends lose half a period)."""
    M = 2 * int(round(0.5 / (HF_CUTOFF_HZ * Ts))) + 1
    N = U.shape[1]
    if N <= M:
        return ca.DM(0.0)
    h = M // 2
    avg = sum(U[:, j:N - M + 1 + j] for j in range(M)) / M
    w = win[:, h:N - h]
    n = ca.sum2(w)
    return ca.sum2(w * (U[:, h:N - h] - avg) ** 2) / ca.fmax(n, 1)


def hf_relative(U, win, Ts: float, u_max: float):
    """:func:`hf_mean_square` over the square of the chattering flag's level
    (``HF_FLAG u_max``): the chatter term's and the chatter constraint's quantity."""
    return hf_mean_square(U, win, Ts) / (HF_FLAG * u_max) ** 2


def _at_limit_share(U: ca.MX, win: ca.DM, n: float, u_max: float) -> ca.MX:
    """Smooth share of the window's commands at the bus voltage (see :data:`AT_LIMIT_BAND`)."""
    z = (ca.fabs(U) - (1 - AT_LIMIT_BAND) * u_max) / (AT_LIMIT_WIDTH * u_max)
    return ca.sum2(win / (1 + ca.exp(-z))) / n


def _lse(z: ca.MX) -> ca.MX:
    """Smooth upper bound of ``max |z|`` (log-sum-exp of ``|z|`` with the overflow-free shift)."""
    a = ca.sqrt(z**2 + 1e-12)
    m = ca.mmax(a)
    return m + ca.log(ca.sum2(ca.exp(LSE_BETA * (a - m)))) / LSE_BETA


# --- the tuner ------------------------------------------------------------------------------
def _tunable_indices(controller: SampledController, config: TuningConfig) -> tuple[list[int], list[int]]:
    spec = gain_spec(controller.name)
    names = controller.gain_names
    if controller.name == "vdc":
        core = ["lambda", "k1", "k2", "k3", "k4", "k5", "k6", "k7"] + (
            ["omega_f", "omega_fl"] if config.tune_filter else [])
        core += [n for n, share in zip(names, _shares(controller.name, names)) if share] if config.tune_shares else []
        # The estimators a profile makes part of the controller are tuned with it.
        core += [n for n in ESTIMATOR_GAINS if n in names]
        tun = [names.index(n) for n in core]
        adapt = [k for k, n in enumerate(names) if n.startswith("k_")] if config.tune_adaptation else []
        return tun, adapt
    return [k for k, n in enumerate(names) if spec.rules[n] == "pos"], []


@dataclass(frozen=True)
class TuningProblem:
    """The optimisation problem of a configuration, ready to evaluate (no solver attached).

    Attributes
    ----------
    controller : SampledController
    g_start : ndarray
        The full starting gain vector (``controller.gain_names`` order).
    x0, lbx, ubx : ndarray
        Start and bounds of the decision variables (log10 gains [, log10 adaptation scale]).
    names : tuple of str
        What each decision variable is.
    plants : tuple of PlantParams
        Nominal plant first, then the robust samples.
    kept : dict
        Gains held at zero while optimising and written back with their start value
        (index -> value): VDC's composite update (:data:`UNTUNED_OFF`).
    """

    config: TuningConfig
    controller: SampledController
    g_start: np.ndarray
    x0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    names: tuple[str, ...]
    plants: tuple[PlantParams, ...]
    builder: "_Builder"
    kept: dict = field(default_factory=dict)
    floor: "DampingFloor | None" = None

    def gains(self, x: np.ndarray) -> np.ndarray:
        """The full gain vector for decision variables ``x``."""
        return self.builder.gains_of(np.asarray(x, dtype=float))

    def as_written(self, g: np.ndarray) -> np.ndarray:
        """A copy of the gain vector ``g`` with the :attr:`kept` gains at their start values:
        the gains as validated and written."""
        out = np.array(g, dtype=float)
        out[list(self.kept)] = list(self.kept.values())
        return out

    def terms_function(self, horizon: float | None) -> ca.Function:
        """``terms(lg) -> (costs[n_cases * n_plants], peak)``: each (case, plant) cost
        (log10 normalised mean-square error + effort; NaN when diverged) and the smooth
        maximum of all peak ratios (must be <= 1), with every case cut to ``horizon``."""
        lg = ca.MX.sym("lg", self.builder.nx)
        costs, cons = self.builder.terms(lg, horizon)
        # One constraint, the smooth maximum of all peaks: its gradient costs one reverse
        # sweep, where a row per peak would cost one sweep each.
        return ca.Function("terms", [lg], [ca.vertcat(*costs), _lse(ca.horzcat(*cons))])


def check_cases_feasible(cases: Sequence[int], plants: Sequence[PlantParams]) -> None:
    """Raise :class:`CaseError` for a case whose load no gains can hold within the limits.

    A necessary condition only: the piston must push back the largest load force
    ``max |F_e|`` with at most ``A_e P_max`` (a static balance; the inertia and friction only
    add to it). Checked before anything is compiled, so an impossible request is answered
    in a second instead of after a whole tuning run.
    """
    for cnum in cases:
        case = get_case(cnum)
        F_max = float(np.max(np.abs(case.F_load)))
        for plant in plants:
            true = case.true_plant(plant)
            cap = true.A_e * true.P_max
            if F_max > cap:
                rest = [c for c in cases if c != cnum]
                raise CaseError(
                    f"case {cnum}: its load reaches {F_max:.4g} N, more than plant {plant.source} can hold within its "
                    f"pressure limit (A_e P_max = {cap:.4g} N), so no gains can keep |P_e| <= P_max"
                    + (f"; leave the case out (--cases {','.join(map(str, rest))})" if rest else ""))


#: Gains (name prefixes) switched off while optimising and written back unchanged: the
#: composite update of VDC. On the tuning cases the estimates start at the values of the
#: (nominal) plant, so there is nothing to identify and its least-squares steps only add
#: jitter to the cost; measured (li2018, cases 1-4, exact derivatives, 30 iterations),
#: validated with it on: tuned with it on, Case 1 0.047 um and Case 4 2.70 um; tuned
#: with it off, 0.042 and 0.249 um. The optimised loop is built without it
#: (``vdc_controller(composite=False)``). Case 5's true plant is not the nominal one, and
#: over its whole 4 s the update does identify: measured from the shipped gains, typical
#: sensors, ``--cases 5 --horizon 0 --max-iter 15``, validated (2 fresh seeds) 5.489 um before,
#: 6.685 um tuned with it held off, 5.181 um tuned with it on (``TuningConfig.composite_in_loop``);
#: re-measured 2026-12-18 with the shipped gains of today, it no longer pays: 4.906 um before,
#: 4.954 held off, 4.952 on (from the starting gains: 5.026, 4.869 held off, 4.905 on).
#: At the default 0.6 s horizons, all five cases, the shipped command gave Case 1/3/5
#: 3.07/16.3/5.95 um with it on against 2.92/14.1/5.51 um held off (``simulate``, seed 0),
#: so off stays the default.
UNTUNED_OFF = ("gamma_",)


def held_off(config: TuningConfig, name: str) -> bool:
    """Whether gain ``name`` is held at zero while optimising under ``config`` (and written
    back with its start value): :data:`UNTUNED_OFF`, unless ``config.composite_in_loop``."""
    return not config.composite_in_loop and name.startswith(UNTUNED_OFF)


#: How far [decades] a starting gain may lie from the starting-gain rule's for the plant. The
#: tuner searches ``TuningConfig.decades`` (2) around its start, so from further away it
#: cannot come back to gains of the rule's order; the shipped tuned gains lie within 0.9
#: decades of the rule's. Measured: an all-1e30 rsmc start has a zero gradient, IPOPT stops
#: at once ("Invalid_Number_Detected"), and the start validates no worse than itself, so it
#: was written over the previous gains.
START_DECADES_MAX = 6.0


def check_start(config: TuningConfig, plant: PlantParams, start: GainSet) -> None:
    """:class:`~eha_design.errors.GainsError` (bad input, before any work) unless ``start`` is
    for ``config.controller`` and each positive gain lies within :data:`START_DECADES_MAX`
    decades of the starting-gain rule's for ``plant``."""
    if start.controller != config.controller:
        raise GainsError(f"{start.origin}: gains are for controller {start.controller!r}, not "
                         f"{config.controller!r}")
    rule = starting_gains(config.controller, plant).values
    for name, v in start.values.items():
        r = rule.get(name, 0.0)
        if start.spec.rules[name] != "pos" or not r > 0:
            continue
        decades = abs(math.log10(v / r))
        if decades > START_DECADES_MAX:
            raise GainsError(f"{start.origin}: gains.{name} = {v!r} lies {decades:.3g} decades from the "
                             f"starting-gain rule's {r:.4g} for plant {plant.source} (at most "
                             f"{START_DECADES_MAX:g}: the tuner searches {config.decades:g} decades around "
                             "its start)")


def check_floor(config: TuningConfig, plant: PlantParams) -> None:
    """:class:`~eha_design.errors.CaseError` (bad input, before any work) when ``config`` asks for
    a damping floor on a plant whose stroke the linearisation's ramp does not fit."""
    if config.min_damping > 0:
        from ..analysis.modes import check_ramp
        from ..analysis.stiffness import VELOCITY_M_PER_S

        try:
            check_ramp(plant, VELOCITY_M_PER_S)
        except CaseError as exc:  # said in the words of what was asked
            raise CaseError(f"min_damping = {config.min_damping:g}: the floor is measured on the loop "
                            f"linearised on a ramp (eha-design modes), and {exc}") from None


def start_bounds_warnings(config: TuningConfig, plant: PlantParams, start: GainSet) -> list[str]:
    """A line for each plant the tuning cases run (the nominal one, Case 5's true plant) whose
    true parameters lie outside the VDC start's projection bounds: the tuner keeps the
    bounds, so the tuned gains would adapt outside the stability proof's premise
    (:func:`eha_design.controllers.vdc.outside_bounds`). Gains made for another plant do."""
    if config.controller != "vdc":
        return []
    from ..controllers.vdc import bounds_warning, outside_bounds

    plants = [plant] + ([get_case(5).true_plant(plant)] if 5 in config.cases else [])
    remedy = "without --start the tuner starts from the starting-gain rule's, which bracket the plant"
    return [f"warning: {bounds_warning(items, p.source, remedy)}" for p in plants if (items := outside_bounds(start, p))]


def build_problem(config: TuningConfig, plant: PlantParams, start: GainSet | None = None) -> TuningProblem:
    """The :class:`TuningProblem` of ``config`` on ``plant`` from ``start`` (default starting gains)."""
    # the start first: a plant the starting-gain rule fails on is refused before any build
    profile = load_sensors(config.sensors)
    check_floor(config, plant)
    if start is not None:
        check_start(config, plant, start)
    else:
        start = starting_gains(config.controller, plant)
        if config.controller == "vdc":  # the composite update's noise floors: the profile's own
            from ..controllers.vdc import balance_noise

            start = start.replace(**balance_noise(plant, profile))
    plants = [plant] + sample_plants(plant, config.robust, config.seed)
    check_cases_feasible(config.cases, plants)
    opts = {"derivatives": config.derivatives} if config.controller == "vdc" else {}
    if config.flat_rates:
        opts["flat_rates"] = config.flat_rates
    if config.observer is not None:
        opts["observer"] = config.observer
    ctrl = get_controller(config.controller, sensors=profile, **opts)
    if config.observer is not None:
        from ..controllers.model_observer import with_designed_gain

        start = with_designed_gain(start, plant, ctrl)
    g0 = np.asarray(start.vector(ctrl.gain_names), dtype=float)
    kept = {k: float(g0[k]) for k, n in enumerate(ctrl.gain_names) if held_off(config, n)}
    g0[list(kept)] = 0.0
    tun, adapt = _tunable_indices(ctrl, config)
    # A gain that starts at 0 is a part switched off (omega_fl: one command filter): it stays so,
    # and log10 could not move it anyway.
    tun = [k for k in tun if g0[k] > 0]
    # The optimised loop leaves the held-off update out of the graph (the same values,
    # a cheaper step), and the load filter while omega_fl stays 0 (the same values, the
    # derivatives the shipped gains were tuned through, to the bit: vdc_step._filters_next);
    # the validation runs ``ctrl``, with both.
    shares = _shares(config.controller, ctrl.gain_names)
    loop_opts = {**({"composite": False} if kept else {}),
                 **({"observer_smooth": True} if config.observer else {}),  # the loop's plant is the surrogate
                 **({"load_filter": False} if "omega_fl" in ctrl.gain_names
                    and g0[ctrl.gain_names.index("omega_fl")] == 0 else {}),
                 # the rate shares while they stay at 1 (the same values, the graph of before them)
                 **({"rate_shares": False} if not config.tune_shares and shares.any() and np.all(g0[shares] == 1)
                    else {})}
    loop_ctrl = get_controller(config.controller, sensors=profile, **opts, **loop_opts) if loop_opts else ctrl
    b = _Builder(config, loop_ctrl, g0, tun, adapt, plants, plant)
    x0 = np.concatenate([np.log10(g0[tun]), [0.0] if adapt else []])
    names = tuple(ctrl.gain_names[k] for k in tun) + (("adaptation_scale",) if adapt else ())
    # a share (the VDC's rate shares sigma_*) stays within [0, 1]: its log10 at most 0
    ub = np.where(_shares(config.controller, names), 0.0, np.inf)
    prob = TuningProblem(config, ctrl, g0, x0, x0 - config.decades, np.minimum(x0 + config.decades, ub), names,
                         tuple(plants), b, kept)
    return dataclasses.replace(prob, floor=DampingFloor(prob, config.min_damping)) if config.min_damping > 0 else prob


class DampingFloor:
    """The constraint ``exp((floor - zeta) / floor) <= 1`` on the damping ratio ``zeta`` of the
    loop's least damped mode at decision variables ``x``, with its gradient: positive and
    monotone in ``zeta``, defined for a growing mode (``zeta < 0``), 1 at the floor. The loop is
    the one validated (``problem.controller``, its gains as written) on the nominal plant under
    the tuning's sensors; a loop without an oscillatory mode of its own meets it (value 0)."""

    def __init__(self, problem: "TuningProblem", floor: float):
        self.problem, self.floor = problem, float(floor)

    def damping(self, x: np.ndarray) -> tuple[float | None, np.ndarray | None]:
        """The least damped loop mode's damping ratio at ``x`` and its gradient in ``x``."""
        from ..analysis.modes import damping_sensitivity

        prob, b = self.problem, self.problem.builder
        g = prob.as_written(b.gains_of(np.asarray(x, dtype=float)))
        analysis, dz_dg = damping_sensitivity(prob.controller, g, prob.plants[0], prob.controller.sensors,
                                              compiled=prob.config.jit)
        grows = analysis.growing
        if not analysis.settled or (grows is not None and grows is not analysis.least_damped):
            # No small-signal loop to measure (it sits at the drive's limits), or a real mode
            # grows: as damped as a growing real mode (-1), with no gradient of its own; the
            # simulations' limits and peaks lead IPOPT back (a start stays finite, not NaN).
            return -1.0, np.zeros(b.nx)
        if dz_dg is None:
            return None, None
        # the chain rule through _Builder.gains_of (log10 gains, a log10 scale of the adaptation
        # gains): dg/dx = g ln 10 (tests/test_damping_floor.py holds it to central differences in x)
        n = len(b.tunable)
        dz_dx = np.zeros(b.nx)
        dz_dx[:n] = dz_dg[b.tunable] * g[b.tunable] * math.log(10.0)
        if b.adapt_idx:
            dz_dx[n] = float(np.sum(dz_dg[b.adapt_idx] * g[b.adapt_idx])) * math.log(10.0)
        return analysis.least_damped.damping, dz_dx

    def __call__(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        n = self.problem.builder.nx
        try:
            zeta, dz_dx = self.damping(x)
        except (np.linalg.LinAlgError, ValueError):  # a loop gone non-finite on the ramp: NaN,
            return math.nan, np.full(n, math.nan)   # the tuner's divergence signal (a shorter step)
        if zeta is None:
            return 0.0, np.zeros(n)
        c = math.exp((self.floor - zeta) / self.floor)
        return c, -c / self.floor * dz_dx


def tune(config: TuningConfig, plant: PlantParams, start: GainSet | None = None,
         progress: Callable[[str], None] | None = None) -> TuningResult:
    """Tune ``config.controller`` on ``plant`` (see the module docstring).

    Parameters
    ----------
    config : TuningConfig
    plant : PlantParams
        The nominal plant (the controller's model; the robust samples are drawn around it).
    start : GainSet, optional
        Starting gains; default the controller's starting gains for ``plant``.
    progress : callable, optional
        Receives one line per IPOPT iteration and per stage.

    Returns
    -------
    TuningResult
        ``status`` is IPOPT's outcome (``converged`` / ``max_iter`` / ...) when the
        validated result is finite and within the limits, else ``infeasible`` (and
        ``gains`` is ``None``).
    """
    if not isinstance(config, TuningConfig):
        raise CaseError(f"tune: config = {config!r} is not a TuningConfig (TuningConfig(controller=..., ...))")
    check_plant(plant, "tune: plant")
    if start is not None and not isinstance(start, GainSet):
        raise GainsError(f"tune: start = {start!r} is not a GainSet (load_gains(...), shipped_gains(...) or None)")
    say = progress or (lambda s: None)
    t_start = time.perf_counter()
    say(f"tuning {config.controller} on cases {', '.join(map(str, config.cases))} x "
        f"{1 + config.robust} plant(s); compiling the loop ...")
    prob = build_problem(config, plant, start)
    ctrl = prob.controller
    say(f"  {len(prob.x0)} variables: {', '.join(prob.names)}")
    if prob.floor is not None:
        zeta, _ = prob.floor.damping(prob.x0)
        say(f"  damping floor {config.min_damping:g} on the loop's least damped mode (at the start: "
            + ("none oscillatory)" if zeta is None else f"{zeta:.3f})"))
    if any(prob.kept.values()):
        say(f"  held off while optimising, validated and written as started: "
            f"{', '.join(f'{ctrl.gain_names[k]} = {v:g}' for k, v in prob.kept.items())}")
    history: list[tuple[int, float, float, float]] = []
    # (problem, horizon, budget; None: what is left of max_iter)
    first = build_problem(dataclasses.replace(config, robust=0), plant, start) if config.robust else prob
    stages = ([(first, config.short_horizon, max(1, (2 * config.max_iter) // 3))] if config.short_horizon > 0 else [])
    stages.append((first, config.horizon, None))
    if config.robust:  # continued from the nominal plant (the module docstring)
        stages.append((prob, config.horizon, max(1, round(ROBUST_SHARE * config.max_iter))))
    f_terms = first.terms_function(stages[0][1])
    x_start = _choose_start(first, f_terms, say)
    if x_start is None:
        hz = stages[0][1]
        early = [c for c in config.cases if hz is not None and hz <= get_case(c).window_start]
        why = (f" on {hz:g} s horizons, within the start-up of case(s) {', '.join(map(str, early))} (scored from "
               f"{get_case(early[0]).window_start:g} s on the whole case): the start-up's error alone, against the "
               f"reference's amplitude within them, passes the divergence envelope; try a longer --horizon"
               if early else "")
        return TuningResult("infeasible", "every starting point diverged" + why, None, math.nan, math.nan, (), 0,
                            time.perf_counter() - t_start)
    x = x_start
    iters_left, total_iter, status = config.max_iter, 0, "not run"
    for k_stage, (stage_prob, hz, budget) in enumerate(stages):
        if k_stage > 0:
            f_terms = stage_prob.terms_function(hz)
        if budget is None:
            budget = iters_left
        elif stage_prob is first:  # (the samples' stage has its own budget)
            budget = min(budget, iters_left)
        label = f"{hz:g} s horizons" if hz is not None else "full horizons"
        plants = ("the nominal plant" if len(stage_prob.plants) == 1
                  else f"the nominal plant and {len(stage_prob.plants) - 1} samples")
        say(f"stage {k_stage + 1}/{len(stages)} ({label}, {plants}), {budget} iterations at most")
        x, status, used = _run_stage(stage_prob, f_terms, x, budget, history, t_start, say)
        total_iter += used
        iters_left = max(1, iters_left - used)
    cost_start_terms = np.asarray(f_terms(x_start)[0]).ravel()
    cost_final_terms = np.asarray(f_terms(x)[0]).ravel()

    # Validation on the exact plant: the nominal one with fresh noise seeds, then fresh plants.
    g_final, g_begin = prob.as_written(prob.builder.gains_of(x)), prob.as_written(prob.g_start)
    say(f"validating on the exact plant: {config.validation_seeds} fresh noise seed(s), "
        f"{config.validation_plants} fresh plant sample(s) ...")
    reports, problems = _validate(config, prob, plant, g_begin, g_final, cost_start_terms, cost_final_terms)
    wall = time.perf_counter() - t_start
    c0_mean = float(np.mean(cost_start_terms))
    c_mean = float(np.mean(cost_final_terms))
    meta = _gains_metadata(config, plant, ctrl, status, total_iter, c0_mean, c_mean)
    gains = GainSet(config.controller, dict(zip(ctrl.gain_names, map(float, g_final))), meta)
    if problems:
        return TuningResult("infeasible", "; ".join(problems), None, c0_mean, c_mean, tuple(reports),
                            total_iter, wall, tuple(history),
                            gains.with_metadata(status="infeasible: " + "; ".join(problems)))
    return TuningResult(status, f"IPOPT {status} after {total_iter} iterations", gains, c0_mean, c_mean,
                        tuple(reports), total_iter, wall, tuple(history), gains)


def _shares(controller: str, names: Sequence[str]) -> np.ndarray:
    """Which decision variables ``names`` are shares (gain rule ``"share"``, in [0, 1]: the
    VDC's ``sigma_*``), not gains of a loop."""
    rules = gain_spec(controller).rules
    return np.array([rules.get(n) == "share" for n in names], dtype=bool)


def _choose_start(prob: TuningProblem, f_terms: ca.Function, say) -> np.ndarray | None:
    """A finite start with the least limit violation among a few scalings
    (:data:`START_OFFSETS`) of the loop's gains (a share keeps its start); the given start
    when it is feasible; ``None`` when all diverge."""
    best = None
    scaled = ~_shares(prob.config.controller, prob.names)
    for off in START_OFFSETS:
        xs = np.clip(prob.x0 + off * scaled, prob.lbx, prob.ubx)
        c, g_ = (np.asarray(v).ravel() for v in f_terms(xs))
        viol = float(np.max(np.maximum(g_ - 1.0, 0.0))) if g_.size else 0.0
        cost = float(np.mean(c))
        ok = bool(np.isfinite(cost) and np.all(np.isfinite(g_)))
        say(f"  start x{10 ** off:.2g}: cost {cost:.4g}, limit violation {viol:.3g}" + ("" if ok else " (diverged)"))
        if ok and (best is None or (viol, cost) < (best[1], best[2])):
            best = (xs, viol, cost)
        if ok and viol <= FEAS_TOL and off == 0.0:
            break  # the given start is feasible: keep it
    return None if best is None else best[0]


def _solver_options(config: TuningConfig, budget: int, cb, lbfgs_init: float) -> dict:
    """IPOPT's options for one stage (why each: in the comments)."""
    return {
        "ipopt.max_iter": budget, "ipopt.print_level": 0, "print_time": False,
        "ipopt.max_wall_time": float(config.max_time),
        "ipopt.hessian_approximation": "limited-memory", "ipopt.tol": 1e-6,
        "ipopt.acceptable_tol": 1e-4, "ipopt.mu_strategy": "monotone",
        # A small barrier parameter: the peak constraint sits near its bound at good
        # gains, and a large barrier would trade tracking for peak margin.
        "ipopt.mu_init": 1e-6,
        # No restoration phase: with feasible iterates it is entered only after a
        # failed line search (a cliff into divergence), and then walks away from the
        # good region; the stage ends instead and restarts from the best point.
        "ipopt.max_resto_iter": 0,
        # Fewer function evaluations per rejected trial (each is a full simulation).
        "ipopt.max_soc": 0, "ipopt.alpha_red_factor": 0.2,
        "ipopt.nlp_scaling_method": "none", "iteration_callback": cb, "error_on_fail": False,
        # NaN is our divergence signal, answered by a shorter step: not worth a warning.
        "show_eval_warnings": False,
        "ipopt.sb": "yes",
        # A first quasi-Newton step of at most ~1 decade (gradient / lbfgs_init) instead
        # of the identity's "gradient-sized" jump: the landscape is rugged far from the start.
        "ipopt.limited_memory_initialization": "constant", "ipopt.limited_memory_init_val": lbfgs_init}


def _first_step_scale(oracle: NLPOracle, x: np.ndarray, config: TuningConfig, say) -> float:
    """L-BFGS's initial scale from the start's gradient (a first step of ~1 decade), with
    a warning when the gradient is too steep to mean much."""
    grad0 = oracle.gradients(x)[0]
    g_inf = float(np.max(np.abs(grad0))) if np.all(np.isfinite(grad0)) else 0.0
    lbfgs_init = max(LBFGS_INIT, g_inf / FIRST_STEP)
    say(f"  start gradient {g_inf:.3g} per decade (max); first step scale {lbfgs_init:.3g}")
    if g_inf > STEEP_GRADIENT:
        say(f"  warning: the gradient exceeds {STEEP_GRADIENT:.0e} per decade: the loop's sensitivities "
            "explode on some (case, plant) (a chattering, chaotic trajectory); the gradient says little "
            "there" + (" - for VDC on mismatched plants try --derivatives filter" if
                        config.controller == "vdc" and config.derivatives == "exact" else ""))
    return lbfgs_init


def _run_stage(prob: TuningProblem, f_terms: ca.Function, x: np.ndarray, budget: int, history: list,
               t_start: float, say) -> tuple[np.ndarray, str, int]:
    """One stage of IPOPT from ``x`` with at most ``budget`` iterations, restarted from the
    best point after a failed run: ``(best x, status, iterations used)``; a progress line
    per iteration (and a ``history`` entry)."""
    config = prob.config
    oracle = NLPOracle(f_terms, prob.builder.nx, extra=prob.floor, beta=LSE_BETA)
    cb = _Progress(prob.builder.nx, 1, say, history, t_start, stop=lambda: oracle.interrupted)
    nlp, nlp_opts = oracle.nlp()
    solver_opts = {**_solver_options(config, budget, cb, _first_step_scale(oracle, x, config, say)), **nlp_opts}
    solver = ca.nlpsol("tune", "ipopt", nlp, solver_opts)
    used, status = 0, "not run"
    for _ in range(RESTARTS + 1):
        solver(x0=x, lbx=prob.lbx, ubx=prob.ubx, lbg=-np.inf, ubg=1.0)
        if cb.interrupted or oracle.interrupted or interrupted():
            raise KeyboardInterrupt
        st = solver.stats()
        n_it = int(st.get("iter_count", 0))
        status = ipopt_status(st["return_status"], n_it, budget)
        # IPOPT returns its last iterate; the best feasible one it visited is kept. When
        # none met FEAS_TOL (an infeasible start that IPOPT approaches from outside), the
        # least violating one is kept, never silently the start: the validation then
        # judges its real limits.
        kept, note = cb.kept()
        if kept is not None:
            x = kept
        if note:
            say(note)
        used += n_it
        budget -= n_it
        if status in ("converged", "max_iter", "max_time") or budget < 2:
            break
        # A trial whose gradient is not finite (a near-divergent simulation) ends
        # IPOPT's run; restart it from the best point with what is left of the budget.
        say(f"  IPOPT stopped ({status}); restarting from the best point")
        solver = ca.nlpsol("tune", "ipopt", nlp, {**solver_opts, "ipopt.max_iter": budget})
    return x, status, used


def ipopt_status(return_status: str, iterations: int, budget: int) -> str:
    """IPOPT's return status in the tuner's words: ``converged``, ``max_iter``, ``max_time``,
    ``stalled`` or IPOPT's own. IPOPT also says "Maximum_Iterations_Exceeded" when it would
    enter its restoration phase, which is off (``max_resto_iter`` 0), before its budget: no
    step reduced the limits' violation. That is a stall, restarted from the best point like a
    failure (measured: a VDC tune from omega_fl 800 rad/s ended "max_iter" after 6 of its 30
    iterations, chattering; restarted, it ran the 30 and every case validated ok)."""
    status = {"Solve_Succeeded": "converged", "Solved_To_Acceptable_Level": "converged",
              "Maximum_Iterations_Exceeded": "max_iter",
              "Maximum_WallTime_Exceeded": "max_time"}.get(return_status, return_status)
    return "stalled" if status == "max_iter" and iterations < budget else status


def _tune_command(config: TuningConfig, plant: PlantParams) -> str:
    """The ``eha-design tune`` command line that reproduces ``config`` (the gains' source)."""
    return (f"eha-design tune --controller {config.controller} --cases {','.join(map(str, config.cases))}"
            f" --robust {config.robust} --seed {config.seed} --max-iter {config.max_iter}"
            + (f" --derivatives {config.derivatives}" if config.controller == "vdc" else "")
            + (f" --flat-rates {config.flat_rates:g}" if config.controller == "vdc" else "")
            + (f" --observer {config.observer}" if config.observer else "")
            # the VDC's own options are written whatever their defaults, so that the command
            # means the same when a default changes
            + ((" --tune-filter" if config.tune_filter else " --no-tune-filter")
               if config.controller == "vdc" else "")
            + ((" --tune-adaptation" if config.tune_adaptation else " --no-tune-adaptation")
               if config.controller == "vdc" else "")
            + (" --tune-shares" if config.tune_shares and config.controller == "vdc" else "")
            + (f" --horizon {config.horizon:g}" if config.horizon not in (None, TuningConfig.horizon) else "")
            + (" --horizon 0" if config.horizon is None else "")
            + (f" --short-horizon {config.short_horizon:g}" if config.short_horizon else "")
            + (f" --plant {plant.source}" if plant.source != "li2018" else "")
            + f" --sensors {config.sensors}"
            + (f" --noise-seeds {config.noise_seeds}" if config.noise_seeds != TuningConfig.noise_seeds else "")
            + (f" --validation-seeds {config.validation_seeds}"
               if config.validation_seeds != TuningConfig.validation_seeds else "")
            + (f" --min-damping {config.min_damping:g}" if config.min_damping > 0 else "")
            + (" --composite-in-loop" if config.composite_in_loop and config.controller == "vdc" else "")
            + (f" --increment-weight {config.increment_weight:g}"
               if config.increment_weight != TuningConfig.increment_weight else "")
            + (f" --current-weight {config.current_weight:g}"
               if config.current_weight != TuningConfig.current_weight else "")
            + (f" --hf-weight {config.hf_weight:g}" if config.hf_weight != TuningConfig.hf_weight else "")
            + (f" --hf-max {config.hf_max or 0:g}" if config.hf_max or config.controller in HF_MAX else "")
            + (f" --at-limit-max {config.at_limit_max:g}" if config.at_limit_max != TuningConfig.at_limit_max else ""))


def _gains_metadata(config: TuningConfig, plant: PlantParams, ctrl: SampledController, status: str,
                    total_iter: int, c0_mean: float, c_mean: float) -> dict:
    """The metadata written with the tuned gains."""
    meta = {
        "source": _tune_command(config, plant),
        "cases": list(config.cases), "plant": plant.source, "seed": int(config.seed), "cost": c_mean,
        "status": status,
        "options": {"derivatives": config.derivatives, **({"flat_rates": config.flat_rates} if config.flat_rates else {}),
                    **({"observer": config.observer} if config.observer else {}),
                    "robust": config.robust, "max_iter": config.max_iter,
                    "iterations": total_iter, "cost_start": c0_mean, "sensors": ctrl.sensors.name,
                    "noise_seeds": config.noise_seeds, "increment_weight": config.increment_weight,
                    **({"current_weight": config.current_weight} if config.current_weight else {}),
                    **({"validation_seeds": config.validation_seeds}
                       if config.validation_seeds != TuningConfig.validation_seeds else {}),
                    **({"min_damping": config.min_damping} if config.min_damping > 0 else {}),
                    "hf_weight": config.hf_weight, "hf_max": config.hf_max, "at_limit_max": config.at_limit_max},
    }
    if config.controller != "vdc":
        meta["options"].pop("derivatives")
    return meta


def _validation_figures(ctrl: SampledController, plant: PlantParams, case: Case, g: np.ndarray,
                        seeds: Sequence[int], config: TuningConfig, sample: PlantParams | None = None) -> tuple:
    """Mean RMS error, at-limit share, RMS voltage increment and :func:`run_cost` over
    ``seeds`` (``None`` when a run diverged), the runs, and each run's
    :class:`~eha_design.sim.metrics.RunMetrics` (its rating: ``"ok"``, ``"chattering"``, ...). With ``sample`` (a held-out
    plant) the controller keeps its model, the nominal ``plant``, and ``sample`` is the plant
    it runs on, as in the objective's robust samples and a Monte-Carlo campaign. Told the
    held-out plant as its model instead, the RSMC (whose gains place the piston mode at an
    absolute ``omega_h``) chattered on both held-out plants of Case 1 (58.6 and 144.7 um),
    where with its nominal model it tracked them to 2.87 and 2.99 um."""
    runs = [simulate_closed_loop(ctrl, sample or plant, case, g, plant_nominal=plant, seed=sd, jit=config.jit)
            for sd in seeds]
    true = case.true_plant(sample or plant)
    rated = [compute_metrics(r, case, plant=true) for r in runs]  # the effort flags at the true plant's limits
    if any(r.diverged for r in runs):
        return None, None, None, None, runs, rated
    u_max = true.u_max
    A = float(np.max(np.abs(case.reference[:, 0])))
    win = ca.DM(case.window.astype(float)).T
    # (the chatter term only where it is weighted: run_cost leaves it out at weight 0)
    costs = [run_cost((m.rms_error_m / A) ** 2, float(np.mean((r.u / u_max) ** 2)), m.du_rms_V ** 2, config,
                      hf_rel_ms=float(hf_relative(ca.DM(r.u).T, win, case.Ts, u_max)) if config.hf_weight else 0.0,
                      i_rel_ms=(m.i_rms_A / true.i_max) ** 2)
             for m, r in zip(rated, runs)]
    return (float(np.mean([m.rms_error_m for m in rated])), float(np.mean([m.at_limit_fraction for m in rated])),
            float(np.mean([m.du_rms_V for m in rated])), float(np.mean(costs)), runs, rated)


def _first_flag(rated: Sequence[RunMetrics]) -> RunMetrics | None:
    """The first run rated other than ``"ok"`` (diverged, chattering, at the limit ...), or ``None``."""
    return next((m for m in rated if m.status != "ok"), None)


def _validate(config: TuningConfig, prob: TuningProblem, plant: PlantParams, g_begin: np.ndarray,
              g_final: np.ndarray, cost_start_terms: np.ndarray, cost_final_terms: np.ndarray):
    """Case by case on the exact plant: the start and the tuned gains on fresh noise seeds of
    the nominal plant, and the tuned gains on fresh plant samples; what violates a limit."""
    from ..io import shared

    ctrl = prob.controller
    seeds = [VALIDATION_SEED_BASE + k for k in range(config.validation_seeds)]
    held_out = sample_plants(plant, config.validation_plants, config.seed + 1)
    per_case = len(prob.plants) * config.noise_seeds

    def validate(k: int, cnum: int) -> tuple[CaseReport, list[str]]:
        """Case ``cnum``'s report and what it violates."""
        problems: list[str] = []
        case = get_case(cnum)
        rb, lb, db, cb, _, rated_before = _validation_figures(ctrl, plant, case, g_begin, seeds, config)
        ra, la, da, ca_, after, rated = _validation_figures(ctrl, plant, case, g_final, seeds, config)
        h_rms, h_lim, h_flag = [], [], None
        for hp in held_out:
            r_, l_, _, _, _, h_rated = _validation_figures(ctrl, plant, case, g_final, seeds[:1], config, sample=hp)
            h_rms.append(math.inf if r_ is None else r_)
            h_lim.append(math.inf if l_ is None else l_)
            h_flag = h_flag or _first_flag(h_rated)
        idx = k * per_case  # the nominal plant's first seed's term of this case
        # (a run that chatters or sits at the bus is not one to deploy, however low its error:
        # measured, a tune from omega_fl 800 rad/s gave Case 3 9.7 um, chattering, and wrote it
        # without a word before the ratings were compared)
        flag, flag_before = _first_flag(rated), _first_flag(rated_before)
        report = CaseReport(cnum, float(cost_start_terms[idx]), float(cost_final_terms[idx]), rb, ra,
                            lb, la, db, da,
                            None if not h_rms or not np.isfinite(max(h_rms)) else max(h_rms),
                            None if not h_lim or not np.isfinite(max(h_lim)) else max(h_lim), cb, ca_,
                            flag_before.status if flag_before else "ok", flag.status if flag else "ok",
                            f"seed {flag.seed}: {'; '.join(flag.flags)}" if flag else "",
                            h_flag.status if h_flag else "ok",
                            None if ra is None else (min(m.rms_error_m for m in rated), max(m.rms_error_m for m in rated)))
        if ra is None:
            bad = next(r for r in after if r.diverged)
            return report, [f"case {cnum} diverged on the exact plant ({bad.message})"]
        true = case.true_plant(plant)
        for r in after:
            if np.max(np.abs(r.x[:, 4])) > true.i_max * (1 + 1e-9):
                problems.append(f"case {cnum}: peak current {np.max(np.abs(r.x[:, 4])):.4g} A > i_max (seed {r.seed})")
            if np.max(np.abs(r.x[:, 2])) > true.P_max * (1 + 1e-9):
                problems.append(f"case {cnum}: peak pressure {np.max(np.abs(r.x[:, 2])):.4g} Pa > P_max (seed {r.seed})")
        return report, problems

    # the cases shared between two processes by their simulated time (~6 s on one core for
    # the default VDC tuning), the reports in the cases' order; the compiled loop loaded (or
    # built) here first, so that the two do not both build it
    if config.jit is None or config.jit:
        compiled_loop_step(ctrl)
    done = shared([(get_case(c).duration, lambda k=k, c=c: validate(k, c)) for k, c in enumerate(config.cases)])
    return [r for r, _ in done], [p for _, ps in done for p in ps]


class _Progress(ca.Callback):
    """IPOPT iteration callback: a progress line per iteration, the best feasible iterate,
    and the least violating one (for a stage in which none is feasible)."""

    def __init__(self, nx: int, ng: int, say: Callable[[str], None], history: list, t0: float,
                 stop: Callable[[], bool] = lambda: False):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.say, self.history, self.t0, self.stop = nx, ng, say, history, t0, stop
        self.it = 0
        self.best: np.ndarray | None = None
        self.best_f = math.inf
        self.least: tuple[float, float, np.ndarray] | None = None  # (violation, cost, x)
        self.interrupted = False
        self.construct("tune_progress", {})

    def kept(self) -> tuple[np.ndarray | None, str]:
        """The iterate a stage ends with: the best feasible one, else the least violating
        one (with a note saying so); ``None`` before any iteration."""
        if self.best is not None:
            return self.best, ""
        if self.least is not None:
            return self.least[2], (f"  no iterate met the limits to {FEAS_TOL:g}; kept the least violating "
                                   f"one (violation {self.least[0]:.3g}, cost {self.least[1]:.5g})")
        return None, ""

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        n = ca.nlpsol_out(i)
        if n == "f":
            return ca.Sparsity.scalar()
        if n in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if n in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: Sequence) -> list:
        # Ctrl-C or SIGTERM (which the CLI turns into KeyboardInterrupt) lands here, inside
        # IPOPT, which would swallow it: ask IPOPT to stop (a non-zero return) and say so.
        try:
            return self._eval(arg)
        except KeyboardInterrupt:
            self.interrupted = True
            return [1]

    def _eval(self, arg: Sequence) -> list:
        d = dict(zip(ca.nlpsol_out(), arg))
        f = float(d["f"])
        g = np.asarray(d["g"]).ravel()
        viol = float(np.max(np.maximum(g - 1.0, 0.0))) if g.size else 0.0
        el = time.perf_counter() - self.t0
        self.history.append((self.it, f, viol, el))
        if viol <= FEAS_TOL and np.isfinite(f) and f < self.best_f:
            self.best_f, self.best = f, np.asarray(d["x"]).ravel().copy()
        if np.isfinite(f) and (self.least is None or (viol, f) < self.least[:2]):
            self.least = (viol, f, np.asarray(d["x"]).ravel().copy())
        self.say(f"  iter {self.it:3d}  cost {f:.5g}  limit violation {viol:.3g}  {el:6.1f} s")
        self.it += 1
        return [1 if self.stop() else 0]  # an interrupted evaluation: end IPOPT's run
