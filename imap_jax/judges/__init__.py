"""The preference judges: who says which of two episodes was better.

    base.py        the Judge interface, the label convention, the rule judge (JAX and numpy forms)
    registry.py    every judge by name (`JUDGE=rule | features | llm`); the only place that knows them
    settings.py    `JudgeSettings`: JUDGE, TIES, the LLM_* keys, their defaults and environment variables
    features.py    `features`: the LLM prompt's criteria scored in pure JAX, inside the jit
    llm_prompt.py  `llm`: trajectory summaries, the paper's Appendix B.2 prompt, answer parsing
    llm_client.py  `llm`: the chat-completions POST, its failure kinds, the answer cache
    llm.py         `llm`: the host-side judge (both orders, retries, fallbacks, stats), its settings

Pair sampling and the preference buffer live in `imap_jax/preferences.py`; docs/judges.md.
"""
