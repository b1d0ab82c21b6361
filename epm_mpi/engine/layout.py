"""The engine's data layout, named: what each column and slot of its arrays holds.

Plain integers, no numba: the observables, the store and the tests read engine output by these names
without compiling the engine. ``engine/core.py`` imports them from here, so a layout is defined once.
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
