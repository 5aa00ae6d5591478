"""world_server.rng against numpy: SeedSequence words, PCG64 seeding, states and draws, bit for bit."""

import numpy as np
import pytest

from world_server import rng
from world_server.domains import trial_seed

SEEDS = [0, 1, 2, 12345, 2**31, 2**32 - 1] + np.random.default_rng(0).integers(0, 2**32, 200).tolist()


def test_seed_sequence_words_match_numpy():
    for seed in SEEDS[:60]:
        for entropy in ([seed], [seed, 7], [seed, 1, 2, 3, 4, 5]):
            words = rng.seed_sequence_words(np.array(entropy, np.uint64), 9)
            assert words.tolist() == np.random.SeedSequence(entropy).generate_state(9).tolist()


def test_seeded_state_and_draws_match_pcg64():
    st = rng.new_state()
    for seed in SEEDS:
        rng.seed_state(st, seed)
        generator = np.random.default_rng(seed)
        assert rng.as_state(st) == generator.bit_generator.state
        for n in (1, 2, 3, 7, 8, 100, 2**31 + 5, 2**32):
            assert rng.below(st, n) == generator.integers(n)
        assert rng.next_uint64(st) == generator.bit_generator.random_raw()
        assert rng.as_state(st) == generator.bit_generator.state


@pytest.mark.parametrize(
    "population, size", [(1, 1), (5, 5), (10, 1), (256, 12), (300, 299), (20_000, 500), (20_000, 20_000)]
)
def test_sample_matches_choice_without_replacement(population, size):
    st = rng.new_state()
    for seed in SEEDS[:20]:
        rng.seed_state(st, seed)
        generator = np.random.default_rng(seed)
        out = np.empty(size, np.int64)
        for _ in range(2):
            rng.sample(st, population, out)
            assert out.tolist() == generator.choice(population, size, replace=False).tolist()


def test_seed_any_and_load_state():
    st = rng.new_state()
    for seed in (2**32, 2**80 + 3, np.random.SeedSequence(9), [1, 2]):
        rng.seed_any(st, seed)
        assert rng.as_state(st) == np.random.default_rng(seed).bit_generator.state
    with pytest.raises(ValueError, match="PCG64"):
        rng.seed_any(st, np.random.MT19937(1))


def test_trial_seed_is_seed_sequences_first_word():
    for seed, trial in [(0, 1), (4, 3000), (2**32 - 1, 2**32 - 1), (2**32, 1), (3, 2**40)]:
        assert trial_seed(seed, trial) == int(np.random.SeedSequence([seed, trial]).generate_state(1)[0])
