"""The `features` judge: obvious pairs, ties, antisymmetry, jit + vmap, registry."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs.combat import features as combat_features
from imap_jax.judges import features as feature_judge

N_ALLIES, N_ENEMIES, MAX_STEPS = 3, 4, 100


def episode(ally_health=(1.0, 1.0, 1.0), enemy_health=(0.0, 0.0, 0.0, 0.0),
            ally_shield=(0.0, 0.0, 0.0), enemy_shield=(0.0, 0.0, 0.0, 0.0), steps=50, won=None):
    """Features `[F]` of one episode in the `envs.combat.features` layout; deaths from health."""
    ally_health, enemy_health = np.asarray(ally_health), np.asarray(enemy_health)
    enemy_deaths = int((enemy_health == 0).sum())
    won = float(enemy_deaths == N_ENEMIES) if won is None else float(won)
    f = np.concatenate([
        np.zeros(N_ALLIES), ally_health, ally_shield,
        np.ones(N_ENEMIES), enemy_health, enemy_shield,
        [(ally_health == 0).sum(), enemy_deaths, steps, float((ally_health == 0).all()) * (1 - won),
         won],
    ]).astype(np.float32)
    assert f.shape == (combat_features.num_features(N_ALLIES, N_ENEMIES),)
    unpacked = combat_features.unpack(f, N_ALLIES, N_ENEMIES)
    np.testing.assert_allclose(unpacked["ally_health"], ally_health, rtol=1e-6)
    return f


@pytest.fixture(scope="module")
def batch_judge():
    judge = feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS)
    return jax.jit(jax.vmap(judge))


def label(batch_judge, pairs):
    fa = jnp.stack([a for a, _ in pairs])
    fb = jnp.stack([b for _, b in pairs])
    zeros = jnp.zeros(len(pairs))
    p, valid = batch_judge(fa, fb, zeros, zeros)
    assert p.shape == valid.shape == (len(pairs),)
    assert bool(valid.all())
    return np.asarray(p)


def test_obvious_pairs_prefer_the_better_episode(batch_judge):
    win_clean = episode()
    loss_wiped = episode(ally_health=(0, 0, 0), enemy_health=(0.5, 0.5, 1.0, 1.0))
    more_enemy_damage = episode(ally_health=(0, 0, 0), enemy_health=(0.1, 0.1, 0.2, 1.0))
    healthier_win = episode(ally_health=(0.9, 0.9, 0.9))
    weaker_win = episode(ally_health=(0.9, 0.2, 0.0))
    short_win, long_win = episode(steps=20), episode(steps=90)
    kept_shields = episode(ally_shield=(1.0, 1.0, 1.0), enemy_health=(0.5, 0, 0, 0))
    lost_shields = episode(ally_shield=(0.0, 0.0, 0.0), enemy_health=(0.5, 0, 0, 0))
    p = label(batch_judge, [
        (win_clean, loss_wiped),
        (more_enemy_damage, loss_wiped),
        (healthier_win, weaker_win),
        (short_win, long_win),
        (kept_shields, lost_shields),
    ])
    assert p[0] > 0.999  # a clean win against a wipe-out
    assert np.all(p > 0.5), p
    # a loss that still removed more enemy health is better, but far from a win
    assert p[1] > 0.9


def test_a_win_beats_any_loss(batch_judge):
    narrow_win = episode(ally_health=(0.01, 0.0, 0.0), ally_shield=(0.0, 0.0, 0.0), steps=100)
    timed_out_unharmed = episode(ally_health=(1.0, 1.0, 1.0), ally_shield=(1.0, 1.0, 1.0),
                                 enemy_health=(0.01, 0.0, 0.0, 0.0), enemy_shield=(1, 0, 0, 0),
                                 steps=100)
    p = label(batch_judge, [(narrow_win, timed_out_unharmed)])
    assert p[0] > 0.99


def test_ties_are_exactly_half_and_labels_antisymmetric(batch_judge):
    a = episode(ally_health=(0.3, 0.0, 0.7), enemy_health=(0.0, 0.2, 0.0, 0.0))
    b = episode(ally_health=(0.5, 0.5, 0.0), enemy_health=(0.1, 0.0, 0.0, 0.3), steps=70)
    long_loss = episode(ally_health=(0, 0, 0), enemy_health=(1, 1, 1, 1), steps=90)
    short_loss = episode(ally_health=(0, 0, 0), enemy_health=(1, 1, 1, 1), steps=10)
    p = label(batch_judge, [(a, a), (a, b), (b, a), (long_loss, short_loss)])
    assert p[0] == 0.5
    assert p[3] == 0.5  # the episode length only counts for wins
    assert p[1] + p[2] == pytest.approx(1.0, abs=1e-6)
    assert p[1] != 0.5


def test_vmapped_matches_single_pair_and_hard_labels():
    judge = feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS)
    a, b = episode(), episode(ally_health=(0.5, 0.5, 0.5))
    p_single, valid_single = jax.jit(judge)(a, b, 0.0, 1.0)  # returns are ignored
    assert p_single.shape == () and bool(valid_single)
    hard = feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS,
                                            temperature=0.0)
    p_hard, _ = jax.vmap(hard)(jnp.stack([a, b, a]), jnp.stack([b, a, a]),
                               jnp.zeros(3), jnp.zeros(3))
    np.testing.assert_array_equal(np.asarray(p_hard), [1.0, 0.0, 0.5])
    expected = jax.nn.sigmoid(
        (feature_judge.feature_score(a, N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS)
         - feature_judge.feature_score(b, N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS))
        / feature_judge.DEFAULT_TEMPERATURE)
    assert float(p_single) == pytest.approx(float(expected), rel=1e-6)


def test_score_terms_follow_the_documented_weights():
    w = feature_judge.FeatureWeights()
    win = episode(ally_health=(1.0, 0.5, 0.0), steps=25)
    expected = (w.win + w.ally_health * 0.5 + w.enemy_health * 1.0 + w.enemy_shield * 1.0
                - w.ally_deaths / 3 + w.enemy_deaths * 1.0 + w.short_win * 0.75)
    got = feature_judge.feature_score(win, N_ALLIES, N_ENEMIES, max_steps=MAX_STEPS)
    assert float(got) == pytest.approx(expected, rel=1e-6)


def test_weight_overrides_and_bad_arguments():
    # with the health terms off and deaths weighted heavily, fewer deaths wins over more health
    judge = feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, ally_health=0.0,
                                             ally_deaths=5.0, max_steps=MAX_STEPS)
    one_dead = episode(ally_health=(1.0, 1.0, 0.0), won=0, enemy_health=(1, 1, 1, 1))
    none_dead = episode(ally_health=(0.1, 0.1, 0.1), won=0, enemy_health=(1, 1, 1, 1))
    p, _ = judge(none_dead, one_dead, 0.0, 0.0)
    assert float(p) > 0.99
    with pytest.raises(ValueError, match="unknown feature weights"):
        feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, bravery=1.0)
    with pytest.raises(ValueError, match="temperature"):
        feature_judge.make_feature_judge(N_ALLIES, N_ENEMIES, temperature=-1.0)


def test_registered_as_judge_features():
    from imap_jax.judges import registry

    env = SimpleNamespace(name="protoss_3_vs_4", num_allies=N_ALLIES, num_enemies=N_ENEMIES,
                          episode_length=MAX_STEPS)
    judge = registry.get_judge("features", env, SimpleNamespace(ties="drop"))
    assert not judge.host
    p, valid = judge.fn(episode(), episode(ally_health=(0, 0, 0), won=0,
                                           enemy_health=(1, 1, 1, 1)), 0.0, 0.0)
    assert float(p) > 0.99 and bool(valid)
    with pytest.raises(ValueError, match="combat env"):
        feature_judge.judge_factory(SimpleNamespace(name="halfcheetah_2x3"), None)
