"""The judge interface, and the rule judge in its two forms (JAX in the jit, numpy on the host).

Label convention (used everywhere, tested): `p_a_better` is the probability that the FIRST
episode of a pair is preferred, `P(a > b)`. 1 means a is better, 0 means b is better.

An in-jit judge is a pure function on ONE pair, vmapped by the caller:

    judge(features_a [F], features_b [F], return_a [], return_b []) -> (p_a_better [], valid [])

A host judge (an LLM behind HTTP, a human) takes numpy arrays of many pairs and returns numpy
arrays; the trainer then runs each iteration as jitted rollout -> host judge -> jitted update.

The rule judge (the paper's IMAP-Rule) compares sparse episode returns. Ties are explicit, in
both forms alike (no default): `ties="drop"` (Algorithm 1 adds a pair only when one episode is
strictly better, so an equal pair is masked out) or `ties="half"` (a soft label 0.5, kept).
`rule_label` (JAX, one pair) and `rule_labels` (numpy, many pairs) share one definition and
give the same labels (tests/imap_jax/test_judges.py).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Tuple

import jax
import jax.numpy as jnp
import numpy as np

TIES = ("drop", "half")

PairJudge = Callable[[jax.Array, jax.Array, jax.Array, jax.Array], Tuple[jax.Array, jax.Array]]


class Judge(NamedTuple):
    """`fn` labels pairs; `host=False`: pure per-pair JAX function (see the module docstring);
    `host=True`: `fn(features_a [P, F], features_b, return_a [P], return_b [P]) -> (p [P], valid [P])`
    on numpy arrays, called between jitted calls."""

    fn: Callable
    host: bool = False


JudgeFactory = Callable[[object, object], Judge]   # (env, settings: JudgeSettings) -> Judge


def check_ties(ties: str) -> None:
    if ties not in TIES:
        raise ValueError(f"ties={ties!r} is unknown; choose one of {', '.join(TIES)}")


def _rule(xp, return_a, return_b, ties: str):
    """The rule on returns of any shape with the array module `xp` (jax.numpy or numpy)."""
    check_ties(ties)
    p = xp.where(return_a > return_b, 1.0, xp.where(return_a < return_b, 0.0, 0.5))
    tie = return_a == return_b
    valid = xp.logical_not(tie) if ties == "drop" else xp.ones_like(tie)
    return p.astype(xp.float32), valid


def rule_label(return_a: jax.Array, return_b: jax.Array, ties: str) -> Tuple[jax.Array, jax.Array]:
    """Rule judge on one pair of sparse returns, in JAX: `[], [] -> (p_a_better [] float32,
    valid [] bool)`. `ties='drop'`: equal returns give an invalid pair (label 0.5, masked out);
    `ties='half'`: equal returns give a valid pair with label 0.5."""
    return _rule(jnp, return_a, return_b, ties)


def rule_labels(returns_a, returns_b, ties: str) -> Tuple[np.ndarray, np.ndarray]:
    """Rule judge on the host, in numpy: `[P], [P] -> (p [P] float32, valid [P] bool)`, the
    labels of `rule_label` (returns compared in float32, as JAX does by default)."""
    ra, rb = np.asarray(returns_a, np.float32), np.asarray(returns_b, np.float32)
    return _rule(np, ra, rb, ties)


def rule_judge(env, settings) -> Judge:
    """`JUDGE=rule` (any env): sparse returns compared in the jit, ties as `settings.ties` (TIES)."""
    del env
    ties = settings.ties

    def judge(features_a, features_b, return_a, return_b):
        del features_a, features_b
        return rule_label(return_a, return_b, ties)

    return Judge(judge, host=False)
