"""The progress line estimates the time left only from a rate measured after the first chunk.

The first chunk of every rank carries the JIT compile: the default run's first line once said
"47 s (about 90595 s left)" for a run that took 100 s. A fake clock drives :class:`_Progress`.
"""
import logging
from types import SimpleNamespace

import pytest

from epm_mpi import ensemble


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _progress(monkeypatch, n=16, ranks=1):
    clock = Clock()
    monkeypatch.setattr(ensemble.time, "monotonic", clock)
    scene = SimpleNamespace(run=SimpleNamespace(realisations=n, warmup_strain=50.0, strain=4000.0))
    p = ensemble._Progress(scene, SimpleNamespace(size=ranks), show=False, log_every=1.0)
    return p, clock


def _lines(caplog):
    return [r.getMessage() for r in caplog.records if r.getMessage().startswith("progress:")]


def test_no_estimate_before_the_first_measured_rate(monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger=ensemble.log.name)
    p, clock = _progress(monkeypatch)
    clock.t = 47.0                       # a slow first chunk (the compile): little strain done
    p.update(0, 0, 33.84 / 4050.0)
    clock.t = 48.0                       # still only the one sample: no rate yet
    p.update(0, 0, 33.84 / 4050.0)
    lines = _lines(caplog)
    assert len(lines) == 2
    assert all("estimating the time left" in s and "about" not in s for s in lines)
    # from here the chunks run at the compiled speed: 0.1 realisation per second
    clock.t = 58.0
    f0 = 33.84 / 4050.0
    p.update(0, 1, f0 + 1.0)
    last = _lines(caplog)[-1]
    assert "about" in last
    left = p.time_left(58.0, f0 + 1.0)
    assert f"(about {ensemble.duration(left)} left)" in last  # in minutes here: 163 s
    # rate 1.0 / (58 - 47) realisation/s -> (16 - f) / rate; the compile-inclusive rate would say ~570 s
    assert left == pytest.approx((16 - f0 - 1.0) * 11.0, rel=1e-3)


def test_every_working_rank_must_have_reported(monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger=ensemble.log.name)
    p, clock = _progress(monkeypatch, n=16, ranks=2)
    clock.t = 40.0
    p.update(0, 0, 0.01)                  # rank 0 is past its compile, rank 1 is still compiling
    clock.t = 45.0
    p.update(0, 0, 0.5)
    assert "estimating" in _lines(caplog)[-1]
    assert p.time_left(45.0, 0.5) is None
    clock.t = 50.0
    p.update(1, 0, 0.01)                  # now both have: the baseline starts here
    clock.t = 60.0
    p.update(0, 1, 1.5)
    assert p.time_left(60.0, 0.01 + 1.5) == pytest.approx(10.0 * (16 - 1.51) / (1.51 - 0.51))
    assert " left)" in _lines(caplog)[-1] and "estimating" not in _lines(caplog)[-1]


def test_fewer_realisations_than_ranks(monkeypatch):
    p, clock = _progress(monkeypatch, n=1, ranks=4)   # three ranks have nothing to do
    clock.t = 10.0
    p.update(2, 0, 0.2)
    clock.t = 20.0
    p.update(2, 0, 0.4)
    assert p.time_left(20.0, 0.4) == pytest.approx(10.0 * 0.6 / 0.2)
