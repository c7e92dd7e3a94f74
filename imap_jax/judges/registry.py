"""Every judge by name: the one table `JUDGE=` reads (Config checks the name, the trainer builds it).

    judge = get_judge(config.judge, env, config)      # -> base.Judge(fn, host)

A factory is `factory(env, config) -> Judge`. Adding a judge means writing its module in
`imap_jax/judges/` and one line in `JUDGES` below; nothing registers itself. (A test may add a
stand-in judge to `JUDGES` for its duration, e.g. with `pytest.MonkeyPatch.setitem`.)
"""
from __future__ import annotations

from typing import Dict, List

from imap_jax.judges import features, llm
from imap_jax.judges.base import Judge, JudgeFactory, rule_judge

JUDGES: Dict[str, JudgeFactory] = {
    "rule": rule_judge,                  # the paper's IMAP-Rule (any env, in the jit)
    "features": features.judge_factory,  # the LLM prompt's criteria scored in JAX (combat, in the jit)
    "llm": llm.judge_factory,            # the paper's IMAP-LLM (combat, on the host)
}


def judge_names() -> List[str]:
    return sorted(JUDGES)


def get_judge(name: str, env, config) -> Judge:
    """Build the judge `name` for `env` and `config`; KeyError names the known judges."""
    if name not in JUDGES:
        raise KeyError(f"judge {name!r} is unknown; known: {', '.join(judge_names())}")
    return JUDGES[name](env, config)
