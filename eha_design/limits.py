"""Upper bounds of the work one request may ask for.

A typo (a duration in milliseconds, an extra zero on an iteration count) must be refused
at once as bad input, not run for hours or exhaust the memory. Each bound sits well above
what the documented uses need; the library's checks (simulation, tuning, bound, causal)
and the CLI's ``--help`` texts read them from here. Nothing is imported: building the
command line's parser must stay cheap.
"""

from __future__ import annotations

#: Longest simulated time of one open-loop run [s]: 600 000 samples at the 10 kHz sample
#: rate, a 45 MB trajectory (9 columns of float64) and a CSV of about 100 MB; the longest
#: case lasts 4 s.
MAX_DURATION_S = 60.0
#: Integration steps per sample period (``simulate --n-sub``): the per-sample map is one
#: expression graph with every step in it, so its size, compile time and memory grow with
#: it (measured: 100 steps 23 038 instructions, 10.6 s to compile, 0.43 GB; 1000 steps
#: 198 539, 68 s, 1 GB). The default is 10, and 5 already meets the accuracy target in
#: closed loop.
MAX_N_SUB = 100
#: IPOPT iterations of one ``tune`` (all stages): the default is 30 and the shipped gains
#: took fewer than 200; each iteration simulates every case, plant and noise seed.
MAX_TUNE_ITER = 1000
#: Extra plant samples of a robust ``tune``, and noise realisations per (case, plant): the
#: work grows with their product (16 x 16 = 256 closed loops per case and iteration).
MAX_ROBUST = 16
MAX_NOISE_SEEDS = 16
#: IPOPT iterations of ``bound``: the first 0.4 s of case 3, started from the shipped VDC,
#: converges in 292 (13 minutes on 2 cores, measured 2026-12-18); 2000 allows seven times that.
MAX_BOUND_ITER = 2000
#: Longest MPC prediction of ``causal`` [samples] (the condensed QP is dense in it).
MPC_HORIZON_MAX = 500
#: Closed loops of one ``montecarlo`` campaign: 1000 runs of Case 1 take minutes on 2 cores
#: (``eha-design bench montecarlo``); 100 000 is a cluster's night, and its table 30 MB.
MAX_MC_SAMPLES = 100_000
#: Samples per chunk (one worker's batch): memory grows with it (the plant's
#: states, the command and the estimates of every run; 5 MB per run of Case 5).
MAX_MC_CHUNK = 256
#: Processes of the local Dask cluster ``montecarlo`` starts.
MAX_MC_WORKERS = 64
#: Time budget of one step of ``verify`` [s] (``--budget``, ``eha_design.verify(budget=)``): a
#: day. A good design takes a few seconds in all (default 120 s per step); the alarm timer
#: (``setitimer``) overflows on 1e10 s.
MAX_VERIFY_BUDGET_S = 86_400.0
#: Values of one list option (``--frequencies``, ``--rho``, ``--q-v``, ``--cases``, ...): each is
#: a closed-loop run or a sweep's axis, and 5000 of them were accepted and started (days of work).
MAX_LIST_ITEMS = 100
#: Runs per benchmark (``bench --repeat``): 1e8 was accepted and ran until killed.
MAX_BENCH_REPEAT = 100
