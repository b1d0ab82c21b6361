"""The deferred far field: exact event-driven dynamics that touches far fewer than N sites per event.

The same Gillespie process as ``core.run_chunk`` (same unstable set, chosen site and waiting time at every
event; stresses equal to rounding), organised so that most of an event's propagator is applied later, to
the whole lattice at once, by one FFT. ``engine.far_field`` (scene.py) chooses it; docs/performance.md
(section 1b) has the measured cost and docs/architecture.md the place in the run.

Split of each event's propagator G(r), r = target - source (periodic, per axis |r_a| the shorter way):

* near box |r_a| <= R on every axis: applied at once, site by site, to every site of the box;
* far field G_far = G outside the box: applied at once only to the *exact* sites (below); for every other
  site it is *deferred*: the batch keeps (source, amplitude) of its events, and one FFT convolution of
  G_far with the batch's sources applies them all (``flush``) after at most ``F`` events.

Bounds. The lattice is cut into patches of b x b (x b) sites. For each patch q the batch keeps
B[0, q] = sum_e amp_e G_far(c_q - i_e), the deferred sum at the patch's centre site c_q (exact, signed), and
B[1, q] = sum_e |amp_e| Var(c_q - i_e), where Var(r) = max_w |G_far(r + w) - G_far(r)| over the offsets w of
the patch's sites from its centre. Every deferred sum D_j of a site j of q then lies in
B[0, q] -+ B[1, q]; the variation of G_far over a patch decays one power of r faster than G_far itself, so
far from the batch's events the bound is much tighter than a sum of largest kicks. A site j is left deferred
only while

    s_j + B[0, q] + (1 + 2e-9) B[1, q] + m < thr,   m = c * sum_e |amp_e| + 8 u (|thr| + 2),

where c (``fft_error_coefficient``, plus the rounding of the centre sums) bounds the FFT's rounding per unit
of sum |amp|, and the u terms the rounding of the bookkeeping and of the final add; 2e-9 covers the
rounding of the non-negative sum B[1]. Such a site is stable at this event in exact arithmetic and after
the flush in floating point. Every other site is *exact*: it is caught up (its deferred sum formed
directly, one term per batch event) and from then on takes every event's whole propagator at once, as in
the direct path, so its unstable flag is decided on its current stress. Unstable sites are always exact.
An exact site keeps the far field the batch has given it (``eacc``); every ``sweep`` events, a stable one
whose stress without it lies below the limit by ``redefer`` times its patch's departure bound (and the centre
sum) has it taken back out and is deferred again, so that the flush gives it once more with the rest: a
site that yielded, or one a loose bound caught up, stops costing an update at every event.
A patch is scanned only when its largest stored stress plus its bound reaches the threshold; it then
catches up its sites within ``headroom`` times its departure bound.

Tables. G is exactly symmetric under each axis flip and the x-y swap (kernels.symmetrised), so exact updates
and catch-ups read one folded table (``fold``: 1/8 of the lattice in 2D, 1/16 in 3D) that stays in cache,
the very values the direct path reads from the full one; the near box reads its own dense table. A catch-up
forms its terms' table indices first (the batch's events are kept by column, and the near box's terms index
a 0.0 appended to the folded table) and gathers after, so that its loads are independent of one another. The bound
tables (the centre kick and departure bound of every patch centre, phase by phase) are float32 (the centre
kick's rounding is added to the departure bound, rounded up) and folded over the row axes. The bound pass is
a count that vectorises and lists the patch rows it found at threshold; only those are scanned.

The weakest-site search (extremal loads, fixed-rate top-ups, weakest kicks) takes the smallest x among
exact stable sites and catches up every deferred site whose lower bound thr - s_j - B[0] - B[1] - m on x
could be at or below it: the site found is the one a full scan of the current field finds.

At every flush (one row-major pass) each exact site keeps its value (it has all its updates), every
deferred site takes fl(s_j + conv_j), and a flushed site that lands at or above threshold is counted as a
bound violation
(``F_VIOLATIONS``; the driver raises BoundViolation). Every call of ``run_chunk`` below ends with a flush
(the deferral invariant of layout.py): between calls the stress field is the current one and a checkpoint
is as before. Supported: extremal, fixed stress with kick = propagator or weakest, fixed rate; exact
dynamics; eshelby or laplacian kernel; 2D and 3D; float64 and float32 stress (the FFT is float64 either
way). Refused (scene.far_field_unsupported): stepped/auto dynamics, the meanfield kernel, the
propagator_same_centre kick, odd L (G(r) = G(L - r) is what the folded table rests on).

A batch flushes when the next event's expected cost, in the nanosecond prices of PRICES (exact updates and
catch-up terms grow with the batch), exceeds the batch's mean cost per event with the flush's price included.
"""
from __future__ import annotations

import math
import time

import numba as nb
import numpy as np
from llvmlite import ir
from numba.core import cgutils
from numba.extending import intrinsic

from ..scene import far_field_unsupported  # the rule is the settings' (scene.validate refuses by it)
from . import core, fft
from .core import (_coords, _mark_unstable, _no_refcount, _opts, _sigma, _source_row, _start_avalanche, _unsigned,
                   fenwick_add, fenwick_select)
from .layout import (AV_DRIVE, AV_EVENTS, AV_S, AV_T0, AV_T1, AVALANCHES, B_DRIVE, B_EVENTS, B_GAMMA0, B_S,
                     B_SIGMA0, B_T, B_T_ONSET, B_TIME0, BUFFER_FULL, EVENTS, EXTREMAL, FIXED_RATE, GAMMA,
                     IN_AVALANCHE, KICK_LIMIT, KICK_PROPAGATOR, KICK_WEAKEST, KICKS, LOADS, MAX_EVENTS, NBUF,
                     NOT_FINITE, NTRACE, NUNST, RB_BOUND, REASON, REST, RC_UNSTABLE, STRAIN_LIMIT, THR, TIME,
                     AV_GAMMA0, AV_SIGMA0, AV_TIME0, INT_SIGMA_DT)

BATCH_FULL = 100  # internal return code of ff_run: the batch waits for its FFT (never seen outside this module)
VIOLATED = 101  # internal: a deferred site was found unstable (the driver raises BoundViolation)

# int state fi: slots
F_NE = 0  # exact sites listed in elist
F_NF = 1  # events in the batch
F_WORK = 2  # the batch's cost so far, in the price units of PRICES (tenths of ns): the flush rule's
F_FLUSH_NOW = 3  # 1: the cost model asks for a flush before the next event
F_KICKS = 4  # propagator kicks of the restart under way (kept across a flush in the middle of the kicks)
F_VIOLATIONS = 5  # flushed deferred sites found at or above threshold (must stay 0)
F_TOTAL_WORK = 6  # site updates since the counters were cleared (bench: updates per event)
F_CATCHUPS = 7  # sites caught up since the counters were cleared
F_FLUSHES = 8  # flushes since the counters were cleared
F_SORTED = 9  # elist[:F_SORTED] is in site order
F_APPLIES = 10  # events applied (yields and kicks) since the counters were cleared
F_EXACT_WORK = 11  # of F_TOTAL_WORK: exact-site updates
F_CATCHUP_WORK = 12  # of F_TOTAL_WORK: catch-up terms
F_BATCH_CATCHUPS = 13  # sites caught up in this batch (the flush rule's growth of the next event's cost)
F_SWEPT = 14  # events in the batch at the last re-deferral sweep (_redefer)
F_REDEFERRED = 15  # exact sites sent back to being deferred since the counters were cleared
F_CYC = 16  # cycles per phase (PHASES, in this order): the profile bench --engine prints
PHASES = ("exact", "near", "bounds", "catch-ups", "weakest", "flush pass")
N_FI = F_CYC + len(PHASES)
# geometry geo: slots
G_B0, G_B, G_R0, G_R, G_Q0, G_Q1, G_Q2, G_FMAX, G_FLUSH_COST, G_H, G_D3 = range(11)
G_P_EXACT, G_P_NEAR, G_P_BOUND, G_P_CATCH, G_P_SCAN = range(11, 16)  # prices (PRICES) of each unit of work
G_NROWS, G_ROW = 16, 17  # rows of the bound tables (folded), and their length: Q2, or 2 Q2 where doubled
G_SWEEP = 18  # events between two re-deferral sweeps of the exact list (_redefer)
N_GEO = 19
# float state ffs: slots
FS_SABS = 0  # sum of |amplitude| over the batch
FS_FFT_C = 1  # FFT rounding bound per unit of sum |amplitude| (fft_error_coefficient)
FS_U = 2  # unit roundoff of the stress dtype
FS_HEADROOM = 3  # a patch found at its bound catches up its sites within this many times the departure bound
FS_REDEFER = 4  # an exact site whose stress without this batch's far field is below threshold by more than
#   this many times its patch's departure bound (and the centre sum) goes back to being deferred
N_FS = 5

_B_SLACK = 1.0 + 2e-9  # covers the rounding of the sum of <= 2^20 non-negative bound increments (relative 2^20 u)


@intrinsic
def _cycles(typingctx):
    """The CPU's cycle counter (llvm.readcyclecounter): the phase profile the bench prints."""
    def codegen(context, builder, signature, args):
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.IntType(64), []),
                                            "llvm.readcyclecounter")
        return builder.call(fn, [])
    return nb.types.int64(), codegen


@intrinsic
def _prefetch(typingctx, arr, idx):
    """Ask for the cache line of arr[idx] ahead of its use (llvm.prefetch, read, into L2: locality 2). The
    bounds pass reads one short run of its tables per patch row, rows scattered by the event: the hardware
    prefetcher does not see them coming, and one miss at a time left the pass waiting on memory."""
    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]], wraparound=False)
        i8p, i32 = ir.IntType(8).as_pointer(), ir.IntType(32)
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(ir.VoidType(), [i8p, i32, i32, i32]),
                                            "llvm.prefetch.p0i8")
        builder.call(fn, [builder.bitcast(ptr, i8p), ir.Constant(i32, 0), ir.Constant(i32, 2), ir.Constant(i32, 1)])
        return context.get_dummy_value()
    return nb.types.none(arr, nb.types.intp), codegen


@intrinsic
def _maxnum(typingctx, a, b):
    """max(a, b) as llvm.maxnum: LLVM vectorises a reduction of it, while the select that max() and a
    comparison give stays scalar (its vectoriser wants a function-wide no-NaN attribute numba never sets,
    fastmath or not: measured, no vmaxpd in the loop). Same value as max() for the finite stresses here."""
    def codegen(context, builder, sig, args):
        f64 = ir.DoubleType()
        fn = cgutils.get_or_insert_function(builder.module, ir.FunctionType(f64, [f64, f64]), "llvm.maxnum.f64")
        return builder.call(fn, args)
    return nb.types.float64(nb.types.float64, nb.types.float64), codegen


@nb.njit(inline="always")
def _margin(ffs, thr):
    return ffs[FS_FFT_C] * ffs[FS_SABS] + 8.0 * ffs[FS_U] * (abs(thr) + 2.0)


@nb.njit(inline="always")
def _patch_coords(q, geo):
    Q1, Q2 = geo[G_Q1], geo[G_Q2]
    q0 = q // (Q1 * Q2)
    q1 = (q - q0 * Q1 * Q2) // Q2
    return q0, q1, q - (q0 * Q1 + q1) * Q2


@nb.njit(inline="always")
def _fold(r, n):
    """|r| the shorter way round a periodic axis of n sites, for r in (-n, n)."""
    f = r if r >= 0 else -r
    g = n - f
    return f if f <= g else g


@nb.njit(inline="always")
def _tri(f, g):
    """Index of the unordered pair (f, g) in a triangle: the swap of the two shear axes folded."""
    a = f if f >= g else g
    c = g if f >= g else f
    return ((a * (a + 1)) >> 1) + c


@nb.njit(inline="always")
def _folded(j0, j1, j2, i0, i1, i2, n0, n1, n2, H, d3):
    """Index in the folded propagator (FarField.fold) of G(j - i): per axis the separation the shorter way,
    the shear pair (x, y: axes 0, 1 in 3D, 1, 2 in 2D where axis 0 has one site) unordered."""
    f1 = _fold(j1 - i1, n1)
    f2 = _fold(j2 - i2, n2)
    if d3:
        return _tri(_fold(j0 - i0, n0), f1) * H + f2
    return _tri(f1, f2)


@nb.njit(inline="always")
def _bound_row(r0, r1, n0, n1, d3):
    """The folded row of the bound tables for a patch-centre row at (r0, r1) from the event."""
    if d3:
        return _tri(_fold(r0, n0), _fold(r1, n1))
    return _fold(r1, n1)


@nb.njit(inline="always")
def _near(j0, j1, j2, i0, i1, i2, n0, n1, n2, R0, R):
    """j within the near box of i (applied at once to every site: no deferred part)."""
    return _fold(j0 - i0, n0) <= R0 and _fold(j1 - i1, n1) <= R and _fold(j2 - i2, n2) <= R


@nb.njit(**_no_refcount)
def _make_exact(s, unst, tree, row_counts, j, n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64, fev, famp, fi, geo):
    """Deferred site j caught up (the batch's far field added in one rounding) and listed exact; returns nunst
    (it is unstable if the catch-up says so: the event under way pushed it over)."""
    nf = fi[F_NF]
    j0, j1, j2 = _coords(j, n1, n2)
    H, d3, R0, R = geo[G_H], geo[G_D3], geo[G_R0], geo[G_R]
    zero = Gf64.size - 1  # the table's last entry is 0.0: the near box's terms (FarField)
    # the indices first, then the gathers: a loop of independent loads, no select between them
    if d3:
        for e in range(nf):
            f0, f1, f2 = _fold(j0 - fev[1, e], n0), _fold(j1 - fev[2, e], n1), _fold(j2 - fev[3, e], n2)
            # the near box took this event's propagator at once: only the far part is owed (adding +-0 leaves
            # the sum as skipping the term did)
            gidx[e] = zero if (f0 <= R0) & (f1 <= R) & (f2 <= R) else _tri(f0, f1) * H + f2
    else:
        for e in range(nf):
            f1, f2 = _fold(j1 - fev[2, e], n1), _fold(j2 - fev[3, e], n2)
            gidx[e] = zero if (f1 <= R) & (f2 <= R) else _tri(f1, f2)
    acc = 0.0
    for e in range(nf):
        acc += famp[e] * Gf64[_unsigned(gidx[e])]
    s[j] = s.dtype.type(np.float64(s[j]) + acc)
    ex[j] = 1
    k = fi[F_NE]
    elist[k, 0] = j
    elist[k, 1], elist[k, 2], elist[k, 3] = j0, j1, j2
    eacc[k] = acc  # the far field it has had from this batch (_redefer takes it back out)
    fi[F_NE] = k + 1
    fi[F_WORK] += nf * geo[G_P_CATCH]
    fi[F_TOTAL_WORK] += nf
    fi[F_CATCHUP_WORK] += nf
    fi[F_CATCHUPS] += 1
    fi[F_BATCH_CATCHUPS] += 1
    if s[j] >= tn and unst[j] == 0:
        unst[j] = 1
        fenwick_add(tree, j, 1)
        row_counts[RC_UNSTABLE, j // n2] += 1
        nunst += 1
    return nunst


@nb.njit(**_no_refcount)
def _catch_up_patch(s, unst, tree, row_counts, q, level, n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64, fev, famp, fi, geo,
                    smax):
    """Make exact every deferred site of patch q with s >= level; then recompute the patch's smax."""
    b0, b = geo[G_B0], geo[G_B]
    q0, q1, q2 = _patch_coords(q, geo)
    mx = -np.inf
    for j0 in range(q0 * b0, (q0 + 1) * b0):
        for j1 in range(q1 * b, (q1 + 1) * b):
            o = (j0 * n1 + j1) * n2
            # a vectorised pass (the largest deferred stress below level, and whether any reaches it), then the
            # rare catch-ups: the sites caught up are exact afterwards, so the maximum is the one of the others
            cnt = 0
            for j2 in range(q2 * b, (q2 + 1) * b):
                j = _unsigned(o + j2)
                v = np.float64(s[j])
                deferred = ex[j] == 0
                mx = _maxnum(mx, v if deferred & (v < level) else -np.inf)
                cnt += np.int64(deferred & (v >= level))
            if cnt:
                for j2 in range(q2 * b, (q2 + 1) * b):
                    j = o + j2
                    if ex[j] == 0 and s[j] >= level:
                        nunst = _make_exact(s, unst, tree, row_counts, j, n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64,
                                            fev, famp, fi, geo)
    smax[q] = mx
    fi[F_WORK] += b0 * b * b * geo[G_P_SCAN]
    fi[F_TOTAL_WORK] += b0 * b * b
    return nunst


@nb.njit(**_no_refcount)
def _sort_exact(elist, eacc, ne, n1, n2):
    """The exact list in site order (heapsort in place: the callers allocate nothing), so that an event walks
    the stress and the flags forwards instead of gathering at random."""
    for start in range(ne // 2 - 1, -1, -1):
        _sift(elist, eacc, start, ne)
    for end in range(ne - 1, 0, -1):
        elist[0, 0], elist[end, 0] = elist[end, 0], elist[0, 0]
        eacc[0], eacc[end] = eacc[end], eacc[0]
        _sift(elist, eacc, 0, end)
    for k in range(ne):
        elist[k, 1], elist[k, 2], elist[k, 3] = _coords(elist[k, 0], n1, n2)


@nb.njit(**_no_refcount)
def _sift(a, eacc, root, end):
    while True:
        child = 2 * root + 1
        if child >= end:
            return
        if child + 1 < end and a[child + 1, 0] > a[child, 0]:
            child += 1
        if a[root, 0] >= a[child, 0]:
            return
        a[root, 0], a[child, 0] = a[child, 0], a[root, 0]
        eacc[root], eacc[child] = eacc[child], eacc[root]
        root = child


@nb.njit(inline="always")
def _hit(smax, c, d, lim):
    """A patch whose deferred sites could reach threshold: one expression, so that the count of the bounds
    pass and the scan of its hit rows agree to the last bit."""
    return smax + c + _B_SLACK * d >= lim


@nb.njit(inline="always")
def _bound_run(B0, B1, smax, GVc, GVv, p, g, n, amp, aa, lim):
    """Patches p .. p+n-1 of a patch row take the event's centre kick and departure bound (table entries
    g .. g+n-1); returns how many could reach threshold. A count, not a max: it vectorises (no NaN order)."""
    cnt = 0
    for t in range(n):
        u, v = _unsigned(p + t), _unsigned(g + t)  # no wraparound select: the loop vectorises (core._unsigned)
        c = B0[u] + amp * np.float64(GVc[v])
        d = B1[u] + aa * np.float64(GVv[v])
        B0[u] = c
        B1[u] = d
        cnt += np.int64(_hit(smax[u], c, d, lim))
    return cnt


@nb.njit(**_no_refcount)
def _apply_exact(s, unst, tree, row_counts, Gf, elist, eacc, ne, n0, n1, n2, i0, i1, i2, a, tn, nunst, H, d3, R0,
                 R, track):
    """Every exact site takes the whole propagator now, as in the direct path (the folded table: it stays in
    cache where the full one made every update a miss); with ``track`` (the re-deferral sweeps are on) eacc
    adds its far part."""
    for k in range(ne):
        j = _unsigned(elist[k, 0])
        _prefetch(s, elist[min(k + 16, ne - 1), 0])  # the sites are sparse: each its own line, a miss to hide
        e0, e1, e2 = elist[k, 1], elist[k, 2], elist[k, 3]
        u = a * Gf[_unsigned(_folded(e0, e1, e2, i0, i1, i2, n0, n1, n2, H, d3))]
        if track:  # the near box's part is not deferred for anyone: only the far part is kept
            eacc[k] += 0.0 if _near(e0, e1, e2, i0, i1, i2, n0, n1, n2, R0, R) else np.float64(u)
        v = s[j] + u
        s[j] = v
        now = 1 if v >= tn else 0
        if now != unst[j]:
            unst[j] = now
            fenwick_add(tree, j, 1 if now else -1)
            row_counts[RC_UNSTABLE, j // n2] += 1 if now else -1
            nunst += 1 if now else -1
    return nunst


@nb.njit(inline="always")
def _wrap(j, n):
    """j on a periodic axis of n sites, for j in (-n, 2n)."""
    return j + n if j < 0 else (j - n if j >= n else j)


@nb.njit(inline="always")
def _near_run(s, ex, Gnear, colmax, o, j2a, j2b, g, a, c0):
    """Deferred sites j2a .. j2b - 1 of a row (offset o) take the near kick (table entries from g on), and the
    band's column maxima (from column c0 on) are raised to their new stresses. No wraparound or patch lookup
    per site."""
    for j2 in range(j2a, j2b):
        j = _unsigned(o + j2)
        # a multiply by 0 or 1 rather than a branch, so that the loop vectorises: an exact site (it took the
        # whole propagator already) adds +0, which leaves its stress as it is, and stays out of the maxima
        keep = ex[j] == 0
        v = s.dtype.type(s[j] + (a * np.float64(keep)) * Gnear[_unsigned(g + j2 - j2a)])  # the value stored
        s[j] = v
        c = _unsigned(c0 + j2 - j2a)
        colmax[c] = _maxnum(colmax[c], np.float64(v) if keep else -np.inf)


@nb.njit(inline="always")
def _column_max(colmax, t, e):
    m = -np.inf
    for c in range(t, e):
        m = _maxnum(m, colmax[_unsigned(c)])
    return m


@nb.njit(**_no_refcount)
def _redefer(s, unst, ex, elist, eacc, B, smax, fi, ffs, geo, pof, thr):
    """Exact sites far below threshold go back to being deferred: the far field this batch gave them (eacc) is
    taken back out of their stress, so that the flush gives it again with the rest, and they are kept only
    while that stress, the patch's centre sum and FS_REDEFER times its departure bound stay below the limit
    (a site that yielded, or one a loose bound caught up, then stops costing an update every event). The list
    is compacted in order, so its sorted prefix stays sorted."""
    lim = thr - _margin(ffs, thr)
    hr = ffs[FS_REDEFER] * _B_SLACK
    Q1, Q2 = geo[G_Q1], geo[G_Q2]
    ne, ns = fi[F_NE], fi[F_SORTED]
    w = 0
    sorted_kept = 0
    for k in range(ne):
        j = elist[k, 0]
        back = False
        if unst[j] == 0:
            q = (pof[0, elist[k, 1]] * Q1 + pof[1, elist[k, 2]]) * Q2 + pof[2, elist[k, 3]]
            st = s.dtype.type(np.float64(s[j]) - eacc[k])
            if np.float64(st) + B[0, q] + hr * B[1, q] < lim:
                s[j] = st
                ex[j] = 0
                if st > smax[q]:
                    smax[q] = st
                back = True
        if not back:
            if w != k:
                elist[w, 0], elist[w, 1], elist[w, 2], elist[w, 3] = elist[k, 0], elist[k, 1], elist[k, 2], elist[k, 3]
                eacc[w] = eacc[k]
            w += 1
        if k == ns - 1:
            sorted_kept = w
    fi[F_REDEFERRED] += ne - w
    fi[F_NE] = w
    fi[F_SORTED] = sorted_kept


@nb.njit(**_no_refcount)
def ff_apply(s, unst, tree, row_counts, n0, n1, n2, site, amp, thr, nunst,
             ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi, ffs, geo, pof):
    """One event of amplitude amp at site (thr: the threshold after it): the direct update's unstable set."""
    i0, i1, i2 = _coords(site, n1, n2)
    a = s.dtype.type(amp)
    tn = s.dtype.type(thr)
    b0, b = geo[G_B0], geo[G_B]
    # the event joins the batch (its far field, for deferred sites, waits for the flush)
    nf = fi[F_NF]
    fev[0, nf] = site
    fev[1, nf] = i0
    fev[2, nf] = i1
    fev[3, nf] = i2
    famp[nf] = amp
    fi[F_NF] = nf + 1
    ffs[FS_SABS] += abs(amp)
    # 1. the exact sites (kept in site order, see _sort_exact: the stress and flags are then walked forwards)
    c0 = _cycles()
    if geo[G_SWEEP] and nf - fi[F_SWEPT] >= geo[G_SWEEP]:
        _redefer(s, unst, ex, elist, eacc, B, smax, fi, ffs, geo, pof, thr)
        fi[F_SWEPT] = nf
    ne = fi[F_NE]
    if ne - fi[F_SORTED] > max(64, fi[F_SORTED]):
        _sort_exact(elist, eacc, ne, n1, n2)
        fi[F_SORTED] = ne
    nunst = _apply_exact(s, unst, tree, row_counts, Gf, elist, eacc, ne, n0, n1, n2, i0, i1, i2, a, tn, nunst,
                         geo[G_H], geo[G_D3], geo[G_R0], geo[G_R], geo[G_SWEEP] != 0)
    c1 = _cycles()
    fi[F_CYC] += c1 - c0
    # 2. the near box of every deferred site, now, from its own small dense table (no integer division:
    #    patches are looked up in pof), band by band: the box rows that share a patch row keep a running
    #    maximum per column (colmax, elementwise: it vectorises), reduced once per patch at the band's end
    #    instead of once per row and patch (the reductions, most of them over part of a patch, were 2/3 of
    #    the box's time)
    R0, R = geo[G_R0], geo[G_R]
    Q1, Q2 = geo[G_Q1], geo[G_Q2]
    w2 = 2 * R + 1
    lo = i2 - R
    a0 = -R0
    while a0 <= R0:
        j0 = _wrap(i0 + a0, n0)
        e0 = min(R0, a0 + (pof[0, j0] + 1) * b0 - 1 - j0)  # the last box layer in this patch layer
        a1 = -R
        while a1 <= R:
            j1 = _wrap(i1 + a1, n1)
            e1 = min(R, a1 + (pof[1, j1] + 1) * b - 1 - j1)  # the last box row in this patch row
            for c in range(w2):
                colmax[c] = -np.inf
            for r0 in range(a0, e0 + 1):
                k0 = _wrap(i0 + r0, n0)
                for r1 in range(a1, e1 + 1):
                    k1 = _wrap(i1 + r1, n1)
                    g = ((r0 + R0) * w2 + r1 + R) * w2  # the table's entry for a2 = -R
                    o = (k0 * n1 + k1) * n2
                    # the row's box, i2 - R .. i2 + R, as at most two runs that do not wrap
                    if lo < 0:
                        _near_run(s, ex, Gnear, colmax, o, lo + n2, n2, g, a, 0)
                        _near_run(s, ex, Gnear, colmax, o, 0, i2 + R + 1, g - lo, a, -lo)
                    elif i2 + R >= n2:
                        _near_run(s, ex, Gnear, colmax, o, lo, n2, g, a, 0)
                        _near_run(s, ex, Gnear, colmax, o, 0, i2 + R + 1 - n2, g + n2 - lo, a, n2 - lo)
                    else:
                        _near_run(s, ex, Gnear, colmax, o, lo, i2 + R + 1, g, a, 0)
            # each patch the band's columns cross: box column c is site column i2 - R + c (periodic)
            qrow = (pof[0, j0] * Q1 + pof[1, j1]) * Q2
            c = 0
            while c < w2:
                j2 = _wrap(lo + c, n2)
                q2 = pof[2, j2]
                e = min(w2, c + (q2 + 1) * b - j2)
                m = _column_max(colmax, c, e)
                if m > smax[qrow + q2]:
                    smax[qrow + q2] = m
                c = e
            a1 = e1 + 1
        a0 = e0 + 1
    c2 = _cycles()
    fi[F_CYC + 1] += c2 - c1
    # 3. patch bounds: the deferred sum at the patch's centre site (exact, signed) and a bound on how far any
    #    site of the patch can depart from it (the event's largest variation of G_far over the patch); the
    #    patch rows holding a patch whose deferred sites could reach threshold are listed in hits
    Q0 = geo[G_Q0]
    h0, h = b0 // 2, b // 2
    aa = abs(amp)
    lim = thr - _margin(ffs, thr)
    B0, B1 = B[0], B[1]
    # the centres' columns h + q2 b - i2 are one phase of G_far: GVc[phase, row, k] holds the centre kick and
    # GVv[phase, row, k] the departure bound of sample k, one contiguous run per patch row, wrapped once
    c2s = h - i2
    c2s = c2s + n2 if c2s < 0 else c2s
    ph = c2s % b
    k0 = c2s // b
    nrows, w = geo[G_NROWS], geo[G_ROW]
    d3 = geo[G_D3]
    for q0 in range(Q0):
        for q1 in range(Q1):
            g = (ph * nrows + _bound_row(q0 * b0 + h0 - i0, q1 * b + h - i1, n0, n1, d3)) * w + k0
            for k in range(0, Q2, 16):  # 16 float32 a line
                _prefetch(GVc, g + k)
                _prefetch(GVv, g + k)
    nh = 0
    for q0 in range(Q0):
        for q1 in range(Q1):
            g = (ph * nrows + _bound_row(q0 * b0 + h0 - i0, q1 * b + h - i1, n0, n1, d3)) * w
            base = (q0 * Q1 + q1) * Q2
            if w > Q2:  # doubled rows: one run
                cnt = _bound_run(B0, B1, smax, GVc, GVv, base, g + k0, Q2, amp, aa, lim)
            else:
                cnt = _bound_run(B0, B1, smax, GVc, GVv, base, g + k0, Q2 - k0, amp, aa, lim)
                cnt += _bound_run(B0, B1, smax, GVc, GVv, base + Q2 - k0, g, k0, amp, aa, lim)
            hits[nh] = q0 * Q1 + q1
            nh += 1 if cnt else 0
    c3 = _cycles()
    fi[F_CYC + 2] += c3 - c2
    hr = ffs[FS_HEADROOM]
    for t in range(nh):
        base = hits[t] * Q2
        for q in range(base, base + Q2):
            if _hit(smax[q], B0[q], B1[q], lim):
                level = lim - B0[q] - hr * _B_SLACK * B1[q]
                nunst = _catch_up_patch(s, unst, tree, row_counts, q, level, n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64,
                                        fev, famp, fi, geo, smax)
    fi[F_CYC + 3] += _cycles() - c3
    # cost model: flush once the next event's expected cost exceeds the batch's mean cost per event, flush
    # included. Expected, not this event's own: one event with a patch full of catch-ups would otherwise end
    # the batch early. The next event updates every exact site and catches up as many sites per event as the
    # batch has so far, each a sum over the batch: c nf = C terms.
    box = (2 * R0 + 1) * (2 * R + 1) * (2 * R + 1)
    P = B.shape[1]
    fi[F_TOTAL_WORK] += ne + P + box
    fi[F_EXACT_WORK] += ne
    fi[F_APPLIES] += 1
    fixed = box * geo[G_P_NEAR] + P * geo[G_P_BOUND]
    fi[F_WORK] += ne * geo[G_P_EXACT] + fixed
    nxt = fixed + fi[F_NE] * geo[G_P_EXACT] + fi[F_BATCH_CATCHUPS] * geo[G_P_CATCH]
    if fi[F_NF] >= geo[G_FMAX] or nxt * fi[F_NF] > fi[F_WORK] + geo[G_FLUSH_COST]:
        fi[F_FLUSH_NOW] = 1
    return nunst


@nb.njit(**_no_refcount)
def ff_weakest(s, unst, tree, row_counts, n0, n1, n2, thr, ex, elist, eacc, gidx, B, smax, Gf64, fev, famp, fi, ffs, geo):
    """The stable site of largest stress (-1 if none): the one a full scan of the current field finds.

    Every deferred site whose x could be at or below the best exact candidate's is caught up first (its
    lower bound: thr - s_j - centre sum - departure bound - margin).
    """
    c0 = _cycles()
    tn = s.dtype.type(thr)
    m = _margin(ffs, thr)
    c = np.inf
    for k in range(fi[F_NE]):
        j = elist[k, 0]
        if unst[j] == 0:
            c = min(c, thr - np.float64(s[j]))
    # the patch with the smallest lower bound on x gives a real candidate first, so that few are scanned
    bq = -1
    blb = np.inf
    for q in range(B.shape[1]):
        lb = thr - smax[q] - B[0, q] - _B_SLACK * B[1, q] - m
        if lb < blb:
            blb = lb
            bq = q
    nunst = 0
    if bq >= 0 and blb <= c:
        ne0 = fi[F_NE]
        nunst = _catch_up_patch(s, unst, tree, row_counts, bq, smax[bq], n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64,
                                fev, famp, fi, geo, smax)
        for k in range(ne0, fi[F_NE]):
            j = elist[k, 0]
            if unst[j] == 0:
                c = min(c, thr - np.float64(s[j]))
    for q in range(B.shape[1]):
        if thr - smax[q] - B[0, q] - _B_SLACK * B[1, q] - m <= c:
            ne0 = fi[F_NE]
            level = thr - c - B[0, q] - _B_SLACK * B[1, q] - m
            nunst = _catch_up_patch(s, unst, tree, row_counts, q, level, n0, n1, n2, tn, nunst, ex, elist, eacc, gidx, Gf64,
                                    fev, famp, fi, geo, smax)
            for k in range(ne0, fi[F_NE]):
                j = elist[k, 0]
                if unst[j] == 0:
                    c = min(c, thr - np.float64(s[j]))
    best = -1
    bv = -np.inf
    for k in range(fi[F_NE]):
        j = elist[k, 0]
        if unst[j] == 0 and (s[j] > bv or (s[j] == bv and j < best)):
            bv = s[j]
            best = j
    fi[F_VIOLATIONS] += nunst  # a deferred site is stable by its bound: a catch-up here never finds one unstable
    fi[F_CYC + 4] += _cycles() - c0
    return best


@nb.njit(inline="always")
def _mark_block(s, unst, ex, o, n, lim):
    """Sites o .. o + n - 1: ex = 1 where the stress is within the margin of threshold or the site is unstable,
    else 0; returns the largest stress of the others (-inf if none) and how many were marked. Selects, no
    branches, and the stores in a loop of their own: a reduction beside a store stays scalar (measured)."""
    m = -np.inf
    for k in range(n):
        j = _unsigned(o + k)
        v = np.float64(s[j])
        m = _maxnum(m, -np.inf if (v >= lim) | (unst[j] != 0) else v)  # not `or`: its short circuit branches
    cnt = 0
    for k in range(n):
        j = _unsigned(o + k)
        mark = (np.float64(s[j]) >= lim) | (unst[j] != 0)
        ex[j] = np.uint8(mark)
        cnt += np.int64(mark)
    return m, cnt


@nb.njit(**_opts)
def ff_rebatch(s, unst, thr, conv, add, ex, elist, eacc, B, smax, fi, ffs, n0, n1, n2, geo, pof):
    """Start a batch on the current field in one row-major pass: with ``add``, every deferred site first takes
    the finished batch's convolution (exact sites have it; a deferred site landing at or above threshold is a
    violation); then exact = every site within the margin of threshold (the unstable ones included), each
    patch's smax taken over the rest, bounds 0. The exact list comes out in site order."""
    c0 = _cycles()
    tn = s.dtype.type(thr)
    viol = 0
    if add:
        fi[F_FLUSHES] += 1
        fi[F_TOTAL_WORK] += s.size
    ffs[FS_SABS] = 0.0
    lim = np.float64(thr) - _margin(ffs, thr)
    b = geo[G_B]
    Q1, Q2 = geo[G_Q1], geo[G_Q2]
    smax[:] = -np.inf
    ne = 0
    for j0 in range(n0):
        for j1 in range(n1):
            o = (j0 * n1 + j1) * n2
            if add:
                # a select, not a branch: the row's add vectorises (the exact sites keep their current value)
                for j2 in range(n2):
                    j = _unsigned(o + j2)
                    v = s[j]
                    w = s.dtype.type(np.float64(v) + conv[j])
                    deferred = ex[j] == 0
                    v = w if deferred else v
                    s[j] = v
                    viol += np.int64(deferred and v >= tn)
            qrow = (pof[0, j0] * Q1 + pof[1, j1]) * Q2
            for q2 in range(Q2):
                mx, cnt = _mark_block(s, unst, ex, o + q2 * b, b, lim)
                if cnt:  # rare: a site within the margin of threshold, or unstable, is listed
                    for j2 in range(q2 * b, (q2 + 1) * b):
                        j = _unsigned(o + j2)
                        if ex[j]:
                            elist[ne, 0] = j
                            elist[ne, 1], elist[ne, 2], elist[ne, 3] = j0, j1, j2
                            eacc[ne] = 0.0
                            ne += 1
                q = qrow + q2
                smax[q] = max(smax[q], mx)
    fi[F_VIOLATIONS] += viol
    fi[F_NE] = ne
    fi[F_SORTED] = ne  # row-major: already in site order
    fi[F_NF] = 0
    fi[F_WORK] = 0
    fi[F_BATCH_CATCHUPS] = 0
    fi[F_FLUSH_NOW] = 0
    fi[F_SWEPT] = 0
    B[...] = 0.0
    fi[F_CYC + 5] += _cycles() - c0


@nb.njit(**_no_refcount)
def _ff_event(s, gpl, unst, tree, row_counts, n0, n1, n2, sc, ic, site, amp, fixed_strain, plastic,
              trace, ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi, ffs, geo, pof):
    """core._apply_event / _plastic_event (a yield when ``plastic``, else a kick) on the deferred path."""
    if plastic:
        gpl[site] += amp
    if fixed_strain:
        sc[THR] += amp / s.size
    ic[NUNST] = ff_apply(s, unst, tree, row_counts, n0, n1, n2, site, amp, sc[THR], ic[NUNST],
                         ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi, ffs, geo, pof)
    if not plastic:
        return
    sc[GAMMA] += amp
    ic[EVENTS] += 1
    if ic[NTRACE] < trace.size:
        trace[ic[NTRACE]] = site
    ic[NTRACE] += 1
    if ic[IN_AVALANCHE] == 1:
        if ic[AV_EVENTS] == 0:
            sc[AV_T0] = sc[TIME]
        sc[AV_T1] = sc[TIME]
        sc[AV_S] += amp
        ic[AV_EVENTS] += 1


@nb.njit(**_opts)
def ff_run(s, gpl, unst, tree, row_counts, n0, n1, n2, sc, ic, rng, kind, kick, A, eps, fixed_strain,
           n_target, max_kicks, buf, rest_target, limit_target, max_events, trace,
           ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi, ffs, geo, pof):
    """core.run_chunk (exact dynamics) on the deferred path; returns BATCH_FULL when the batch waits for its FFT.

    Every random draw and every bookkeeping step is the one of core.run_chunk and core._at_rest, in order.
    """
    ev0 = ic[EVENTS]
    N = s.size
    while True:
        if fi[F_VIOLATIONS]:
            return VIOLATED  # stop before a damaged unstable set is drawn from
        if fi[F_FLUSH_NOW]:
            return BATCH_FULL
        if ic[EVENTS] - ev0 >= max_events:
            code = MAX_EVENTS
            break
        if ic[NUNST] == 0:
            # --- core._at_rest ---
            if kind == FIXED_RATE:
                if ic[IN_AVALANCHE] == 0:
                    _start_avalanche(sc, ic, 0.0)
                _ff_top_up(s, unst, tree, row_counts, n0, n1, n2, sc, ic, n_target, ex, elist, eacc, gidx, B, smax, Gf64, fev,
                           famp, fi, ffs, geo)
                if ic[NUNST] == 0:
                    code = STRAIN_LIMIT
                    break
                continue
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
                code = REST
                break
            if sc[GAMMA] >= limit_target:
                code = STRAIN_LIMIT
                break
            if ic[NBUF] >= buf.shape[0]:
                code = BUFFER_FULL
                break
            if kind == EXTREMAL or kick == KICK_WEAKEST:
                j = ff_weakest(s, unst, tree, row_counts, n0, n1, n2, sc[THR], ex, elist, eacc, gidx, B, smax, Gf64, fev, famp,
                               fi, ffs, geo)
                if j < 0:
                    code = NOT_FINITE
                    break
                if kind == EXTREMAL:
                    xmin = sc[THR] - s[j]
                    sc[THR] = s[j]
                    ic[LOADS] += 1
                    _start_avalanche(sc, ic, xmin)
                    _mark_unstable(unst, tree, row_counts, j, ic)
                else:
                    _start_avalanche(sc, ic, sc[THR] - s[j])
                    e = eps * (2.0 * rng.random() - 1.0)
                    dg = (s[j] + 1.0 - sc[THR]) + e
                    _ff_event(s, gpl, unst, tree, row_counts, n0, n1, n2, sc, ic, j, dg, fixed_strain,
                              True, trace, ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp,
                              fi, ffs, geo, pof)
                    ic[KICKS] += 1
            else:
                # random propagator kicks (core.random_kicks); a flush may fall between two of them
                while ic[NUNST] == 0:
                    if fi[F_KICKS] >= max_kicks:
                        break
                    if fi[F_FLUSH_NOW]:
                        break
                    i = int(rng.random() * N)
                    _ff_event(s, gpl, unst, tree, row_counts, n0, n1, n2, sc, ic, i, A, False, False,
                              trace, ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi,
                              ffs, geo, pof)
                    fi[F_KICKS] += 1
                if ic[NUNST] == 0:
                    if fi[F_FLUSH_NOW]:
                        return BATCH_FULL
                    code = KICK_LIMIT
                    break
                nk = fi[F_KICKS]
                fi[F_KICKS] = 0
                ic[KICKS] += nk
                _start_avalanche(sc, ic, nk)
            continue
        if sc[GAMMA] >= limit_target:
            code = STRAIN_LIMIT
            break
        # --- one Gillespie event: every unstable site yields at rate 1 ---
        n = ic[NUNST]
        wait = -math.log1p(-rng.random()) / n
        sc[INT_SIGMA_DT] += _sigma(sc) * wait
        sc[TIME] += wait
        site = fenwick_select(tree, int(rng.random() * n))
        e = eps * (2.0 * rng.random() - 1.0)
        dg = (s[site] + 1.0 - sc[THR]) + e
        _ff_event(s, gpl, unst, tree, row_counts, n0, n1, n2, sc, ic, site, dg, fixed_strain, True, trace,
                  ex, elist, eacc, gidx, B, smax, GVc, GVv, Gf, Gf64, Gnear, hits, colmax, fev, famp, fi, ffs, geo, pof)
        if kind == FIXED_RATE:
            _ff_top_up(s, unst, tree, row_counts, n0, n1, n2, sc, ic, n_target, ex, elist, eacc, gidx, B, smax, Gf64, fev, famp,
                       fi, ffs, geo)
    ic[REASON] = code
    return code


@nb.njit(**_no_refcount)
def _ff_top_up(s, unst, tree, row_counts, n0, n1, n2, sc, ic, n_target, ex, elist, eacc, gidx, B, smax, Gf64, fev, famp, fi, ffs,
               geo):
    """core._top_up: k missing unstable sites are k loads of the weakest stable site (the same as its k-th
    selection)."""
    k = n_target - ic[NUNST]
    for _ in range(k):
        j = ff_weakest(s, unst, tree, row_counts, n0, n1, n2, sc[THR], ex, elist, eacc, gidx, B, smax, Gf64, fev, famp, fi,
                       ffs, geo)
        if j < 0:
            return
        sc[THR] = s[j]
        _mark_unstable(unst, tree, row_counts, j, ic)
        ic[LOADS] += 1


# --- Python side: geometry, bounds, the FFT, the driver ----------------------

def fft_error_coefficient(Gfar: np.ndarray) -> float:
    """c with |conv_j - sum_e amp_e G_far(j - i_e)| <= c * sum_e |amp_e| for the float64 FFT convolution.

    Normwise bound of a radix-2 FFT (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., thm
    24.2: ||fl(Fx) - Fx|| <= log2(n) eta ||Fx|| / (1 - log2(n) eta), eta = mu + gamma_4 (sqrt 2 + mu), mu the
    twiddle-factor error, ~ 6u for accurate twiddles), taken for the forward and the inverse transform and
    the spectral product with a 3x safety factor for FFTW's other radices: (40 log2 N + 20) u, applied to
    max|G_far^| <= ||G_far||_1 times ||sources||_2 <= sum |amp|. To it is added the error of the kernel's
    own transform (normwise, sqrt(N) ||G_far||_2 times the same factor) and the asymmetry of G_far that
    fft.Convolver drops with the imaginary part of its transform. The max norm of the error is at most its
    2-norm. tests/test_engine_farfield.py measures the actual error against this bound.
    """
    N = Gfar.size
    u = 2.0 ** -53
    f = (40.0 * math.log2(max(N, 2)) + 20.0) * u
    g1 = float(np.abs(Gfar).sum())
    g2 = math.sqrt(N) * float(np.sqrt((Gfar ** 2).sum()))
    mirror = Gfar[tuple(np.s_[::-1] for _ in range(Gfar.ndim))]
    mirror = np.roll(mirror, 1, axis=tuple(range(Gfar.ndim)))  # G(-r)
    asym = 0.5 * float(np.abs(Gfar - mirror).sum())
    return f * (g1 + g2 + 1.0) + asym


def chosen(scene) -> bool:
    """Whether a realisation of ``scene`` runs the deferred path: engine.far_field = deferred, or auto where
    it pays. The one rule, read by the realisation (protocols.py) and by the cost model (cost.py)."""
    ff = scene.engine.far_field
    return ff == "deferred" or (ff == "auto" and deferred_pays(scene))


def deferred_pays(scene) -> bool:
    """engine.far_field = auto: the lattices where the deferred path was measured faster (docs/performance.md,
    section 1b: bench --engine, paired runs from stationary states), per precision and protocol; everywhere
    else the direct path runs."""
    if far_field_unsupported(scene):
        return False
    table = AUTO_MIN_L[scene.engine.precision].get(scene.protocol.kind, {})
    return scene.lattice.d in table and scene.lattice.L >= table[scene.lattice.d]


# smallest L (per precision, protocol and d) where engine.far_field = auto chooses the deferred path: faster
# in every row measured (docs/performance.md 1b, bench --engine with nothing else running; deferred/direct),
# with the direct path kept where a row was within ~20% of break-even or the pinned scenes run (3D L = 32).
# Second pass of issue 34 (2026-12-22), float64: 2D 1.46-2.33 (L = 256), 2.32-2.97 (512), 4.90-6.45 (1024);
#   3D 1.26-1.48 (32: kept direct, as the pinned 3D scenes ran), 2.46-2.88 (48), 3.28-3.95 (64), 6.0-7.6 (96);
# float32 (the direct path is ~2x faster in float32, the FFT is float64 either way): 2D 1.07-1.51 (256: kept
#   direct, within 20%), 1.54-1.70 (512), 2.04-2.79 (1024); 3D 0.93-0.96 (32), 2.14-2.38 (48), 2.52-3.19 (64).
# Third pass (2026-12-24, four runs), float64: 2D 1.47-2.77 (256), 2.36-3.56 (512), 5.03-7.13 (1024); 3D 1.39-1.57
#   (32), 2.46-2.91 (48), 3.10-4.23 (64), 6.92-11.42 (96); float32: 2D 1.13-1.63, 1.62-1.84, 2.23-2.84; 3D
#   0.92-0.98, 2.15-2.61, 2.39-3.64. The same choices.
# Fourth pass (2026-12-24, three runs), float64: 2D 1.81-2.68 (256), 2.56-3.74 (512), 4.81-8.24 (1024); 3D 1.46-1.58
#   (32), 2.66-3.13 (48), 3.57-4.90 (64), 5.60-8.39 (96); float32 (one run): 2D 1.23-1.61, 1.81-2.01, 2.20-3.50;
#   3D 0.95-1.05, 2.29-2.71, 2.59-3.63. The same choices.
AUTO_MIN_L = {
    "float64": {"fixed_stress": {2: 256, 3: 48}, "extremal": {2: 256, 3: 48}, "fixed_rate": {2: 256, 3: 48}},
    "float32": {"fixed_stress": {2: 512, 3: 48}, "extremal": {2: 512, 3: 48}, "fixed_rate": {2: 512, 3: 48}},
}


# The batch rule's prices, in tenths of a nanosecond per unit of work (ff_apply's cost model), and the flush's
# per site (the FFT pair and the row-major pass): measured by bench --engine's phase profile (the medians of
# the rows at 2D L = 512, 1024 and 3D L = 64, 96; docs/performance.md 1b). Constants, not measured at start-up:
# when a batch flushes decides how each deferred sum is rounded, and a realisation must give the same bits
# on every machine and rank (merge, restart, rank-count invariance).
PRICES = {  # d: exact-site update, near-box site, patch bound, catch-up term, patch scan site; flush per site
    2: dict(exact=60, near=15, bound=12, catch=50, scan=15, flush=110),
    3: dict(exact=60, near=15, bound=12, catch=50, scan=15, flush=140),
}


def defaults(d: int, L: int) -> dict:
    """Patch size b, near-box radius R, largest batch F of a lattice: the best of a few tried per size
    (docs/performance.md, section 1b; bench --engine)."""
    if d == 2:
        # 2D L >= 1024: R = 32 against 24 (once catch-ups got cheaper): paired 1.08x (extremal and fixed stress),
        # the same at 512 (docs/performance.md 1b, fourth pass)
        return dict(b=8, R=14, F=2048) if L <= 256 else dict(b=16, R=24 if L < 1024 else 32, F=2048)
    # 3D: R = 6 (the box 2197 sites) against 4 (729): fewer sites caught up and kept exact per event, paired
    # 1.08-1.09x at L = 64 and 96, 1.02 at 48 (docs/performance.md 1b, fourth pass)
    return dict(b=4, R=6, F=2048)


def fold(G: np.ndarray, d: int) -> np.ndarray:
    """The propagator's values on its fundamental domain, in _folded's order: per axis 0 .. L/2, the shear
    pair (x, y) as a triangle. 1/8 of the lattice in 2D, 1/16 in 3D (2D L = 1024: 1.05 MB; 3D L = 96: 0.47 MB),
    so that the random reads of the exact updates and catch-ups hit the cache. G must be exactly symmetric
    (kernels.symmetrised): FarField checks that the table gives back every value of G."""
    L = G.shape[-1]
    H = L // 2 + 1
    a = np.arange(H)
    hi, lo = np.meshgrid(a, a, indexing="ij")
    keep = lo <= hi
    hi, lo = hi[keep], lo[keep]  # row-major over (hi, lo <= hi): index hi (hi + 1) / 2 + lo, as _tri
    order = np.argsort(hi * (hi + 1) // 2 + lo)
    hi, lo = hi[order], lo[order]
    if d == 2:
        return np.ascontiguousarray(G.reshape(L, L)[hi, lo])
    return np.ascontiguousarray(G.reshape(L, L, L)[hi[:, None], lo[:, None], a[None, :]].reshape(-1))


def unfold(table: np.ndarray, d: int, L: int) -> np.ndarray:
    """The full (L,)*d propagator a folded table stands for: the inverse of fold on a symmetric G."""
    f = np.minimum(np.arange(L), L - np.arange(L))
    fx, fy = f[:, None], f[None, :]
    tri = np.maximum(fx, fy) * (np.maximum(fx, fy) + 1) // 2 + np.minimum(fx, fy)
    if d == 2:
        return table[tri]
    return table[tri[:, :, None] * (L // 2 + 1) + f[None, None, :]]


class FarField:
    """The deferred path's arrays for one realisation (derived data: never saved, rebuilt at each chunk)."""

    def __init__(self, G_doubled: np.ndarray, shape: tuple, dtype, *, b: int | None = None, R: int | None = None,
                 F: int | None = None, bound_scale: float = 1.0, headroom: float = 1.2, planning: str = "measure",
                 threads: int = 1, prices: dict | None = None, redefer: float = 2.0, sweep: int = 16):
        n0, n1, n2 = (int(n) for n in shape)
        d = 2 if n0 == 1 else 3
        L = n2
        if L % 2:
            raise ValueError(f"the deferred far field needs an even L (got L = {L}): its folded table rests on "
                             "G(r) = G(L - r)")
        dflt = defaults(d, L)
        b = int(b or dflt["b"])
        R = int(R if R is not None else dflt["R"])
        F = int(F or dflt["F"])
        b = min(b, L)
        while L % b:
            b -= 1
        R = min(R, (L - 1) // 2)  # the box must not wrap onto itself
        R0 = R if d == 3 else 0
        self.shape = (n0, n1, n2)
        self.d, self.b, self.R, self.F = d, b, R, F
        N = n0 * n1 * n2
        kshape = (n1, n2) if d == 2 else (n0, n1, n2)
        G = np.asarray(G_doubled).reshape(n0, n1, 2 * n2)[:, :, :n2]
        # the folded tables: in the stress dtype for exact updates (the direct path's very values), in float64
        # for catch-ups (the deferred sum is float64, as the FFT's); each ends with one 0.0 past the folded
        # values, the entry a catch-up's near-box terms index (_make_exact)
        def folded(dt):
            return np.append(fold(np.ascontiguousarray(G, dtype=dt).reshape(kshape), d), np.zeros(1, dt))
        self.Gf = folded(dtype)
        # one array when the stress is float64: exact updates and catch-ups then share one table's cache lines
        # (two copies of the same values took twice the L2: 0.53 MB at 2D L = 512, 2.1 MB at 1024)
        self.Gf64 = self.Gf if self.Gf.dtype == np.float64 else folded(np.float64)
        if not np.array_equal(unfold(self.Gf, d, L).reshape(G.shape), G):
            raise ValueError("the deferred far field needs a propagator with the kernel's symmetries to the last "
                             "bit (kernels.symmetrised)")
        G = np.asarray(G, dtype=np.float64)
        r = [np.minimum(np.arange(n), n - np.arange(n)) for n in (n0, n1, n2)]
        near = (r[0][:, None, None] <= R0) & (r[1][None, :, None] <= R) & (r[2][None, None, :] <= R)
        Gfar = np.where(near, 0.0, G)
        # the near box as its own dense table, [a0 + R0, a1 + R, a2 + R] = G(a): every event reads all of it
        box = [np.arange(-R0, R0 + 1) % n0, np.arange(-R, R + 1) % n1, np.arange(-R, R + 1) % n2]
        self.Gnear = np.ascontiguousarray(np.asarray(G_doubled).reshape(n0, n1, 2 * n2)[:, :, :n2][np.ix_(*box)]
                                          .reshape(-1), dtype=dtype)
        b0 = b if d == 3 else 1
        Q = (n0 // b0, n1 // b, n2 // b)
        # Var(r) = max over the patch's offsets w from its centre site of |G_far(r + w) - G_far(r)|, w_a in
        # [-h_a, b_a - 1 - h_a]: every site j of a patch whose centre is at r from an event departs from the
        # centre's kick by at most amp Var(r) (separable: a max and a min of G_far over the box, axis by axis)
        hi, lo = Gfar.copy(), Gfar.copy()
        for ax, ba in enumerate((b0, b, b)):
            ha = ba // 2
            h2, l2 = hi.copy(), lo.copy()
            for w in range(-ha, ba - ha):
                if w:
                    h2 = np.maximum(h2, np.roll(hi, -w, axis=ax))
                    l2 = np.minimum(l2, np.roll(lo, -w, axis=ax))
            hi, lo = h2, l2
        var = np.maximum(hi - Gfar, Gfar - lo)
        # bound_scale < 1 is the planted fault of the tests (docs/mutations.md), never used otherwise
        var = var * bound_scale
        # the row axes' symmetries (each flip; the swap in 3D, where both are row axes) made exact on Var too, by
        # a max over the images (a bound no tighter than needed: the patch's offsets are one site longer on the
        # negative side), so that the bound tables need only the folded rows: 1/2 in 2D, ~1/8 in 3D
        flips = [lambda x: x] + [lambda x, a=a: np.roll(np.flip(x, axis=a), 1, axis=a) for a in ((1,) if d == 2 else (0, 1))]
        for f in flips[1:]:
            var = np.maximum(var, f(var))
        if d == 3:
            var = np.maximum(var, var.transpose(1, 0, 2))
        H = L // 2 + 1
        a = np.arange(H)
        hi, lo = np.meshgrid(a, a, indexing="ij")
        keep = lo <= hi
        order = np.argsort((hi * (hi + 1) // 2 + lo)[keep])
        rows = (hi[keep][order] * n1 + lo[keep][order]) if d == 3 else a  # each folded row's representative
        self.nrows = rows.size
        # GVc, GVv: G_far and Var sampled at the patch centres' columns, phase by phase (see ff_apply), in
        # float32: the centre kick rounded to nearest, its rounding error added to the departure bound and the
        # sum rounded up, so that centre -+ bound still holds every site's deferred sum (half the bytes to stream)
        rows_g, rows_v = Gfar.reshape(n0 * n1, n2)[rows], var.reshape(n0 * n1, n2)[rows]
        GVc, GVv = np.zeros((b, rows.size, Q[2]), np.float32), np.zeros((b, rows.size, Q[2]), np.float32)
        for ph in range(b):
            cols = ph + b * np.arange(Q[2])
            c32 = rows_g[:, cols].astype(np.float32)
            v = (rows_v[:, cols] + np.abs(rows_g[:, cols] - c32.astype(np.float64))) * (1.0 + 2.0 ** -50)
            v32 = v.astype(np.float32)
            v32 = np.where(v32.astype(np.float64) < v, np.nextafter(v32, np.float32(np.inf)), v32)
            GVc[ph], GVv[ph] = c32, v32
        if Q[2] <= 32:
            # short rows (3D): doubled, so that a patch row is one run of the vector loop rather than two
            # short ones (its split and remainders cost more than the bytes saved)
            GVc, GVv = np.concatenate([GVc, GVc], axis=2), np.concatenate([GVv, GVv], axis=2)
        self.GVc, self.GVv = GVc.reshape(-1), GVv.reshape(-1)
        P = Q[0] * Q[1] * Q[2]
        pr = dict(PRICES[d], **(prices or {}))
        self.prices = pr
        self.geo = np.zeros(N_GEO, np.int64)
        self.geo[:G_H] = [b0, b, R0, R, Q[0], Q[1], Q[2], F, int(pr["flush"] * N)]
        self.geo[G_H], self.geo[G_D3], self.geo[G_NROWS], self.geo[G_ROW] = L // 2 + 1, int(d == 3), self.nrows, GVc.shape[2]
        self.geo[G_P_EXACT:G_P_SCAN + 1] = [pr["exact"], pr["near"], pr["bound"], pr["catch"], pr["scan"]]
        self.geo[G_SWEEP] = sweep
        self.sweep = sweep
        # the patch of each coordinate, per axis (rows 0, 1, 2)
        self.pof = np.zeros((3, max(n0, n1, n2)), np.int64)
        for ax, (n, bb) in enumerate(((n0, b0), (n1, b), (n2, b))):
            self.pof[ax, :n] = np.arange(n) // bb
        self.ex = np.zeros(N, np.uint8)  # 1: the site is exact (current)
        self.elist = np.zeros((N, 4), np.int64)  # the exact sites: index, its three coordinates
        self.eacc = np.zeros(N)  # per listed exact site, the far field this batch has given it
        self.gidx = np.zeros(F + 1, np.int64)  # a catch-up's folded-table index of each batch event (_make_exact)
        self.B = np.zeros((2, P))  # per patch: the deferred sum at its centre site, the bound on departures
        self.smax = np.full(P, -np.inf)
        self.hits = np.zeros(Q[0] * Q[1], np.int64)  # the patch rows an event's bounds found at threshold
        self.colmax = np.zeros(2 * R + 1)  # the near box's running maxima per column, band by band
        # the batch's events by column (site, its coordinates), so that a catch-up's index pass reads rows
        self.fev = np.zeros((4, F + 1), np.int64)
        self.famp = np.zeros(F + 1)
        self.fi = np.zeros(N_FI, np.int64)
        self.ffs = np.zeros(N_FS)
        # the FFT's rounding, and that of the centre sums (<= F u sum|amp| max|G_far|, doubled)
        self.ffs[FS_FFT_C] = fft_error_coefficient(Gfar.reshape(kshape)) + 2.0 * F * 2.0 ** -53 * np.abs(Gfar).max()
        self.ffs[FS_HEADROOM] = headroom
        self.ffs[FS_REDEFER] = redefer
        self.ffs[FS_U] = 2.0 ** -24 if np.dtype(dtype) == np.float32 else 2.0 ** -53
        self.conv = fft.Convolver(Gfar.reshape(kshape), threads, planning, "float64")
        self.fft_seconds = 0.0  # wall time in the FFT pair since the counters were cleared (the bench's profile)

    def arrays(self):
        return (self.ex, self.elist, self.eacc, self.gidx, self.B, self.smax, self.GVc, self.GVv, self.Gf, self.Gf64, self.Gnear,
                self.hits, self.colmax, self.fev, self.famp, self.fi, self.ffs, self.geo, self.pof)

    def table_bytes(self) -> dict:
        """Bytes of the propagator-derived tables of this path (the folded ones, the near box, the bound
        tables), and of its per-site and per-patch state."""
        tables = sum(a.nbytes for a in (self.Gf, self.Gnear, self.GVc, self.GVv))
        if self.Gf64 is not self.Gf:
            tables += self.Gf64.nbytes
        state = sum(a.nbytes for a in (self.ex, self.elist, self.eacc, self.B, self.smax, self.hits, self.colmax, self.fev,
                                       self.famp))
        return {"tables": tables, "state": state, "fft_spectrum": self.conv.Khat.nbytes}

    def exact_sites(self) -> np.ndarray:
        """Per site: True where it is exact (current), False where its far field is deferred."""
        return self.ex != 0

    def clear_counters(self):
        self.fi[[F_TOTAL_WORK, F_CATCHUPS, F_FLUSHES, F_APPLIES, F_EXACT_WORK, F_CATCHUP_WORK, F_REDEFERRED]] = 0
        self.fi[F_CYC:F_CYC + len(PHASES)] = 0
        self.fft_seconds = 0.0

    def flush(self, state) -> None:
        nf = int(self.fi[F_NF])
        st = state
        if nf == 0:
            self.fi[F_FLUSH_NOW] = 0
            return
        src = self.fev[0, :nf]
        t = time.perf_counter()
        conv = self.conv.sources(core.scatter_sources, src, self.famp, nf)
        self.fft_seconds += time.perf_counter() - t
        ff_rebatch(st.stress, st.unstable, st.scalars[THR], conv, True, self.ex, self.elist, self.eacc, self.B, self.smax,
                   self.fi, self.ffs, *self.shape, self.geo, self.pof)

    def reset(self, state) -> None:
        st = state
        ff_rebatch(st.stress, st.unstable, st.scalars[THR], st.stress, False, self.ex, self.elist, self.eacc, self.B, self.smax,
                   self.fi, self.ffs, *self.shape, self.geo, self.pof)


class BoundViolation(RuntimeError):
    """A deferred site was found unstable: the far field's bounds did not hold (a bug, never expected)."""


def run_chunk(state, params, buffers, far: FarField, *, rest_target: float, limit_target: float,
              max_events: int) -> int:
    """interface.run_chunk on the deferred path: the same stop codes; the field is current on return."""
    st, p, b = state, params, buffers
    if p.stepped or p.annealed or p.kick not in (KICK_PROPAGATOR, KICK_WEAKEST):
        raise ValueError("the deferred far field runs exact dynamics with kick = propagator or weakest, "
                         "non-meanfield kernels only")
    ic = st.int_scalars
    ev0 = int(ic[EVENTS])
    # fixed rate holds 1% of the sites unstable and searches the weakest site at every event: its exact list
    # is mostly sites it needs again soon, and sending them back was no gain there (docs/performance.md 1b)
    far.geo[G_SWEEP] = 0 if p.protocol == FIXED_RATE else far.sweep
    far.reset(st)
    while True:
        left = int(max_events - (ic[EVENTS] - ev0))
        if left <= 0:  # core.run_chunk checks the budget first: a batch that ends on it ends the call
            code = MAX_EVENTS
            break
        code = ff_run(st.stress, st.plastic_strain, st.unstable, st.fenwick, st.row_counts, *p.shape,
                      st.scalars, ic, st.rng, p.protocol, p.kick, p.kick_amplitude, p.eps, p.fixed_strain,
                      p.n_target, p.max_kicks, b.avalanches, float(rest_target), float(limit_target), left, b.trace,
                      *far.arrays())
        if code != VIOLATED:
            far.flush(st)
        if code != BATCH_FULL or far.fi[F_VIOLATIONS]:
            break
    if far.fi[F_VIOLATIONS]:
        raise BoundViolation(f"deferred far field: {int(far.fi[F_VIOLATIONS])} deferred site(s) found unstable "
                             "(the bounds did not hold)")
    st.row_bounds[RB_BOUND] = np.inf  # the direct path's row bounds are unknown after this path ran
    ic[REASON] = code
    return code
