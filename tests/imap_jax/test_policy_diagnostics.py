"""The action diagnostics of the training metrics (`Trainer._policy_metrics`): what fraction of
the sampled and of the deterministic actions the env clips to its control range. Run eagerly on
hand-made rollouts of halfcheetah_2x3 (2 agents x 3 actions, control range [-1, 1])."""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np

from imap_jax.config import parse_overrides
from imap_jax.train import Trainer


def test_action_saturation_counts_entries_outside_the_control_range():
    trainer = Trainer(parse_overrides(["ENV=halfcheetah_2x3", "ALGO=sparse_mappo", "HIDDEN=8",
                                       "NUM_ENVS=2", "ROLLOUT_LEN=4", "MINIBATCH_SIZE=8"]))
    env = trainer.env
    np.testing.assert_array_equal(env.action_low, -np.ones((2, 3)))
    np.testing.assert_array_equal(env.action_high, np.ones((2, 3)))
    params = trainer.policy.init(jax.random.PRNGKey(0))
    obs = jnp.zeros((4, 2, env.num_agents, env.obs_size))            # [T, E, N, O]
    action = jnp.zeros((4, 2, 2, 3)).at[:, :, 0, :].set(1.5)         # agent 0 beyond +1, agent 1 at 0
    action = action.at[0, 0, 1, 0].set(-1.01)                        # one entry of agent 1 below -1
    m = jax.device_get(trainer._policy_metrics(params, SimpleNamespace(obs=obs, action=action)))
    np.testing.assert_allclose(m["policy/action_sat"], (24 + 1) / 48, rtol=1e-6)
    np.testing.assert_allclose(m["policy/action_abs"], (24 * 1.5 + 1.01) / 48, rtol=1e-6)
    # the initial policy's mean is near 0 (nothing saturated) and its std exp(LOG_STD_INIT)
    assert m["policy/mean_sat"] == 0.0
    np.testing.assert_allclose(m["policy/std"], np.exp(trainer.config.log_std_init), rtol=1e-5)
    # a mean pushed beyond the range (the output bias) counts as saturated in every entry
    pushed = jax.tree_util.tree_map_with_path(
        lambda path, x: x + 5.0 if "bias" in str(path[-1]) and x.shape[-1] == 3 else x, params)
    m = jax.device_get(trainer._policy_metrics(pushed, SimpleNamespace(obs=obs, action=action)))
    assert m["policy/mean_sat"] == 1.0
