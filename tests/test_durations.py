"""Avalanche durations: from the first yield to the last (T) and from the onset to the end (T_onset)."""
import numpy as np

from epm_mpi.observables import bin_counts, scene_edges
from epm_mpi.protocols import run_realisation
from epm_mpi.scene import scene_from_dict


def test_onset_duration_adds_the_wait_for_the_first_yield():
    """Extremal: after a load exactly one site is unstable, so the first yield comes after an Exp(1) wait.

    T_onset - T is that wait: its mean over n avalanches is 1 within 5/sqrt(n), its
    fraction below 0.5 is 1 - e^-0.5 within 5 binomial sigmas; and T_onset_counts is
    the histogram of the per-avalanche values.
    """
    sc = scene_from_dict({}, ["lattice.L=16", "run.warmup_strain=2", "run.strain=50",
                              "observables.record=S,T,avalanches"])
    o = run_realisation(sc, 0)
    T, Ton = o["aval_T"], o["aval_T_onset"]
    n = T.size
    assert n > 2000
    wait = Ton - T
    assert np.all(wait > 0)
    assert abs(wait.mean() - 1.0) < 5 / np.sqrt(n)
    p = 1 - np.exp(-0.5)
    assert abs(np.mean(wait < 0.5) - p) < 5 * np.sqrt(p * (1 - p) / n)
    edges = scene_edges(sc)["T"]
    np.testing.assert_array_equal(o["T_onset_counts"], bin_counts(Ton, edges))
    np.testing.assert_array_equal(o["T_counts"], bin_counts(T, edges))
    one_event = T == 0
    assert one_event.mean() > 0.05 and o["T_counts"][0] >= one_event.sum()  # T = 0 is underflow
    assert o["T_onset_counts"][0] < 0.01 * n  # T_onset is not


def test_forced_yield_starts_at_the_onset():
    """kick = weakest: the avalanche's first event is the forced yield at the onset, so T_onset = T."""
    sc = scene_from_dict({}, ["lattice.L=16", "protocol.kind=fixed_stress", "protocol.kick=weakest",
                              "protocol.sigma=0.45", "run.warmup_strain=1", "run.strain=3",
                              "observables.record=S,T,avalanches"])
    o = run_realisation(sc, 0)
    assert o["aval_T"].size > 50
    np.testing.assert_array_equal(o["aval_T_onset"], o["aval_T"])
