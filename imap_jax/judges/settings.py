"""The judges' settings: JUDGE, TIES and the LLM judge's LLM_* keys (`JudgeSettings`), with the
LLM judge's defaults and the environment variables that stand in for keys left out.

    JudgeSettings.of(config).filled(out_dir)   # -> {llm key: value} for the LLM_* keys left at None

A key of `LLM_URL`, `LLM_MODEL`, `LLM_CACHE`, `LLM_CONCURRENCY`, `LLM_TIMEOUT_S`, `LLM_FORM` left
out takes the environment variable of the same name, else the default below, once, when the
Config is built (JUDGE=llm only); config.json keeps the value, so RESUME asks the same judge.
"""
from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, Dict, Mapping, Optional, Tuple

from imap_jax.judges.base import TIES
from imap_jax.judges.llm_forms import default_form, get_form
from imap_jax.keys import ConfigError, Section, convert, need

DEFAULT_URL = "http://127.0.0.1:8080"
DEFAULT_MODEL = "Qwen/Qwen3-4B"
CACHE_FILE = "llm_judge_cache.jsonl"   # LLM_CACHE's default, under OUT_DIR
LLM_CACHE_OFF = "off"                  # LLM_CACHE=off: answers kept in memory only

# LLM key -> (environment variable, default); a key left at None takes the variable, else the
# default (`llm_cache`: None here means <OUT_DIR>/CACHE_FILE; `llm_form`: the model's, `default_form`)
SETTINGS: Dict[str, Tuple[str, object]] = {
    "llm_url": ("LLM_URL", DEFAULT_URL),
    "llm_model": ("LLM_MODEL", DEFAULT_MODEL),
    "llm_cache": ("LLM_CACHE", None),
    "llm_concurrency": ("LLM_CONCURRENCY", 8),
    "llm_timeout_s": ("LLM_TIMEOUT_S", 30.0),
    "llm_form": ("LLM_FORM", None),
}


@dataclass(frozen=True)
class JudgeSettings(Section):
    """Who labels the pairs (JUDGE), what an equal pair is (TIES), and the LLM judge's server."""

    judge: str = "rule"
    ties: str = "drop"   # drop (equal returns: no label) | half (label 1/2, the paper's >=)
    # JUDGE=llm (imap_jax/judges/llm.py); None = the environment variable, else the default (`filled`)
    llm_url: Optional[str] = None          # OpenAI-compatible server, e.g. http://127.0.0.1:8000
    llm_model: Optional[str] = None        # the model name it serves (part of the cache key)
    llm_cache: Optional[str] = None        # answer cache (JSON lines); default <OUT_DIR>/llm_judge_cache.jsonl; off: in memory
    llm_concurrency: Optional[int] = None  # requests in flight (default 8)
    llm_timeout_s: Optional[float] = None  # per request (default 30)
    llm_form: Optional[str] = None         # prompt form (llm_forms.FORMS); default follows the model: rating for Gemma 3 270M, else chat

    def filled(self, out_dir: str, environ: Mapping[str, str] = os.environ) -> Dict[str, Any]:
        """JUDGE=llm: `{key: value}` for each LLM_* key left at None, from `$LLM_*` or the default
        (the cache under `out_dir`, the form the model's); `{}` for any other judge."""
        if self.judge != "llm":
            return {}
        hints = {f.name: str(f.type) for f in dataclasses.fields(JudgeSettings)}
        out: Dict[str, Any] = {}
        for key, (variable, default) in SETTINGS.items():
            text = environ.get(variable, "").strip()
            if getattr(self, key) is None:
                try:
                    value = convert(text, hints[key], default, key) if text else None
                except ConfigError as err:
                    raise ConfigError(f"the environment variable {err}") from None
                out[key] = default if value is None else value
        if out.get("llm_cache", self.llm_cache) is None:
            out["llm_cache"] = os.path.join(out_dir, CACHE_FILE)
        if out.get("llm_form", self.llm_form) is None:   # the model's measured best (a config.json from before the key too)
            out["llm_form"] = default_form(out.get("llm_model", self.llm_model))
        return out

    def check(self) -> None:
        need(self.ties in TIES, f"TIES={self.ties} is unknown; choose drop or half.")
        if self.llm_form is not None:   # the judges' own lookup, its error as one config line
            try:
                get_form(self.llm_form)
            except ValueError as err:
                raise ConfigError(f"LLM_FORM={self.llm_form} is unknown: {err}.") from None
        for key, ok, rule in (
                ("llm_url", lambda v: v.startswith(("http://", "https://")), "must start with http:// or https://"),
                ("llm_model", bool, "must name a model"),
                ("llm_cache", bool, "must be a file path"),
                ("llm_concurrency", lambda v: v >= 1, "must be at least 1"),
                ("llm_timeout_s", lambda v: v > 0, "must be positive")):
            value = getattr(self, key)
            need(value is None or ok(value), f"{key.upper()}={value} {rule}.")
