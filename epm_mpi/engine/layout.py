"""The engine's data layout, named: what each column and slot of its arrays holds.

Plain integers, no numba: the observables, the store and the tests read engine output by these names
without compiling the engine. ``engine/core.py`` imports them from here, so a layout is defined once.

numba freezes these numbers into the compiled engine, and its cache checks only core.py's own source:
after changing a number here, touch engine/core.py (or clear NUMBA_CACHE_DIR) so that the engine is compiled
again with it.
"""

# Avalanche buffer: one row per finished avalanche, written by the engine, read by observables.add_avalanches.
# B_T runs from the first yield to the last (0 for one event); B_T_ONSET from the onset (the load, kick or
# forced yield that started the avalanche, at B_TIME0) to the last yield, after which no site is unstable.
B_S = 0  # size: summed dgamma of the avalanche's yields (S = Delta gamma * N)
B_T = 1  # duration from the first yield to the last
B_SIGMA0 = 2  # mean stress Sigma when the avalanche started
B_DRIVE = 3  # what started it: extremal, the stress increment x_min; weakest kick, the distance x of the forced
#             site; propagator kicks, the number of kicks; fixed_rate, 0
B_EVENTS = 4  # number of yields
B_GAMMA0 = 5  # total plastic strain (summed units) when it started: rows before recording are dropped by it
B_TIME0 = 6  # time of its onset
B_T_ONSET = 7  # duration from the onset to the last yield
N_B = 8  # columns

# Float scalars of the state (EngineState.scalars, ``sc`` inside engine/core.py), by slot.
THR = 0  # threshold in stored units: the physical stress is sigma_j = s_j + 1 - THR (shifts are one change here)
TIME = 1  # physical time
GAMMA = 2  # total plastic strain, summed over sites (N gamma)
SBASE = 3  # mean stored stress: Sigma = SBASE + 1 - THR
INT_SIGMA_DT = 4  # integral of Sigma dt
AV_S = 5  # the current avalanche's size so far (summed dgamma)
AV_T0 = 6  # time of its first yield
AV_T1 = 7  # time of its last yield so far
AV_SIGMA0 = 8  # Sigma when it started
AV_DRIVE = 9  # what started it (layout of B_DRIVE)
AV_GAMMA0 = 10  # GAMMA when it started
AV_TIME0 = 11  # time of its onset
DELTA = 12  # width below threshold searched by weakest_stable (a speed hint it adapts; never changes a result)
N_SC = 13  # slots

# Integer scalars of the state (EngineState.int_scalars, ``ic`` inside engine/core.py), by slot.
NUNST = 0  # number of unstable sites
IN_AVALANCHE = 1  # 1 while an avalanche is under way (started and not yet at rest), else 0
EVENTS = 2  # yields since the start
AVALANCHES = 3  # finished avalanches
KICKS = 4  # kicks (fixed stress)
AV_EVENTS = 5  # yields of the current avalanche
NBUF = 6  # avalanche buffer rows written by this call
REASON = 7  # why the last call returned (the codes below)
LOADS = 8  # loads of the weakest site (extremal, fixed_rate)
NTRACE = 9  # yields written to the trace (it may count past the trace's size)
NY = 10  # yields of the time step waiting for its FFT batch (FFT_STEP)
N_IC = 11  # slots

# Protocol codes (registry.ProtocolSpec.engine_code names one) and kick rules, as run_chunk takes them.
EXTREMAL = 0  # load the weakest site at rest; fixed-strain kernel
FIXED_STRESS = 1  # kick at rest; kernel G
FIXED_RATE = 2  # keep a fraction of the sites unstable; never at rest
KICK_PROPAGATOR = 0  # kicks A G(r - i), each at a new random centre i (SPEC §2(a))
KICK_WEAKEST = 1  # the weakest site yields
KICK_SAME_CENTRE = 2  # one random centre kicked again and again (a variant)

# Why run_chunk returned (int_scalars[REASON] and its return value); 0 is "go on" inside the engine.
REST = 1  # at rest with GAMMA >= rest_target
STRAIN_LIMIT = 2  # GAMMA >= limit_target, even mid-avalanche (flowing states never rest)
BUFFER_FULL = 3  # the avalanche buffer is full
MAX_EVENTS = 4  # the call's event budget is used
KICK_LIMIT = 5  # max_kicks kicks did not make a site unstable
FFT_STEP = 6  # a time step's NY yields wait for their FFT batch update (finish_fft_step)
NOT_FINITE = 7  # at rest, and no stable site has a finite stress: the dynamics has no next step

# Row data: per row of the lattice (the n2 sites j0*n1 + j1 share), bookkeeping that lets updates and
# searches skip rows. engine/core.py explains the algorithms; these are the rows of the two arrays.
# ``rowc`` (EngineState.row_counts), int32, shape (N_ROW_COUNTS, rows):
RC_UNSTABLE = 0  # number of unstable sites in the row
RC_NEAR = 1  # scratch of weakest_stable: sites within DELTA of threshold (meaningless outside that search)
RC_DEFERRED = 2  # number of the row's deferred updates (held in rowb from RB_DEFERRED on)
N_ROW_COUNTS = 3
# ``rowb`` (EngineState.row_bounds), float64, shape (RB_DEFERRED + 2P, rows), P the room for deferred updates:
RB_BOUND = 0  # upper bound on the row's largest stored stress (+inf: unknown; below threshold: no unstable site)
RB_G_MAX = 1  # largest value of propagator row d (this row and the next are indexed by propagator row)
RB_G_ABSMAX = 2  # largest magnitude of propagator row d
RB_DEFERRED = 3  # deferred update e < rowc[RC_DEFERRED]: [RB_DEFERRED + 2e] its offset into the doubled
#                  propagator (an integer stored as a float), [RB_DEFERRED + 2e + 1] its amplitude
# The deferral invariant: outside run_chunk no update is deferred. run_chunk applies every deferred update
# before it returns (flush_rows), so between calls rowc[RC_DEFERRED] is 0 everywhere and the stress field is
# current: a state can be read, changed, rebuilt (rebuild_unstable, finish_fft_step) or saved as it is, and
# checkpoints omit rowb. Code calling the inner functions itself (benchmarks, tests) must flush_rows after.
