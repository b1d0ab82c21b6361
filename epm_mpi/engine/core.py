"""The numba lattice engine: exact event-driven (Gillespie) dynamics.

Knows nothing of scenes, files or MPI: it takes arrays and numbers, advances
one realisation, and writes one row per finished avalanche into a buffer.

State (all flat, site j = (j0*n1 + j1)*n2 + j2; 2D uses n0 = 1). Inside the
numba functions the arrays keep short names, defined here; Python code holds
them in ``engine.interface.EngineState`` under the names in brackets, and
``layout.py`` names every slot and row:

* ``s`` [stress]: stored stress. The physical stress is sigma_j = s_j + 1 - thr, where
  ``thr`` = sc[THR] is the threshold in stored units: a uniform shift of every
  stress (the extremal load, the -dgamma/N of the fixed-strain kernel) is one
  change of ``thr`` instead of a pass over the lattice. Site j is unstable iff
  x_j = thr - s_j <= 0. (x = 0 counts as unstable so that the extremal load,
  which brings the weakest site exactly to threshold, makes it unstable.)
* ``gpl`` [plastic_strain]: plastic strain per site.
* ``unst`` [unstable]: 1 where the site is in the unstable set; ``tree`` [fenwick] a Fenwick tree
  over ``unst``: the k-th unstable site *in site order* is found in O(log N),
  so which site yields depends only on the random stream and the physics, not
  on a data-structure ordering (the numpy reference in tests relies on this).
* ``row_counts``, int32, rows RC_UNSTABLE, RC_NEAR, RC_DEFERRED per row of the
  lattice: the number of unstable sites, scratch of the weakest-site search (the
  number of sites within sc[DELTA] of threshold), the number of deferred updates
  (below). A branchy full argmax per avalanche cost as much as several
  update passes; a vectorised count per row and a scan of the few rows with
  candidates cost a fraction of one.
* ``row_bounds``, float64, RB_DEFERRED + 2P rows: [RB_BOUND] an upper bound on each row's
  largest stored stress (grown by each update's largest kick, re-tightened
  whenever a row is read anyway); [RB_G_MAX] and [RB_G_ABSMAX] the largest value and the
  largest magnitude of each propagator row. A row whose bound is
  below threshold can hold no unstable site, so updates and searches skip
  its bookkeeping. Derived data, never part of a checkpoint: a restored
  state starts from +inf (unknown), which the first update of each row
  tightens.
  From RB_DEFERRED on, in pairs: the deferred updates of the row (the
  propagator offset and the amplitude of each). Such a row (no unstable
  site, bound below threshold: most rows, most of the time) is not touched
  by an update; its updates are applied later, in event order, four per
  pass over the row (one load and store of the row for four updates instead
  of one each), so every stress is rounded exactly as by single updates.
  They are applied when the row is read (by an update whose bound reaches
  threshold, or a search), when P are waiting, and for every row before
  ``run_chunk`` returns (the deferral invariant, layout.py). Row bounds with
  P = 0 defer nothing: the choice on small lattices and short
  rows, where deferring was measured to cost more (``deferral_room``).
* ``sc`` [scalars] / ``ic`` [int_scalars]: float and integer scalars, indexed by
  THR, TIME, ... and NUNST, IN_AVALANCHE, ... (layout.py).
* ``G_doubled`` (not state): the propagator with each row stored twice
  (kernels.engine_propagator), so that the shifted row a source at column i2
  adds to a target row is one contiguous run.

Random stream: only ``rng.random()`` is drawn, in a fixed order per step
(waiting time, choice, eps for a yield; site for a kick; eps for a forced
yield; then, for the annealed meanfield kernel, the noise centre of the event), so a slow reference using the same Generator reproduces it exactly.
"""
from __future__ import annotations

import math

import numba as nb
import numpy as np
from llvmlite import ir
from numba.extending import intrinsic, overload

# the slots, codes and row-data layout (what each holds: layout.py)
from .layout import (  # noqa: E402,F401
    AV_DRIVE, AV_EVENTS, AV_GAMMA0, AV_S, AV_SIGMA0, AV_T0, AV_T1, AV_TIME0, AVALANCHES, B_DRIVE, B_EVENTS,
    B_GAMMA0, B_S, B_SIGMA0, B_T, B_T_ONSET, B_TIME0, BUFFER_FULL, DELTA, EVENTS, EXTREMAL, FFT_STEP,
    FIXED_RATE, FIXED_STRESS, GAMMA, IN_AVALANCHE, INT_SIGMA_DT, KICK_LIMIT, KICK_PROPAGATOR, KICK_SAME_CENTRE,
    KICK_WEAKEST, KICKS, LOADS, MAX_EVENTS, N_B, N_IC, N_ROW_COUNTS, N_SC, NBUF, NOT_FINITE, NTRACE, NUNST, NY,
    RB_BOUND, RB_DEFERRED, RB_G_ABSMAX, RB_G_MAX, RC_DEFERRED, RC_NEAR, RC_UNSTABLE, REASON, REST, SBASE,
    STRAIN_LIMIT, THR, TIME)

REASONS = {REST: "at rest past the strain target", STRAIN_LIMIT: "strain limit reached",
           BUFFER_FULL: "avalanche buffer full", MAX_EVENTS: "event budget of the call used",
           KICK_LIMIT: "kick limit reached without triggering an avalanche",
           FFT_STEP: "a time step is waiting for its FFT batch update",
           NOT_FINITE: "no stable site has a finite stress"}


# Numba maps a negative signed index i to i + size, element by element. For an index it cannot
# prove non-negative (a row offset plus k) that select turned the contiguous propagator loads of
# every row into gathers: 2.5x slower at 2D L = 128 float64, 4x in float32. An unsigned index
# has no wraparound, so every row loop indexes with _unsigned(offset + k).
_unsigned = np.uint64

_opts = dict(cache=True, nogil=True, fastmath=False, error_model="numpy")
# Reassociation only: it lets the float32 threshold count vectorise; no contraction (FMA) and no
# finite-math assumptions, so every stress update is rounded exactly as without it.
_opts_reassoc = dict(_opts, fastmath={"reassoc"})
# Functions run per event that allocate nothing are compiled without numba's reference counting:
# with it, a function passing arrays on to a call paid an atomic incref/decref of each at every
# entry and exit, even when the call sat on a branch not taken (~60 ns per call measured here).
_no_refcount = dict(_opts, _nrt=False)
_no_refcount_reassoc = dict(_opts_reassoc, _nrt=False)


@nb.njit(**_no_refcount)
def fenwick_add(tree, i, delta):
    i += 1
    n = tree.size - 1
    while i <= n:
        tree[i] += delta
        i += i & (-i)


@nb.njit(**_no_refcount)
def fenwick_select(tree, k):
    """Index of the (k+1)-th set site in site order (0 <= k < total)."""
    n = tree.size - 1
    pos = 0
    step = 1
    while step * 2 <= n:
        step *= 2
    rem = k + 1
    while step > 0:
        nxt = pos + step
        if nxt <= n and tree[nxt] < rem:
            pos = nxt
            rem -= tree[nxt]
        step //= 2
    return pos


@nb.njit(**_no_refcount)
def unstable_sites(unst, row_counts, out):
    """The unstable sites in site order (fenwick_select(tree, k) for k = 0, 1, ...) into out; returns their number.

    A flowing state holds hundreds of them: one select per site walks the
    tree from its root (about 17 dependent loads at N = 65536), while this
    skips empty rows by their count and empty runs of 8 flags by one
    branch-free OR. (No array is made here: a view would make every caller
    pay numba's reference counting, even where the call is not taken.)
    """
    nrows = row_counts.shape[1]
    n2 = unst.size // nrows
    n8 = n2 - n2 % 8
    n = 0
    for row in range(nrows):
        if row_counts[RC_UNSTABLE, row] == 0:
            continue
        o = row * n2
        for q in range(o, o + n8, 8):
            b = _unsigned(q)
            if (unst[b] | unst[b + 1] | unst[b + 2] | unst[b + 3] | unst[b + 4] | unst[b + 5] | unst[b + 6]
                    | unst[b + 7]) != 0:
                for k in range(q, q + 8):
                    if unst[_unsigned(k)]:
                        out[n] = k
                        n += 1
        for k in range(o + n8, o + n2):
            if unst[_unsigned(k)]:
                out[n] = k
                n += 1
    return n


@nb.njit(inline="always")
def _coords(site, n1, n2):
    i0 = site // (n1 * n2)
    rem = site - i0 * n1 * n2
    i1 = rem // n2
    return i0, i1, rem - i1 * n2


@nb.njit(inline="always")
def _source_row(j0, j1, i0, i1, n0, n1):
    """Row of the propagator (index r0*n1 + r1) that target row (j0, j1) takes from a source in row (i0, i1).

    In the doubled layout that row's run for a source at column i2 starts at
    ``_row_slice(d, n2, i2)``: one contiguous run per target row. Walking (j0, j1) in
    nested loops keeps an integer division per row out of the update.
    """
    r0 = j0 - i0
    if r0 < 0:
        r0 += n0
    r1 = j1 - i1
    if r1 < 0:
        r1 += n1
    return r0 * n1 + r1


@nb.njit(inline="always")
def _row_slice(d, n2, i2):
    """Start, in the doubled propagator, of propagator row d's run for a source at column i2."""
    return d * 2 * n2 + n2 - i2


def _per_dtype(f32, f64):
    """A numba-only function of the stress array returning a constant chosen by its dtype."""
    def const(s):
        raise NotImplementedError

    @overload(const, inline="always")
    def _impl(s):
        v = f32 if s.dtype == nb.types.float32 else f64
        return lambda s: v
    return const


def _count_one(s, b):
    raise NotImplementedError


# The count is a reduction that must vectorise: with an int32 accumulator in float64, and
# with a float32 accumulator (under reassociation; a sum of 0/1 values is exact) in float32.
# Measured here: 0.90 and 0.85 of the bare axpy, against 0.65 for int32 in float32.
_count_zero = _per_dtype(np.float32(0), np.int32(0))


@overload(_count_one, inline="always")
def _count_one_impl(s, b):
    if s.dtype == nb.types.float32:
        return lambda s, b: np.float32(b)
    return lambda s, b: np.int32(b)


# twice the unit roundoff of round-to-nearest, to keep the row bounds conservative
_unit_roundoff = _per_dtype(2.0 ** -23, 2.0 ** -52)


@intrinsic
def _bits(typingctx, x):
    """The IEEE bit pattern of a float as a signed integer of the same width.

    For z >= +0 the integer order is the float order, and every z < 0 (and -0)
    maps below +0: so an integer min of bits(thr - s) over a row is <= 0 iff
    some s >= thr, and otherwise is the row's exact smallest slack. Unlike a
    float min (which numba does not vectorise here), it is a vectorised
    reduction, and as cheap as the threshold count it replaces.
    """
    w = {nb.types.float64: 64, nb.types.float32: 32}.get(x)
    if w is None:
        return None
    sig = (nb.types.int64 if w == 64 else nb.types.int32)(x)
    return sig, lambda context, builder, signature, args: builder.bitcast(args[0], ir.IntType(w))


@intrinsic
def _from_bits(typingctx, i):
    w = {nb.types.int64: 64, nb.types.int32: 32}.get(i)
    if w is None:
        return None
    sig = (nb.types.float64 if w == 64 else nb.types.float32)(i)
    ft = ir.DoubleType() if w == 64 else ir.FloatType()
    return sig, lambda context, builder, signature, args: builder.bitcast(args[0], ft)


# the largest bit pattern of a positive float: the start of a min of _bits
_bits_top = _per_dtype(np.int32(0x7FFFFFFF), np.int64(0x7FFFFFFFFFFFFFFF))


@nb.njit(inline="always")
def _row_bound(zmin, tn, u2):
    """row_bounds[RB_BOUND] from a row's min of bits(tn - s): an upper bound on its largest stress, inf if one
    is unstable."""
    if zmin <= 0:
        return np.inf
    z = np.float64(_from_bits(zmin))
    # s = tn - (tn - s) and fl(tn - s) >= z: s <= tn - z + u z; the float64 difference rounds too
    return (np.float64(tn) - z) + u2 * (z + abs(np.float64(tn)))


# deferred updates a row holds at most (pairs from row_bounds[RB_DEFERRED] on): with the update that applies
# them, four full passes
DEFERRED = 15


def _group_pass(last):
    """A pass applying four updates (offset g, amplitude a), in order, to the row at o; with ``last`` it also
    returns the row's min of bits(tn - s).

    Each stress is loaded and stored once for the four updates, and rounded
    after each as by four passes; a group of fewer is padded with amplitude 0
    (adding +-0 changes no stress). ``last`` is a constant of the compiled
    pass; it is compiled without reassociation, which would let the additions
    be regrouped, and kept a call of its own, so that the flags of a caller
    are not applied to it.
    """
    @nb.njit(**_no_refcount)
    def run(s, G_doubled, o, n2, g0, a0, g1, a1, g2, a2, g3, a3, tn):
        b0, b1, b2, b3 = s.dtype.type(a0), s.dtype.type(a1), s.dtype.type(a2), s.dtype.type(a3)
        zmin = _bits_top(s)
        for q in range(n2):
            v = s[_unsigned(o + q)] + b0 * G_doubled[_unsigned(g0 + q)]
            v = v + b1 * G_doubled[_unsigned(g1 + q)]
            v = v + b2 * G_doubled[_unsigned(g2 + q)]
            v = v + b3 * G_doubled[_unsigned(g3 + q)]
            s[_unsigned(o + q)] = v
            if last:
                zmin = min(zmin, _bits(tn - v))
        return zmin
    return run


# one pass applying four updates to a row; the _min one also returns the row's min of bits(tn - s)
_four_updates, _four_updates_min = _group_pass(False), _group_pass(True)


@nb.njit(inline="always")
def _update(row_bounds, row, i, c, g, amp):
    """The i-th update of a row: deferred (i < c) or the current one (g, amp)."""
    if i < c:
        return np.int64(row_bounds[RB_DEFERRED + 2 * i, row]), row_bounds[RB_DEFERRED + 2 * i + 1, row]
    return g, amp


@nb.njit(**_no_refcount)
def _apply_row(s, G_doubled, row_bounds, row_counts, row, n2, g, amp, tn):
    """Apply the row's deferred updates and then (g, amp) (none if g < 0); returns the min of bits(tn - s) of the
    row."""
    c = row_counts[RC_DEFERRED, row]
    n = c + (1 if g >= 0 else 0)
    o = row * n2
    # groups of 4, the short one first (padded with the offset of its first update, already in cache), so
    # that the last pass, which also takes the min, is a full one
    e = 0
    k = n % 4 if n % 4 else 4
    while True:
        g0, a0 = _update(row_bounds, row, e, c, g, amp)
        g1, a1 = _update(row_bounds, row, e + 1, c, g, amp) if k > 1 else (g0, 0.0)
        g2, a2 = _update(row_bounds, row, e + 2, c, g, amp) if k > 2 else (g0, 0.0)
        g3, a3 = _update(row_bounds, row, e + 3, c, g, amp) if k > 3 else (g0, 0.0)
        e += k
        if e >= n:
            zmin = _four_updates_min(s, G_doubled, o, n2, g0, a0, g1, a1, g2, a2, g3, a3, tn)
            break
        _four_updates(s, G_doubled, o, n2, g0, a0, g1, a1, g2, a2, g3, a3, tn)
        k = 4
    row_counts[RC_DEFERRED, row] = 0
    return zmin


@nb.njit(**_no_refcount)
def _flush_row(s, G_doubled, row_bounds, row_counts, row, n2, thr):
    """Apply the row's deferred updates, if any, before it is read; the pass re-tightens its bound."""
    if row_counts[RC_DEFERRED, row] > 0:
        tn = s.dtype.type(thr)
        row_bounds[RB_BOUND, row] = _row_bound(_apply_row(s, G_doubled, row_bounds, row_counts, row, n2, -1, 0.0, tn),
                                               tn, 2.0 * _unit_roundoff(s))


@nb.njit(**_no_refcount)
def flush_rows(s, G_doubled, row_bounds, row_counts, thr, w):
    """Apply the deferred updates of every row whose bound is at or above w (-inf: every row), before it is read."""
    nrows = row_counts.shape[1]
    n2 = s.size // nrows
    for row in range(nrows):
        if row_bounds[RB_BOUND, row] >= w:
            _flush_row(s, G_doubled, row_bounds, row_counts, row, n2, thr)


def deferral_room(N, n2):
    """How many updates a row defers on this lattice: DEFERRED, or 0 where deferring was measured to cost more.

    Short rows, or a lattice an avalanche covers, read the deferred rows again
    soon, and the calls cost more than the passes saved (the measured table is
    in docs/performance.md, section 1).
    """
    return DEFERRED if n2 >= 48 and N >= 1 << 14 else 0


def row_arrays(G_doubled, N, n2, deferred=None):
    """row_counts and row_bounds (see the module docstring) for a lattice of N sites in rows of n2, with room
    for ``deferred`` updates (None: deferral_room)."""
    if deferred is None:
        deferred = deferral_room(N, n2)
    rows = N // n2
    row_bounds = np.zeros((RB_DEFERRED + 2 * deferred, rows))
    propagator_bounds(G_doubled, n2, row_bounds)
    row_bounds[RB_BOUND] = np.inf
    return np.zeros((N_ROW_COUNTS, rows), np.int32), row_bounds


def without_deferral(row_bounds):
    """A copy of row_bounds with no room for deferred updates (P = 0): every update then passes over its row."""
    return row_bounds[:RB_DEFERRED].copy()


@nb.njit(**_opts)
def propagator_bounds(G_doubled, n2, row_bounds):
    """row_bounds[RB_G_MAX], row_bounds[RB_G_ABSMAX]: the largest value and the largest magnitude of each
    propagator row."""
    for d in range(row_bounds.shape[1]):
        o = d * 2 * n2
        hi = -np.inf
        lo = np.inf
        for k in range(n2):
            v = G_doubled[_unsigned(o + k)]
            hi = max(hi, v)
            lo = min(lo, v)
        row_bounds[RB_G_MAX, d] = hi
        row_bounds[RB_G_ABSMAX, d] = max(hi, -lo)


@nb.njit(**_opts)
def rebuild_unstable(s, unst, tree, row_counts, row_bounds, thr, conv, add):
    """Recompute the unstable set and the row bounds from scratch (initial state, FFT steps, resync).

    With ``add`` the field first takes ``conv`` (an FFT step's convolution), in the same pass.
    """
    none = np.zeros(0, np.int64)
    return _rebuild(s, unst, tree, row_counts, row_bounds, thr, conv, add, np.inf, none, s[:0])[0]


@nb.njit(**_opts_reassoc)
def _rebuild(s, unst, tree, row_counts, row_bounds, thr, conv, add, w, cidx, cval):
    """rebuild_unstable that also gathers the stable sites with s >= w into cidx/cval; returns (nunst, gathered).

    Rows with no unstable site (the vectorised slack says so) are cleared
    without a per-site branch, and only rows whose vectorised count finds a
    stable site at or above w are gathered from. The Fenwick tree is built
    from the flags: in O(N), or, when the unstable sites are sparse, by adding
    each one to the nodes above its own.
    """
    nrows = row_counts.shape[1]
    n2 = s.size // nrows
    tn = s.dtype.type(thr)
    wn = s.dtype.type(w)
    u2 = 2.0 * _unit_roundoff(s)
    n = 0
    m = 0
    cap = cidx.size
    tree[0] = 0
    for row in range(nrows):
        o = row * n2
        zmin = _bits_top(s)
        if add:
            for k in range(n2):
                v = s[_unsigned(o + k)] + conv[_unsigned(o + k)]
                s[_unsigned(o + k)] = v
                zmin = min(zmin, _bits(tn - v))
        else:
            for k in range(n2):
                zmin = min(zmin, _bits(tn - s[_unsigned(o + k)]))
        row_bounds[RB_BOUND, row] = _row_bound(zmin, tn, u2)
        c = 0
        if zmin > 0:
            for k in range(n2):
                unst[_unsigned(o + k)] = 0
                tree[_unsigned(o + k + 1)] = 0
        else:
            # branch-free, so that it vectorises: nearly every row of a flowing state holds unstable sites
            for k in range(n2):
                f = np.int32(s[_unsigned(o + k)] >= tn)
                unst[_unsigned(o + k)] = f
                tree[_unsigned(o + k + 1)] = f
                c += f
        if row_bounds[RB_BOUND, row] >= wn and m < cap:
            # a vectorised count of the stable sites at or above w finds the few rows to gather from
            q = _count_zero(s)
            for k in range(n2):
                v = s[_unsigned(o + k)]
                q += _count_one(s, (v >= wn) & (v < tn))
            if q > 0:
                for k in range(n2):
                    v = s[_unsigned(o + k)]
                    if v >= wn and v < tn and m < cap:
                        cidx[m] = o + k
                        cval[m] = v
                        m += 1
        row_counts[RC_UNSTABLE, row] = c
        n += c
    mt = tree.size - 1
    if n * 32 < mt:
        # sparse (a flowing state): tree[j + 1] holds site j's flag already, so each unstable
        # site is added to the nodes above it only; cheaper than the O(N) pass's dependent chain
        cells = cidx[m:] if cidx.size - m >= n else np.empty(n, np.int64)
        unstable_sites(unst, row_counts, cells)
        for q in range(n):
            i = cells[q] + 1
            fenwick_add(tree, i + (i & (-i)) - 1, 1)  # from the node above site j's own
    else:
        for i in range(1, mt + 1):
            p = i + (i & (-i))
            if p <= mt:
                tree[p] += tree[i]
    return n, m


@nb.njit(inline="always")  # a call per row cost 1.6x at 3D L = 32 (rows of 32 sites)
def _kernel_row(s, unst, row_counts, row_bounds, G_doubled, row, d, n2, i2, a, amp, tn, u2, P):
    """apply_kernel's work on one target row (d: the propagator row it takes); True if its unstable flags must
    be rescanned. Touches only this row's sites, bounds and counts, so rows can run on different threads."""
    g = _row_slice(d, n2, i2)
    o = row * n2
    # s_new = fl(s + fl(a G)) <= fl(B) <= B + u|B| + u|a G|, B = bound + largest kick (rounding is
    # monotone); amp < 0 (never a yield) takes the looser |amp| max|G|
    m = abs(amp) * row_bounds[RB_G_ABSMAX, d]
    B = row_bounds[RB_BOUND, row] + (amp * row_bounds[RB_G_MAX, d] if amp >= 0.0 else m)
    b = B + u2 * (abs(B) + m)
    c = row_counts[RC_DEFERRED, row]
    if b < tn and row_counts[RC_UNSTABLE, row] == 0:
        if c < P:
            row_bounds[RB_DEFERRED + 2 * c, row] = g
            row_bounds[RB_DEFERRED + 2 * c + 1, row] = amp
            row_counts[RC_DEFERRED, row] = c + 1
            row_bounds[RB_BOUND, row] = b
        elif c == 0:  # P = 0
            for k in range(n2):
                s[_unsigned(o + k)] += a * G_doubled[_unsigned(g + k)]
            row_bounds[RB_BOUND, row] = b
        else:
            row_bounds[RB_BOUND, row] = _row_bound(
                _apply_row(s, G_doubled, row_bounds, row_counts, row, n2, g, amp, tn), tn, u2)
        return False
    if c == 0:
        zmin = _bits_top(s)
        for k in range(n2):
            new = s[_unsigned(o + k)] + a * G_doubled[_unsigned(g + k)]
            s[_unsigned(o + k)] = new
            zmin = min(zmin, _bits(tn - new))
    else:
        zmin = _apply_row(s, G_doubled, row_bounds, row_counts, row, n2, g, amp, tn)
    row_bounds[RB_BOUND, row] = _row_bound(zmin, tn, u2)
    if zmin > 0 and row_counts[RC_UNSTABLE, row] == 0:
        return False
    # most such rows hold an unstable site that stays unstable: a vectorised
    # comparison with the flags skips them before the branchy update
    mm = _count_zero(s)
    for k in range(n2):
        mm += _count_one(s, (s[_unsigned(o + k)] >= tn) != (unst[_unsigned(o + k)] != 0))
    return mm != 0


@nb.njit(inline="always")
def _rescan_row(s, unst, tree, row_counts, row, n2, tn, nunst):
    """The unstable flags of one row from its stresses, with the Fenwick tree and the counts; returns nunst."""
    o = row * n2
    for k in range(n2):
        now = 1 if s[_unsigned(o + k)] >= tn else 0
        if now != unst[_unsigned(o + k)]:
            unst[_unsigned(o + k)] = now
            if now:
                fenwick_add(tree, o + k, 1)
                row_counts[RC_UNSTABLE, row] += 1
                nunst += 1
            else:
                fenwick_add(tree, o + k, -1)
                row_counts[RC_UNSTABLE, row] -= 1
                nunst -= 1
    return nunst


# Lattices from this many sites split an event's rows over numba's threads when engine.threads > 1
# (interface.run_chunk decides). Measured here (docs/performance.md, section 1c), 2 threads against 1:
# 0.8-1.1x at 2D L = 256 and 3D L = 32, where the launch of the threads and the serial part of an event
# weigh as much as the half of the pass saved; 1.4-1.8x from 3D L = 48 (110592 sites) up.
PARALLEL_MIN_SITES = 100_000


@nb.njit(parallel=True, cache=True, nogil=True, fastmath={"reassoc"}, error_model="numpy")
def _kernel_rows_parallel(s, unst, row_counts, row_bounds, G_doubled, n0, n1, n2, i0, i1, i2, a, amp, tn, u2, P):
    """_kernel_row over every row, the rows shared among the threads; each row's rescan flag in RC_NEAR (a
    scratch row: weakest_stable writes it before it reads it)."""
    for row in nb.prange(n0 * n1):
        j0 = row // n1
        j1 = row - j0 * n1
        d = _source_row(j0, j1, i0, i1, n0, n1)
        row_counts[RC_NEAR, row] = np.int32(_kernel_row(s, unst, row_counts, row_bounds, G_doubled, row, d, n2, i2,
                                                        a, amp, tn, u2, P))


@nb.njit(**_no_refcount_reassoc)
def apply_kernel(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, site, amp, thr, nunst):
    """s_j += amp * G(j - site) for every j, in one pass that also updates the unstable set.

    ``thr`` is the threshold after the update. Each target row takes one
    contiguous slice of the doubled propagator. row_bounds[RB_BOUND, row] bounds the row's
    largest stress from above; it grows by the row's largest kick (plus the
    rounding margin), and while it stays below threshold and the row holds no
    unstable site (about 85% of rows in the stationary state at L = 128) the
    update is only noted in the row's deferred list (see the module
    docstring), applied with the row's next ones. Other rows apply their
    deferred updates and this one, and take in the same pass the min of
    bits(thr - s) (see ``_bits``): it says whether a site is at or past
    threshold and re-tightens the bound; they are rescanned for set changes
    only if some site is unstable now or was before.

    apply_kernel_threaded is the same update with the rows shared among threads.
    """
    i0, i1, i2 = _coords(site, n1, n2)
    a = s.dtype.type(amp)
    tn = s.dtype.type(thr)
    u2 = 2.0 * _unit_roundoff(s)
    P = (row_bounds.shape[0] - RB_DEFERRED) // 2
    for j0 in range(n0):
        for j1 in range(n1):
            row = j0 * n1 + j1
            d = _source_row(j0, j1, i0, i1, n0, n1)
            if _kernel_row(s, unst, row_counts, row_bounds, G_doubled, row, d, n2, i2, a, amp, tn, u2, P):
                nunst = _rescan_row(s, unst, tree, row_counts, row, n2, tn, nunst)
    return nunst


@nb.njit(**_no_refcount_reassoc)
def apply_kernel_threaded(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, site, amp, thr, nunst):
    """apply_kernel with the rows shared among numba's threads.

    Each row's work is apply_kernel's (_kernel_row), so every stress, bound and
    deferred list is bitwise the same; the few rows to rescan are rescanned after,
    in row order, because the Fenwick tree is the one structure rows share.
    Only the entry points of ``threaded()`` call it: a caller of a parallel
    function cannot be cached by numba (0.68), and the one-thread path must stay cached.
    """
    i0, i1, i2 = _coords(site, n1, n2)
    tn = s.dtype.type(thr)
    P = (row_bounds.shape[0] - RB_DEFERRED) // 2
    _kernel_rows_parallel(s, unst, row_counts, row_bounds, G_doubled, n0, n1, n2, i0, i1, i2, s.dtype.type(amp), amp,
                          tn, 2.0 * _unit_roundoff(s), P)
    for row in range(n0 * n1):
        if row_counts[RC_NEAR, row] != 0:
            nunst = _rescan_row(s, unst, tree, row_counts, row, n2, tn, nunst)
    return nunst


@nb.njit(**_no_refcount)
def argmax_stable(s, unst):
    """Index of the largest stored stress among stable sites (-1 if none): a full scan."""
    best = -1
    bv = -np.inf
    for j in range(s.size):
        if unst[j] == 0 and s[j] > bv:
            bv = s[j]
            best = j
    return best


@nb.njit(**_no_refcount_reassoc)
def weakest_stable(s, unst, row_counts, row_bounds, G_doubled, sc):
    """argmax_stable, searching only the rows with a site within sc[DELTA] of threshold.

    A vectorised count per row finds those rows (rows whose bound row_bounds[RB_BOUND] is
    below the level are skipped unread); every stable site with
    s >= thr - DELTA lies in them, so a maximum found there at or above that
    level is the global one (the same index as a full scan). DELTA doubles
    until some row qualifies and shrinks when many do.
    """
    nrows = row_counts.shape[1]
    n2 = s.size // nrows
    thr = sc[THR]
    while True:
        w = s.dtype.type(thr - sc[DELTA])
        ncand = 0
        for row in range(nrows):
            if row_bounds[RB_BOUND, row] < w:
                row_counts[RC_NEAR, row] = 0
                continue
            _flush_row(s, G_doubled, row_bounds, row_counts, row, n2, thr)
            o = row * n2
            c = _count_zero(s)
            for k in range(n2):
                c += _count_one(s, s[_unsigned(o + k)] >= w)
            row_counts[RC_NEAR, row] = np.int32(c)
            if c > row_counts[RC_UNSTABLE, row]:  # a stable candidate (unstable sites are above w too)
                ncand += 1
        if ncand > 0:
            break
        if not sc[DELTA] <= 4.0:  # also a nan DELTA (a damaged state): the full scan ends the search
            flush_rows(s, G_doubled, row_bounds, row_counts, thr, -np.inf)
            return argmax_stable(s, unst)
        sc[DELTA] = max(sc[DELTA] * 4.0, 1e-13)  # DELTA = 0 would never grow
    best = -1
    bv = -np.inf
    for row in range(nrows):
        if row_counts[RC_NEAR, row] > row_counts[RC_UNSTABLE, row]:
            o = row * n2
            mx = -np.inf
            for k in range(n2):
                j = _unsigned(o + k)
                mx = max(mx, s[j])
                if unst[j] == 0 and s[j] > bv:
                    bv = s[j]
                    best = o + k
            row_bounds[RB_BOUND, row] = mx
    if ncand > 4:
        sc[DELTA] = max(sc[DELTA] * 0.5, 1e-13)
    return best


@nb.njit(**_no_refcount)
def _mark_unstable(unst, tree, row_counts, j, ic):
    if unst[j] == 0:
        unst[j] = 1
        fenwick_add(tree, j, 1)
        row_counts[RC_UNSTABLE, j // (unst.size // row_counts.shape[1])] += 1
        ic[NUNST] += 1


@nb.njit(**_no_refcount)
def _annealed_self(s, sc, site, amp):
    """The deterministic part of the meanfield event: -amp at ``site``, +amp/(N-1) at every other site.

    The uniform part is a threshold shift; the stored mean then moves by
    -amp/(N-1), which SBASE follows so that Sigma = SBASE + 1 - thr holds.
    """
    N = s.size
    s[site] -= s.dtype.type(amp * (1.0 + 1.0 / (N - 1)))
    sc[THR] -= amp / (N - 1)
    sc[SBASE] -= amp / (N - 1)


@nb.njit(**_no_refcount)
def _apply_event(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, site, amp, fixed_strain,
                 annealed):
    """Apply the propagator of an event of amplitude ``amp`` at ``site`` (a yield or a kick).

    ``annealed`` (meanfield kernel): G_doubled holds a zero-sum random field eta; the
    event kernel is -1 at ``site``, +1/(N-1) at every other site, plus
    eta(r - R) for a centre R drawn per event, so each event kicks every site
    by a fresh, spatially unstructured random amount (Hebraud-Lequeux).
    """
    if annealed:
        R = int(rng.random() * s.size)
        _flush_row(s, G_doubled, row_bounds, row_counts, site // n2, n2, sc[THR])
        _annealed_self(s, sc, site, amp)
        site = R
    if fixed_strain:
        sc[THR] += amp / s.size
    ic[NUNST] = apply_kernel(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, site, amp, sc[THR],
                             ic[NUNST])


@nb.njit(**_no_refcount)
def _plastic_event(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, site, dg,
                   fixed_strain, annealed, trace):
    gpl[site] += dg
    _apply_event(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, site, dg, fixed_strain,
                 annealed)
    sc[GAMMA] += dg
    ic[EVENTS] += 1
    if ic[NTRACE] < trace.size:
        trace[ic[NTRACE]] = site
    ic[NTRACE] += 1
    if ic[IN_AVALANCHE] == 1:
        if ic[AV_EVENTS] == 0:
            sc[AV_T0] = sc[TIME]
        sc[AV_T1] = sc[TIME]
        sc[AV_S] += dg
        ic[AV_EVENTS] += 1


@nb.njit(**_no_refcount)
def _sigma(sc):
    return sc[SBASE] + 1.0 - sc[THR]


@nb.njit(**_no_refcount)
def _start_avalanche(sc, ic, drive):
    ic[IN_AVALANCHE] = 1
    ic[AV_EVENTS] = 0
    sc[AV_S] = 0.0
    sc[AV_T0] = sc[TIME]
    sc[AV_T1] = sc[TIME]
    sc[AV_SIGMA0] = _sigma(sc)
    sc[AV_DRIVE] = drive
    sc[AV_GAMMA0] = sc[GAMMA]
    sc[AV_TIME0] = sc[TIME]


@nb.njit(**_opts)
def _top_up(s, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, n_target):
    """fixed_rate: raise Sigma until n_target sites are unstable (never lowers it).

    One missing site: the weakest stable site is brought to threshold. k > 1
    missing (after a time step): the threshold goes to the k-th weakest stable
    site, which is the same as k single loads.
    """
    k = n_target - ic[NUNST]
    if k <= 0:
        return
    if k <= 16:
        # a few single loads: each one pass, cheaper than a selection over the whole lattice
        for _ in range(k):
            j = weakest_stable(s, unst, row_counts, row_bounds, G_doubled, sc)
            if j < 0:
                return
            sc[THR] = s[j]
            _mark_unstable(unst, tree, row_counts, j, ic)
            ic[LOADS] += 1
        return
    # k-th weakest stable site: gather the stable stresses within DELTA of threshold (a vectorised
    # count first sizes the gathering; DELTA grows until there are at least k), then partition
    # only those, instead of the whole lattice.
    thr = sc[THR]
    delta = max(sc[DELTA], 1e-12)
    nrows = row_counts.shape[1]
    n2 = s.size // nrows
    while True:
        w = s.dtype.type(thr - delta)
        flush_rows(s, G_doubled, row_bounds, row_counts, thr, w)
        m = 0
        for row in range(nrows):
            if row_bounds[RB_BOUND, row] >= w:
                o = row * n2
                for k2 in range(n2):
                    m += np.int32(s[_unsigned(o + k2)] >= w)
        m -= ic[NUNST]
        if m >= k or not delta <= 8.0:
            break
        delta *= 4.0
    cidx = np.empty(max(m, 1), np.int64)
    cval = np.empty(max(m, 1))
    m = 0
    for row in range(nrows):
        if row_bounds[RB_BOUND, row] >= w:
            o = row * n2
            for k2 in range(n2):
                j = _unsigned(o + k2)
                if unst[j] == 0 and s[j] >= w:
                    cidx[m] = o + k2
                    cval[m] = s[j]
                    m += 1
    if m > 0:
        _load_to_kth(unst, tree, row_counts, sc, ic, cidx, cval, m, min(k, m))


@nb.njit(**_opts)
def _load_to_kth(unst, tree, row_counts, sc, ic, cidx, cval, m, k):
    """Raise Sigma until the k-th largest of m candidates (every stable site at or above it among them) is unstable.

    The same as k single loads of the weakest stable site, in one selection.
    """
    t = np.partition(cval[:m], m - k)[m - k]
    sc[THR] = t
    for i in range(m):
        if cval[i] >= t:
            _mark_unstable(unst, tree, row_counts, cidx[i], ic)
    ic[LOADS] += k


@nb.njit(**_opts)
def _at_rest(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, kind, kick, A, eps,
             fixed_strain, annealed, n_target, max_kicks, buf, rest_target, limit_target, trace):
    """Nothing is unstable: close the avalanche, check the stop conditions, restart the dynamics.

    Returns 0 when the dynamics goes on, else the stop code.
    """
    N = s.size
    if kind == FIXED_RATE:
        # the driven steady state never rests: load until the target fraction is unstable
        if ic[IN_AVALANCHE] == 0:
            _start_avalanche(sc, ic, 0.0)
        _top_up(s, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, n_target)
        if ic[NUNST] == 0:
            ic[REASON] = STRAIN_LIMIT
            return STRAIN_LIMIT
        return 0
    if ic[IN_AVALANCHE] == 1:
        r = ic[NBUF]
        buf[r, B_S] = sc[AV_S]
        buf[r, B_T] = sc[AV_T1] - sc[AV_T0]
        buf[r, B_SIGMA0] = sc[AV_SIGMA0]
        buf[r, B_DRIVE] = sc[AV_DRIVE]
        buf[r, B_EVENTS] = ic[AV_EVENTS]
        buf[r, B_GAMMA0] = sc[AV_GAMMA0]
        buf[r, B_TIME0] = sc[AV_TIME0]
        buf[r, B_T_ONSET] = sc[AV_T1] - sc[AV_TIME0]
        ic[NBUF] += 1
        ic[AVALANCHES] += 1
        ic[IN_AVALANCHE] = 0
    if sc[GAMMA] >= rest_target:
        ic[REASON] = REST
        return REST
    if sc[GAMMA] >= limit_target:
        ic[REASON] = STRAIN_LIMIT
        return STRAIN_LIMIT
    if ic[NBUF] >= buf.shape[0]:
        ic[REASON] = BUFFER_FULL
        return BUFFER_FULL
    if kind == EXTREMAL:
        j = weakest_stable(s, unst, row_counts, row_bounds, G_doubled, sc)
        if j < 0:
            ic[REASON] = NOT_FINITE
            return NOT_FINITE
        xmin = sc[THR] - s[j]
        sc[THR] = s[j]
        ic[LOADS] += 1
        _start_avalanche(sc, ic, xmin)
        _mark_unstable(unst, tree, row_counts, j, ic)
    elif kick == KICK_WEAKEST:
        j = weakest_stable(s, unst, row_counts, row_bounds, G_doubled, sc)
        if j < 0:
            ic[REASON] = NOT_FINITE
            return NOT_FINITE
        _start_avalanche(sc, ic, sc[THR] - s[j])
        e = eps * (2.0 * rng.random() - 1.0)
        dg = (s[j] + 1.0 - sc[THR]) + e
        _plastic_event(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, j, dg,
                       fixed_strain, annealed, trace)
        ic[KICKS] += 1
    else:
        if kick == KICK_SAME_CENTRE and not annealed:
            nk = same_centre_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A,
                                   max_kicks)
        else:
            nk = random_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A, annealed,
                              max_kicks)
        if nk < 0:
            ic[REASON] = KICK_LIMIT
            return KICK_LIMIT
        ic[KICKS] += nk
        _start_avalanche(sc, ic, nk)
    return 0


@nb.njit(**_no_refcount)
def random_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A, annealed, max_kicks):
    """SPEC §2(a): kicks sigma_j += A G(r_j - r_i), each at its own uniformly random centre i, until a site is unstable.

    One rng.random() per kick draws its centre, before the kick (the annealed
    meanfield kernel then draws its noise centre, as for any event). Returns
    the number of kicks, or -1 if ``max_kicks`` were not enough.
    """
    N = s.size
    nk = 0
    while ic[NUNST] == 0:
        if nk >= max_kicks:
            return -1
        i = int(rng.random() * N)
        _apply_event(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, i, A, False, annealed)
        nk += 1
    return nk


@nb.njit(**_no_refcount)
def same_centre_kicks(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, A, max_kicks):
    """The variant ``kick = propagator_same_centre``: one random centre kicked again and again until a site is unstable.

    Not the paper's rule (docs/model.md gives its measured effect). The n
    repeats are found in one pass (``kicks_needed``) and applied as one kick of
    amplitude n A (a pass that rounding leaves just short is followed by
    another). Returns the number of kicks n, or -1 past ``max_kicks`` passes.
    """
    i = int(rng.random() * s.size)
    nk = 0
    passes = 0
    flush_rows(s, G_doubled, row_bounds, row_counts, sc[THR], -np.inf)
    while ic[NUNST] == 0:
        n = kicks_needed(s, G_doubled, n0, n1, n2, i, A, sc[THR])
        if n < 0 or passes >= max_kicks:
            return -1
        _apply_event(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, i, n * A, False, False)
        nk += n
        passes += 1
    return nk


@nb.njit(**_no_refcount)
def kicks_needed(s, G_doubled, n0, n1, n2, site, A, thr):
    """Smallest n such that n kicks of amplitude A at ``site`` bring some site to threshold (-1: never)."""
    i0, i1, i2 = _coords(site, n1, n2)
    best = np.inf
    for j0 in range(n0):
        for j1 in range(n1):
            g = _row_slice(_source_row(j0, j1, i0, i1, n0, n1), n2, i2)
            o = (j0 * n1 + j1) * n2
            for k in range(n2):
                G = G_doubled[_unsigned(g + k)]
                if G > 0:
                    v = (thr - s[_unsigned(o + k)]) / (A * G)
                    if v < best:
                        best = v
    if not best < 9.0e15:
        return -1
    return max(1, int(math.ceil(best)))


# --- time-stepped dynamics -------------------------------------------------
# Every unstable site yields with probability dt per step, all with the
# dgamma of the stress at the start of the step. A step with at least
# ``fft_threshold`` yields is handed back to Python (FFT_STEP) to be applied
# as one convolution (engine/fft.py), then finished by ``finish_fft_step``.

@nb.njit(**_no_refcount)
def _select_yields(s, unst, tree, row_counts, sc, ic, rng, dt, eps, annealed, ysite, ydg, ycentre):
    """Draw the yields of one step; ``ycentre`` is the noise centre of each (annealed meanfield)."""
    n = ic[NUNST]
    N = s.size
    ny = 0
    thr = sc[THR]
    # hundreds of unstable sites (flowing): one scan of the row counts and flag words lists them;
    # the few of a quasi-static avalanche: a select each (one step per tree level) is cheaper
    scan = n * 16 >= row_counts.shape[1] + N // 64
    if scan:
        unstable_sites(unst, row_counts, ysite)
    for k in range(n):
        # ny <= k: the yields are compacted into the same buffer, in site order
        j = ysite[k] if scan else fenwick_select(tree, k)
        if rng.random() < dt:
            e = eps * (2.0 * rng.random() - 1.0)
            ysite[ny] = j
            ydg[ny] = (s[j] + 1.0 - thr) + e
            ycentre[ny] = int(rng.random() * N) if annealed else j
            ny += 1
    return ny


@nb.njit(**_no_refcount)
def _step_bookkeeping(sc, ic, dt, ny, total):
    """Time and avalanche counters of a step whose ny yields (sum ``total``) are applied."""
    if ic[IN_AVALANCHE] == 1 and ny > 0:
        if ic[AV_EVENTS] == 0:
            sc[AV_T0] = sc[TIME]
        sc[AV_T1] = sc[TIME]
        sc[AV_S] += total
        ic[AV_EVENTS] += ny
    sc[GAMMA] += total
    ic[EVENTS] += ny


@nb.njit(**_no_refcount)
def _account_yields(s, gpl, sc, ysite, ydg, ny, annealed):
    """Plastic strain of a step's yields (and the meanfield self terms); returns their sum of dgamma."""
    total = 0.0
    for k in range(ny):
        j = ysite[k]
        gpl[j] += ydg[k]
        total += ydg[k]
        if annealed:
            _annealed_self(s, sc, j, ydg[k])
    return total


@nb.njit(**_no_refcount)
def _time_step(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, eps, fixed_strain,
               annealed, dt, fft_threshold, ysite, ydg, ycentre):
    """One time step; returns True (nothing applied yet) when it is left to the FFT batch."""
    ny = _select_yields(s, unst, tree, row_counts, sc, ic, rng, dt, eps, annealed, ysite, ydg, ycentre)
    sc[INT_SIGMA_DT] += _sigma(sc) * dt
    if ny >= fft_threshold:
        ic[NY] = ny
        return True
    total = _account_yields(s, gpl, sc, ysite, ydg, ny, annealed)
    for k in range(ny):
        if fixed_strain:
            sc[THR] += ydg[k] / s.size
        ic[NUNST] = apply_kernel(s, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, ycentre[k], ydg[k],
                                 sc[THR], ic[NUNST])
    _step_bookkeeping(sc, ic, dt, ny, total)
    sc[TIME] += dt
    return False


@nb.njit(**_opts)
def run_chunk(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng,
              kind, kick, A, eps, fixed_strain, annealed, n_target, max_kicks,
              buf, rest_target, limit_target, max_events, trace,
              stepped, dt, fft_threshold, ysite, ydg, ycentre):
    """Advance until a stop condition; return its code (REST, STRAIN_LIMIT, ...).

    Targets are in units of total plastic strain sum_i gamma_pl_i (= N gamma).
    REST: at rest with GAMMA >= rest_target. STRAIN_LIMIT: GAMMA >= limit_target even
    mid-avalanche (flowing states never rest).

    ``stepped`` False: exact Gillespie dynamics (the stepped arguments are
    unused). True: time steps of ``dt`` (see below); returns FFT_STEP with
    ic[NY] yields drawn into ysite/ydg/ycentre when a step has at least
    ``fft_threshold`` yields.
    """
    ev0 = ic[EVENTS]
    while True:
        if ic[EVENTS] - ev0 >= max_events:
            code = MAX_EVENTS
            break
        if ic[NUNST] == 0:
            code = _at_rest(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, kind, kick,
                            A, eps, fixed_strain, annealed, n_target, max_kicks, buf, rest_target, limit_target, trace)
            if code:
                break
            continue
        if sc[GAMMA] >= limit_target:
            code = STRAIN_LIMIT
            break
        if stepped:
            if _time_step(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, eps,
                          fixed_strain, annealed, dt, fft_threshold, ysite, ydg, ycentre):
                code = FFT_STEP
                break
        else:
            # --- one Gillespie event: every unstable site yields at rate 1 ---
            n = ic[NUNST]
            wait = -math.log1p(-rng.random()) / n
            sc[INT_SIGMA_DT] += _sigma(sc) * wait
            sc[TIME] += wait
            site = fenwick_select(tree, int(rng.random() * n))
            e = eps * (2.0 * rng.random() - 1.0)
            dg = (s[site] + 1.0 - sc[THR]) + e
            _plastic_event(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, n0, n1, n2, sc, ic, rng, site, dg,
                           fixed_strain, annealed, trace)
        if kind == FIXED_RATE:
            _top_up(s, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, n_target)
    ic[REASON] = code
    flush_rows(s, G_doubled, row_bounds, row_counts, sc[THR], -np.inf)  # the deferral invariant (layout.py)
    return code


@nb.njit(**_opts)
def scatter_sources(field, ycentre, ydg, ny):
    """Add an FFT batch's sources to a zero field: dgamma at each event's centre."""
    for k in range(ny):
        field[ycentre[k]] += ydg[k]


@nb.njit(**_opts)
def finish_fft_step(s, gpl, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, conv, ysite, ydg, dt, kind,
                    fixed_strain, annealed, n_target, win):
    """Apply a step's convolution ``conv`` (= K * sources) and finish the step.

    fixed_rate: the top-up's candidates (stable sites within win[0] of
    threshold) are gathered by the same pass into ysite/ydg, free once the
    step's yields are accounted; win[0] adapts so that they hold the k sites
    needed (else the top-up searches on its own). Same result either way.
    """
    ny = ic[NY]
    total = _account_yields(s, gpl, sc, ysite, ydg, ny, annealed)
    if fixed_strain:
        sc[THR] += total / s.size
    _step_bookkeeping(sc, ic, dt, ny, total)
    sc[TIME] += dt
    ic[NY] = 0
    w = sc[THR] - win[0] if kind == FIXED_RATE else np.inf
    n, m = _rebuild(s, unst, tree, row_counts, row_bounds, sc[THR], conv, True, w, ysite, ydg)
    ic[NUNST] = n
    if kind != FIXED_RATE:
        return
    k = n_target - n
    if k > 16:
        if k <= m < ysite.size:  # a full buffer may have left candidates out
            _load_to_kth(unst, tree, row_counts, sc, ic, ysite, ydg, m, k)
            if m > 16 * k:
                win[0] *= 0.5
            return
        win[0] *= 4.0
    _top_up(s, unst, tree, row_counts, row_bounds, G_doubled, sc, ic, n_target)


@nb.njit(**_opts)
def bare_loop(s, G_doubled, n0, n1, n2, sites, amp):
    """Yardstick for benchmarks: only add the shifted propagator (the engine's row walk), no dynamics or bookkeeping."""
    a = s.dtype.type(amp)
    for site in sites:
        i0, i1, i2 = _coords(site, n1, n2)
        for j0 in range(n0):
            for j1 in range(n1):
                g = _row_slice(_source_row(j0, j1, i0, i1, n0, n1), n2, i2)
                o = (j0 * n1 + j1) * n2
                for k in range(n2):
                    s[_unsigned(o + k)] += a * G_doubled[_unsigned(g + k)]


_THREADED = {}


def threaded():
    """The entry points (run_chunk, finish_fft_step) compiled again with apply_kernel_threaded for apply_kernel:
    one realisation's event updates on numba's threads (engine.threads > 1; interface.run_chunk sets the count).

    Every engine function that calls apply_kernel, directly or through another, is recompiled from its own
    source with that one name rebound, so the two variants cannot drift apart; the one-thread functions are
    untouched and stay cached. The copies are not cached (a caller of a parallel function cannot be, see
    apply_kernel_threaded): the first call in a process compiles them (tens of seconds).
    """
    if not _THREADED:
        import types
        mod = globals()
        swap = {"apply_kernel": apply_kernel_threaded}

        def calls_kernel(name, seen):
            f = mod.get(name)
            if name == "apply_kernel":
                return True
            if not isinstance(f, nb.core.registry.CPUDispatcher) or name in seen:
                return False
            seen.add(name)
            return any(calls_kernel(n, seen) for n in f.py_func.__code__.co_names)

        chain = [n for n, f in mod.items() if isinstance(f, nb.core.registry.CPUDispatcher)
                 and n != "apply_kernel" and calls_kernel(n, set())]
        scope = dict(mod)
        for n in chain:
            f = mod[n].py_func
            opts = {k: v for k, v in mod[n].targetoptions.items() if k != "nopython"} | {"cache": False}
            g = types.FunctionType(f.__code__, scope, f.__name__, f.__defaults__, f.__closure__)
            swap[n] = nb.njit(**opts)(g)
        scope.update(swap)  # the copies resolve their callees in this scope when they compile
        _THREADED.update(swap)
    return _THREADED
