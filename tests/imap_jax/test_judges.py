"""The judges' wing: the rule judge in its two forms (JAX in the jit, numpy on the host) give the
same labels, ties included; the registry's table is the one list of judges."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from imap_jax.judges import base, registry
from imap_jax.keys import ConfigError


def test_rule_judge_labels_and_ties():
    ra, rb = jnp.array([2.0, 1.0, 3.0]), jnp.array([1.0, 2.0, 3.0])
    p, valid = jax.vmap(lambda a, b: base.rule_label(a, b, "drop"))(ra, rb)
    np.testing.assert_array_equal(p, [1.0, 0.0, 0.5])
    np.testing.assert_array_equal(valid, [True, True, False])
    p, valid = jax.vmap(lambda a, b: base.rule_label(a, b, "half"))(ra, rb)
    np.testing.assert_array_equal(p, [1.0, 0.0, 0.5])
    np.testing.assert_array_equal(valid, [True, True, True])


@pytest.mark.parametrize("ties", base.TIES)
def test_rule_label_forms_agree_on_random_returns_with_ties(ties):
    rng = np.random.default_rng(0)
    # sparse returns (-1, 0, 1: most pairs tie), a few repeated dense values, signed zeros and
    # infinities; a and b also share entries on purpose
    values = np.array([-1.0, 0.0, 1.0, 0.25, -3.5, -0.0, np.inf, -np.inf], np.float32)
    ra = rng.choice(values, 500, p=[0.3, 0.3, 0.2, 0.05, 0.05, 0.04, 0.03, 0.03])
    rb = np.where(rng.random(500) < 0.3, ra, rng.choice(values, 500))
    p_jit, valid_jit = jax.device_get(jax.jit(jax.vmap(lambda a, b: base.rule_label(a, b, ties)))(ra, rb))
    p_np, valid_np = base.rule_labels(ra, rb, ties)
    assert p_np.dtype == p_jit.dtype == np.float32 and valid_np.dtype == valid_jit.dtype == bool
    np.testing.assert_array_equal(p_np, p_jit)
    np.testing.assert_array_equal(valid_np, valid_jit)
    tie = ra == rb
    assert 100 < tie.sum() < 400 and (p_np[tie] == 0.5).all()
    np.testing.assert_array_equal(valid_np, ~tie if ties == "drop" else np.ones(500, bool))
    # a batch straight through the JAX form (no vmap) agrees too
    np.testing.assert_array_equal(base.rule_label(jnp.asarray(ra), jnp.asarray(rb), ties)[0], p_np)


def test_rule_label_forms_reject_an_unknown_tie_policy():
    with pytest.raises(ValueError, match="ties='coin'"):
        base.rule_label(jnp.zeros(()), jnp.zeros(()), "coin")
    with pytest.raises(ValueError, match="ties='coin'"):
        base.rule_labels(np.zeros(2), np.zeros(2), "coin")


def test_registry_is_the_one_table_of_judges():
    class Cfg:
        ties = "half"
    assert registry.judge_names() == ["features", "llm", "rule"] == sorted(registry.JUDGES)
    judge = registry.get_judge("rule", None, Cfg())
    assert not judge.host
    p, valid = judge.fn(jnp.zeros(2), jnp.zeros(2), jnp.array(1.0), jnp.array(1.0))
    assert float(p) == 0.5 and bool(valid)
    with pytest.raises(ConfigError, match="JUDGE=nope is unknown; choose one of features, llm, rule"):
        registry.get_judge("nope", None, Cfg())
