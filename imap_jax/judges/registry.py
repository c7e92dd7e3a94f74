"""Every judge by name: the one table `JUDGE=` reads (the Config looks the name up, the trainer
builds the judge).

    judge = get_judge(settings.judge, env, settings)  # settings: JudgeSettings -> base.Judge(fn, host)

A factory is `factory(env, settings) -> Judge` (`settings`: `judges.settings.JudgeSettings`, TIES
and the LLM_* keys). Adding a judge means writing its module in
`imap_jax/judges/` and one line in `JUDGES` below; nothing registers itself. (A test may add a
stand-in judge to `JUDGES` for its duration, e.g. with `pytest.MonkeyPatch.setitem`.)
"""
from __future__ import annotations

from typing import Dict, List

from imap_jax.judges import features, llm
from imap_jax.judges.base import Judge, JudgeFactory, rule_judge
from imap_jax.keys import ConfigError

JUDGES: Dict[str, JudgeFactory] = {
    "rule": rule_judge,                  # the paper's IMAP-Rule (any env, in the jit)
    "features": features.judge_factory,  # the LLM prompt's criteria scored in JAX (combat, in the jit)
    "llm": llm.judge_factory,            # the paper's IMAP-LLM (combat, on the host)
}


def judge_names() -> List[str]:
    return sorted(JUDGES)


def get_factory(name: str) -> JudgeFactory:
    """The factory of `JUDGE=name`; ConfigError names the known judges (the one check of the name)."""
    if name not in JUDGES:
        raise ConfigError(f"JUDGE={name} is unknown; choose one of {', '.join(judge_names())}.")
    return JUDGES[name]


def get_judge(name: str, env, settings) -> Judge:
    """Build the judge `name` for `env` from `settings` (a JudgeSettings)."""
    return get_factory(name)(env, settings)
