"""The learning-rate schedule: constant by default (the recipe), an exponential decay to the final factor when
asked, never before the cut is frozen."""

import itertools

import pytest

from nbvh.worker.engine.config import TrainConfig
from nbvh.worker.engine.trainer import learning_rate_at


def test_constant_by_default():
    tc = TrainConfig(learning_rate=0.01)
    assert {learning_rate_at(s, 1000, 300, tc) for s in range(1000)} == {0.01}


def test_decay_reaches_the_final_factor_and_is_monotone():
    tc = TrainConfig(learning_rate=0.01, lr_decay_start=0.6, lr_final_factor=0.05)
    rates = [learning_rate_at(s, 1000, 300, tc) for s in range(1000)]
    assert rates[:600] == [0.01] * 600
    assert rates[-1] == pytest.approx(0.01 * 0.05)
    assert all(a >= b for a, b in itertools.pairwise(rates))


def test_decay_waits_for_the_frozen_cut():
    tc = TrainConfig(learning_rate=0.01, lr_decay_start=0.1, lr_final_factor=0.1)
    rates = [learning_rate_at(s, 1000, 300, tc) for s in range(1000)]
    assert rates[:301] == [0.01] * 301 and rates[301] < 0.01
