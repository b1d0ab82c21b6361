"""The observable declarations: incomplete ones fail loudly, naming what is missing; merge follows them."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from epm_mpi import observables as obs
from epm_mpi import store


def _shape(scene, edges):
    return (2,)


@pytest.mark.parametrize("kw, words", [
    ({"description": ""}, ["'Q_counts'", "no description"]),
    ({"description": "   "}, ["'Q_counts'", "no description"]),
    ({"merge": "average"}, ["'Q_counts'", "'average'", "sum", "concatenate"]),
    ({"merge": "concatenate"}, ["'Q_counts'", "ragged"]),
])
def test_array_declared_without_description_or_merge_rule_is_refused(kw, words):
    args = {"name": "Q_counts", "dtype": np.int64, "shape": _shape, "merge": "sum", "description": "counts of Q"}
    args.update(kw)
    with pytest.raises(obs.DeclarationError) as ei:
        obs.ArraySpec(**args)
    for w in words:
        assert w in str(ei.value)


def test_observable_without_a_feed_is_refused():
    a = obs.ArraySpec("Q_counts", np.int64, _shape, "sum", "counts of Q")
    with pytest.raises(obs.DeclarationError, match="'Q'.*feed"):
        obs.ObservableSpec("Q", "a new observable", (a,))


def test_declarations_must_match_the_registry():
    """A recordable observable declared here but not in registry.OBSERVABLES (or the reverse) fails."""
    extra = obs.ObservableSpec("Q", "a new observable", (obs.ArraySpec("Q_counts", np.int64, _shape, "sum", "Q"),),
                               fed_by="nothing yet")
    with pytest.raises(obs.DeclarationError, match="registry.OBSERVABLES"):
        obs._index(obs.DECLARED + (extra,))
    with pytest.raises(obs.DeclarationError, match="registry.OBSERVABLES"):
        obs._index(tuple(o for o in obs.DECLARED if o.name != "px"))
    twice = dataclasses.replace(obs.DECLARED[0], name="again", when=lambda scene: False)
    with pytest.raises(obs.DeclarationError, match="'counts' declared twice"):
        obs._index(obs.DECLARED + (twice,))


def test_every_stored_dataset_has_a_description():
    for name in obs.ARRAYS:
        assert store.DESCRIPTIONS[name].strip(), name


def test_merge_follows_the_declared_rules():
    a = {"counts": np.array([1, 2, 3, 4]), "sigma_drift": np.full(1, np.nan), "cycle_period": np.array([3]),
         "aval_S": np.array([1.0, 2.0])}
    b = {"counts": np.array([10, 20, 30, 40]), "sigma_drift": np.array([0.5]), "cycle_period": np.array([7]),
         "aval_S": np.array([5.0])}
    m = obs.merge([a, b])
    assert m["counts"].tolist() == [11, 22, 33, 44]
    assert m["sigma_drift"].tolist() == [0.5]
    assert m["cycle_period"].tolist() == [7]
    assert m["aval_S"].tolist() == [1.0, 2.0, 5.0]
    assert np.isnan(obs.merge([{"sigma_drift": np.full(1, np.nan)}] * 2)["sigma_drift"][0])


def test_merge_refuses_an_undeclared_array():
    with pytest.raises(obs.DeclarationError, match="'Q_counts'"):
        obs.merge([{"Q_counts": np.zeros(2)}])
    with pytest.raises(obs.DeclarationError, match="'wall_time'"):  # per realisation only: never merged
        obs.merge([{"wall_time": np.zeros(1)}])
