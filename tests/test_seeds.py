"""The seed table (hybridrl.seeds): each stream's seeds are distinct within its documented
index range and across run seeds, the rules are the ones the call sites use, and an unknown
stream is refused."""

from __future__ import annotations

import itertools

import pytest

from hybridrl import seeds


@pytest.mark.parametrize("stream", sorted(seeds.BOUNDS))
def test_streams_do_not_repeat_within_their_bounds(stream):
    bounds = seeds.BOUNDS[stream]
    # the edges of each index range (the full product would be too large) and run seeds 0..3
    grid = [sorted({0, 1, b // 2, b - 2, b - 1}) for b in bounds]
    got = {}
    for s in range(4):
        for idx in itertools.product(*grid):
            v = seeds.derive(stream, s, *idx)
            assert v not in got, (stream, s, idx, got.get(v))
            got[v] = (s, idx)
    # one past the bound repeats a seed: the bound is the real one, not a loose guess
    if len(bounds) == 1:
        assert seeds.derive(stream, 0, bounds[0]) == seeds.derive(stream, 1, 0)
    else:
        assert seeds.derive(stream, 0, 0, bounds[-1]) == seeds.derive(stream, 0, 1, 0)


def test_the_rules_are_the_pipeline_seeds():
    assert seeds.derive("dagger_env", 3, 2, 5) == 3 * 104_729 + 2000 + 5
    assert seeds.derive("selection", 7) == 90_007
    assert seeds.derive("sac_explore", 2) == 27 and seeds.derive("sac_explore", 2, 10) == 37
    with pytest.raises(ValueError, match="seed stream 'goals'; allowed: demo_env"):
        seeds.derive("goals", 0)


def test_spawn_gives_independent_63_bit_seeds():
    a, b = seeds.spawn(0, 1), seeds.spawn(0, 2)
    assert a != b and 0 <= a < 2**63 and seeds.spawn(0, 1) == a
