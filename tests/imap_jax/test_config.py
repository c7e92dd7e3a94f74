"""Config: overrides, family defaults, derived values, and validation errors that say what to change."""
import dataclasses

import pytest

from imap_jax.config import Config, ConfigError, parse_overrides


def test_defaults_follow_appendix_c_per_family():
    mujoco = parse_overrides(["ENV=halfcheetah"])
    assert mujoco.env == "halfcheetah_2x3"
    assert (mujoco.lr, mujoco.minibatch_size, mujoco.hidden) == (3e-4, 512, 256)
    assert (mujoco.gamma, mujoco.clip_eps, mujoco.gae_lambda, mujoco.epochs, mujoco.ent_coef) == (0.99, 0.2, 0.95, 10, 0.01)
    combat = parse_overrides(["ENV=protoss_5_vs_5"])
    assert (combat.lr, combat.minibatch_size, combat.hidden) == (5e-4, 256, 128)


def test_overrides_are_case_insensitive_and_typed():
    cfg = parse_overrides(["env=toy_discrete", "Algo=sparse_mappo", "TOTAL_STEPS=1e5", "SHARE_PARAMS=false",
                           "LR=1e-3", "ENV_EPISODE_LENGTH=8", "NUM_ENVS=4", "ROLLOUT_LEN=16", "MINIBATCH_SIZE=16"])
    assert (cfg.env, cfg.algo, cfg.total_steps, cfg.share_params, cfg.lr) == ("toy_discrete", "sparse_mappo", 100000, False, 1e-3)
    assert cfg.env_kwargs == {"episode_length": 8}
    assert (cfg.batch_size, cfg.num_minibatches, cfg.num_iterations) == (64, 4, 1562)


@pytest.mark.parametrize("args, phrase", [
    (["ENV=halfcheeta"], "ENV=halfcheeta is unknown"),
    (["ALGO=qmix"], "ALGO=qmix is unknown"),
    (["NUM_ENVS=10", "ROLLOUT_LEN=10", "MINIBATCH_SIZE=512"], "MINIBATCH_SIZE=512 does not divide the batch"),
    (["LR=-1"], "LR=-1.0 must be positive"),
    (["ENT_COEF=-0.1"], "ENT_COEF=-0.1 must be >= 0"),
    (["GAMMA=1.0"], "GAMMA=1.0 must be in [0, 1)"),
    (["TOTAL_STEPS=10"], "TOTAL_STEPS=10 is below one iteration"),
    (["LOCAL_DELTA=approx"], "LOCAL_DELTA=approx is unknown"),
    (["TIES=coin"], "TIES=coin is unknown"),
    (["ACTOR=gru", "NUM_ENVS=6", "ROLLOUT_LEN=10", "MINIBATCH_SIZE=15"], "4 minibatches (NUM_ENVS*ROLLOUT_LEN/MINIBATCH_SIZE) must divide NUM_ENVS=6"),
    (["JUDGE=oracle"], "JUDGE=oracle is unknown"),
    (["EPOCS=3"], "EPOCS is not a config key"),
    (["LR=fast"], "LR=fast is not a number; give e.g. LR=0.0003, or LR=none"),
    (["EPOCHS=many"], "EPOCHS=many is not a number; give e.g. EPOCHS=10."),
    (["SHARE_PARAMS=maybe"], "is not a boolean"),
    (["ENV"], "is not KEY=value"),
    (["ENV_PHYSICS=warp"], "ENV=halfcheetah_2x3: ENV_PHYSICS=warp is unknown; choose one of auto, native"),
    (["ENV=hopper", "ENV_FRAME_SKIP=2"], "ENV=hopper_3x1: ENV_FRAME_SKIP is not one of its options; its options are "
                                         "ENV_AGENT_OBSK, ENV_PHYSICS, ENV_EPISODE_LENGTH."),
    (["ENV=hopper", "ENV_EPISODE_LENGTH=abc"], "ENV=hopper_3x1: ENV_EPISODE_LENGTH=abc must be a whole number >= 1."),
    (["ENV=protoss_5_vs_5", "ENV_PHYSICS=native"], "ENV=protoss_5_vs_5: ENV_PHYSICS is not one of its options"),
    (["ENV=swimmer", "ENV_REWARD=dense"], "ENV_REWARD=dense cannot be set: ALGO=imap trains on the env's sparse"),
    (["ADV_NORM=agents"], "ADV_NORM=agents is unknown"),
    (["PREF_BUFFER=5"], "PREF_BUFFER=5 is smaller than the RM_STEPS*RM_PAIRS=32"),
    (["PREF_GAMMA=0"], "PREF_GAMMA=0.0 must be in (0, 1]"),
])
def test_invalid_values_fail_before_compiling_with_a_sentence(args, phrase):
    with pytest.raises(ConfigError, match=None) as err:
        parse_overrides(args)
    assert phrase in str(err.value)


def test_config_is_frozen():
    cfg = Config(env="toy_continuous")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.lr = 1.0
    assert cfg.replace(lr=1e-3).lr == 1e-3


def test_config_json_names_the_physics_used_and_resume_keeps_it(tmp_path):
    import json

    import envs
    from imap_jax import checkpoint
    cfg = parse_overrides(["ENV=swimmer"])
    env = envs.make(cfg.env, **cfg.env_kwargs)
    record = checkpoint.run_record(cfg, env)
    assert record["env_physics"] == env.physics != "auto"
    (tmp_path / checkpoint.CONFIG_FILE).write_text(json.dumps(record))
    resumed = checkpoint.config_of(tmp_path)
    assert cfg.env_kwargs == {} and resumed.env_kwargs == {"physics": env.physics}
    # an explicit choice is kept as given
    explicit = parse_overrides(["ENV=swimmer", "ENV_PHYSICS=fast"])
    (tmp_path / checkpoint.CONFIG_FILE).write_text(json.dumps(checkpoint.run_record(explicit, env)))
    assert checkpoint.config_of(tmp_path).env_kwargs == {"physics": "fast"}


def test_from_dict_reads_back_to_dict_through_json():
    import json

    cfg = parse_overrides(["ENV=toy_discrete", "ALGO=imap_ga", "LR=1e-3", "MINIBATCH_SIZE=none",
                           "ENV_EPISODE_LENGTH=8", "PREF_GAMMA=1"])
    saved = json.loads(json.dumps(cfg.to_dict()))        # what config.json holds: lists, no tuples
    assert Config.from_dict(saved) == cfg
    assert Config.from_dict({**saved, "env_physics": "native", "batch_size": 1}) == cfg   # ignored
    with pytest.raises(ConfigError, match="LR=-1.0 must be positive"):
        Config.from_dict({**saved, "lr": -1.0})        # validated again


def test_one_key_value_parser_for_every_command():
    from imap_jax.config import key_value, split_keys
    assert key_value(" Lr = 3e-4 ") == ("lr", "3e-4")
    assert key_value("VIDEO=a=b.gif") == ("video", "a=b.gif")
    own, rest = split_keys(["RESUME=runs/x", "LR=1", "resume=runs/y"], ("resume",))
    assert own == {"resume": "runs/y"} and rest == ["LR=1"]
    with pytest.raises(ConfigError, match="is not KEY=value"):
        split_keys(["LR"], ("lr",))


def test_adv_norm_keeps_the_old_boolean_spellings():
    assert parse_overrides(["ADV_NORM=true"]).adv_norm == "joint"      # the behaviour of ADV_NORM=true
    assert parse_overrides(["ADV_NORM=false"]).adv_norm == "none"
    assert Config(adv_norm=True).adv_norm == "joint"                   # old config.json files
    assert parse_overrides(["ADV_NORM=per_agent"]).adv_norm == "per_agent"


LLM_KEYS = ("llm_url", "llm_model", "llm_cache", "llm_concurrency", "llm_timeout_s")


def test_llm_keys_are_saved_in_config_json_and_a_resume_keeps_them(tmp_path, monkeypatch):
    import json

    import envs
    from imap_jax import host
    monkeypatch.setenv("LLM_MODEL", "model-from-env")
    for variable in ("LLM_URL", "LLM_CACHE", "LLM_CONCURRENCY", "LLM_TIMEOUT_S"):
        monkeypatch.delenv(variable, raising=False)
    cfg = parse_overrides(["ENV=terran_5_vs_5", "JUDGE=llm", "LLM_URL=http://10.0.0.7:8000",
                           "LLM_CONCURRENCY=3", f"OUT_DIR={tmp_path}"])
    # a key given wins, else the environment variable, else the judge's default
    assert (cfg.llm_url, cfg.llm_model, cfg.llm_concurrency, cfg.llm_timeout_s) == (
        "http://10.0.0.7:8000", "model-from-env", 3, 30.0)
    assert cfg.llm_cache == str(tmp_path / "llm_judge_cache.jsonl")
    assert parse_overrides(["ENV=terran_5_vs_5", "JUDGE=llm", "LLM_MODEL=given"]).llm_model == "given"
    record = host.run_record(cfg, envs.make(cfg.env, **cfg.env_kwargs))
    assert {k: record[k] for k in LLM_KEYS} == {k: getattr(cfg, k) for k in LLM_KEYS}
    (tmp_path / host.CONFIG_FILE).write_text(json.dumps(record))
    for variable, value in (("LLM_URL", "http://elsewhere:1"), ("LLM_MODEL", "another-model"),
                            ("LLM_CACHE", "/elsewhere.jsonl"), ("LLM_CONCURRENCY", "9"),
                            ("LLM_TIMEOUT_S", "1")):
        monkeypatch.setenv(variable, value)
    resumed = host.config_of(tmp_path)
    assert resumed == cfg and {k: getattr(resumed, k) for k in LLM_KEYS} == {k: getattr(cfg, k) for k in LLM_KEYS}
    # without JUDGE=llm nothing is read from the environment
    assert all(getattr(parse_overrides(["ENV=terran_5_vs_5"]), k) is None for k in LLM_KEYS)


@pytest.mark.parametrize("args, phrase", [
    (["LLM_URL=localhost:8000"], "LLM_URL=localhost:8000 must start with http:// or https://"),
    (["JUDGE=llm", "LLM_CONCURRENCY=0"], "LLM_CONCURRENCY=0 must be at least 1"),
    (["LLM_TIMEOUT_S=0"], "LLM_TIMEOUT_S=0.0 must be positive"),
])
def test_invalid_llm_keys_fail_before_compiling(args, phrase):
    with pytest.raises(ConfigError) as err:
        parse_overrides(["ENV=terran_5_vs_5"] + args)
    assert phrase in str(err.value)


def test_an_invalid_llm_environment_variable_names_itself(monkeypatch):
    monkeypatch.setenv("LLM_CONCURRENCY", "many")
    with pytest.raises(ConfigError, match="the environment variable LLM_CONCURRENCY=many is not a number"):
        parse_overrides(["ENV=terran_5_vs_5", "JUDGE=llm"])
    assert parse_overrides(["ENV=terran_5_vs_5", "JUDGE=llm", "LLM_CONCURRENCY=2"]).llm_concurrency == 2


def test_the_cli_parses_the_config_once(monkeypatch, capsys):
    from imap_jax import cli, config, host
    calls, runs = [], []

    def counting(args, base=None):
        calls.append(list(args))
        return config.parse_overrides(args, base)

    monkeypatch.setattr(cli, "parse_overrides", counting)
    monkeypatch.setattr(host, "run", lambda cfg, run_dir, resume: runs.append(cfg) or {"iterations": 0})
    assert cli.main(["train", "ENV=toy_discrete", "LR=1e-3"]) == 0
    assert len(calls) == 1 and runs[0].lr == 1e-3
    assert cli.main(["train", "LR=abc"]) == 2 and len(runs) == 1
    assert "config error: LR=abc is not a number" in capsys.readouterr().err


# -- sections: each stage's keys beside its code (issue 29, item 2) ------------------------------

def test_every_key_is_in_one_section_or_the_runs_own():
    """Config = the sections' fields (inherited) + the run's own; no key in two places (dataclass
    inheritance would silently merge a repeated name)."""
    from imap_jax.config import SECTIONS

    owner = {}
    for section in SECTIONS:
        for f in dataclasses.fields(section):
            assert f.name not in owner, f"{f.name} is in {owner.get(f.name)} and {section.__name__}"
            owner[f.name] = section.__name__
    own = set(Config.__dataclass_fields__) - set(owner)
    assert own >= {"env", "algo", "num_envs", "rollout_len", "gamma", "share_params", "out_dir"}
    assert not own & {"lr", "hidden", "rm_lr", "rm_steps", "ties", "llm_url"}
    assert set(vars(Config)["__annotations__"]) == own   # the run's own are declared in Config itself


def test_a_section_holds_its_keys_alone_and_checks_them():
    from imap_jax.networks import NetworkSettings
    from imap_jax.ppo import PPOSettings
    from imap_jax.preferences import PreferenceSettings

    cfg = parse_overrides(["ENV=protoss_5_vs_5", "LR=1e-3", "RM_TAU=0.5", "TIES=half"])
    ppo_settings = PPOSettings.of(cfg)
    assert type(ppo_settings) is PPOSettings and (ppo_settings.lr, ppo_settings.minibatch_size) == (1e-3, 256)
    assert not hasattr(ppo_settings, "rm_tau") and not hasattr(ppo_settings, "num_envs")
    assert NetworkSettings.of(cfg).hidden == 128   # the family default, filled by the Config
    ppo_settings.check()
    with pytest.raises(ConfigError, match="CLIP_EPS=-1 must be positive"):
        dataclasses.replace(ppo_settings, clip_eps=-1).check()
    with pytest.raises(ConfigError, match="PREF_LABELS=40 must be between 0"):
        dataclasses.replace(PreferenceSettings.of(cfg), pref_labels=40).check()


def test_the_trainer_hands_each_stage_its_section():
    from imap_jax.networks import NetworkSettings  # noqa: F401
    from imap_jax.ppo import PPOSettings
    from imap_jax.reward_model import RewardModelSettings
    from imap_jax.train import Trainer

    cfg = parse_overrides(["ENV=toy_continuous", "ALGO=online_ipl", "AWBC_BETA=0.3", "PREF_GAMMA=1",
                           "GAMMA=0.9", "RM_TAU=0.5"])
    trainer = Trainer(cfg)
    assert type(trainer.ppo_settings) is PPOSettings and trainer.ppo_settings.awbc_beta == 0.3
    source = trainer.source
    assert (source.gamma, source.pref_gamma, source.tau) == (0.9, 1.0, 0.5)
    assert RewardModelSettings.of(cfg).pref_gamma == 1.0
