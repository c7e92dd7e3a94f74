"""The combat grid as an `envs.core` environment: observations, masks, rewards, features.

Agents are the n allies (stacked agent axis); the m enemies are driven by `enemy_ai`. One env
step is 8 game loops (`units.STEP_SECONDS`). Everything below is array code over units.

Observation of agent i (SMACv2 layout, zeros except the agent id when i is dead), with
S = 2 (health, shield) for protoss and S = 1 (health) otherwise, T = 3 unit types:
    move      [4]                 available move N, S, E, W
    enemies   [m, 4 + S + T]      attackable, dist, rel x, rel y (/ sight range), health
                                  fraction, shield fraction, type one-hot; zeros when the
                                  enemy is dead or beyond sight range
    allies    [n - 1, 4 + S + T]  visible, dist, rel x, rel y, health, shield, type one-hot
    own       [S + 2 + T]         health, shield, x / 32, y / 32 (`obs_own_pos`), type one-hot
    agent id  [n]                 one-hot
Global state (SMAC `get_state`, `state_last_action=True`):
    allies    [n, 3 + S + T]      health, cooldown or energy fraction, x, y (relative to the
                                  map centre, / 32), (shield), type one-hot; zeros when dead
    enemies   [m, 2 + S + T]      health, x, y, (shield), type one-hot
    actions   [n, num_actions]    the allies' last actions, one-hot
Episode end (SMACv2's `update_units`): `terminated` when one side has no fighting unit left (a
side reduced to Medivacs counts as beaten); `truncated` at `episode_length` steps (200, SMACv2's
`10gen_*` maps) otherwise. A win means every enemy fighter died while an ally fighter lives; a
loss, the reverse; when both sides' fighters die in the same step it is a draw for protoss and
zerg and a loss for terran (SMACv2 checks "only Medivacs left" on the allies first).
Sparse reward: +1 won, -1 lost, 0 for a draw, `timeout_reward` (0 as in SMACv2, or -1) at a
time-out, 0 on every other step.
"""
from __future__ import annotations

from typing import Dict, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs.combat import engine as E
from envs.combat import features as F
from envs.combat import scenarios
from envs.combat import units as U
from envs.combat.enemy_ai import ai_actions
from envs.core import EnvState, agent_ids, select_tree, update_episode_metrics

EPISODE_LENGTH = 200       # SMACv2 `10gen_*` maps (5v5, 10v10, 10v11)
TIMEOUT_REWARD = 0.0       # SMACv2: a time-out has no outcome
REWARDS = ("sparse", "dense")
# SMAC's dense reward (`reward_battle`, `reward_only_positive=True`, `reward_scale=True`).
REWARD_DEATH_VALUE = 10.0
REWARD_WIN = 200.0
REWARD_SCALE_RATE = 20.0
MOVE_PROBE = 1.0          # a move is available if the unit stays on the map after this far
METRIC_NAMES = ("won", "lost", "draw", "ally_health", "enemy_health", "ally_deaths",
                "enemy_deaths")


@struct.dataclass
class Internal:
    """Game state carried between steps.

    Attributes:
      units: `[U]` both sides' units (engine.Units).
      last_actions: `[U]` int32 previous action codes (AI target memory, state features).
      fired: `[U]` bool, attacked or healed in the last step (for rendering).
      target: `[U]` int32 global index of the last step's target, -1 for none.
      steps: `[]` int32 steps taken in this episode.
      key: PRNG key of the engine (order of simultaneous shots), split every step.
    """

    units: E.Units
    last_actions: jax.Array
    fired: jax.Array
    target: jax.Array
    steps: jax.Array
    key: jax.Array


class CombatEnv:
    """SMACv2-style combat on a 32x32 map. See the module docstring for the layouts."""

    discrete = True
    action_size = 1

    def __init__(self, name: str, reward: str = "sparse", episode_length: int = EPISODE_LENGTH,
                 p_reflect: float = scenarios.P_REFLECT, timeout_reward: float = TIMEOUT_REWARD,
                 sequential_shots: bool = False):
        """`sequential_shots`: step with the engine's reference shot resolution (same results,
        slower; `benchmarks/bench_combat.py REF=1` times it)."""
        if not 0.0 <= p_reflect <= 1.0:
            raise ValueError(f"p_reflect must be in [0, 1], got {p_reflect}")
        if reward not in REWARDS:
            raise ValueError(f"reward must be one of {REWARDS}, got {reward!r}")
        if episode_length < 1:
            raise ValueError(f"episode_length must be >= 1, got {episode_length}")
        if not -1.0 <= timeout_reward <= 0.0:
            raise ValueError(f"timeout_reward must be in [-1, 0] (SMACv2: 0), got {timeout_reward}")
        sc = scenarios.scenario(name)
        self.name = name
        self.reward_kind = reward
        self.p_reflect = float(p_reflect)
        self.race = sc.race
        self.num_allies = n = sc.num_allies
        self.num_enemies = m = sc.num_enemies
        self.num_agents = n
        self.episode_length = int(episode_length)
        self.timeout_reward = float(timeout_reward)
        self.sequential_shots = bool(sequential_shots)
        self.table = U.race_table(sc.race)
        self.unit_type_names = F.RACE_UNITS[sc.race]
        self.num_types = len(self.unit_type_names)
        self.num_actions = E.NUM_NON_TARGET + max(n, m)
        self.action_sizes = (self.num_actions,) * n
        s = 2 if self.table.has_shields else 1
        self._health_bits = s
        self.unit_feature_size = 4 + s + self.num_types
        self.own_feature_size = s + 2 + self.num_types
        self.obs_size = (E.NUM_MOVES + m * self.unit_feature_size
                         + (n - 1) * self.unit_feature_size + self.own_feature_size + n)
        self.obs_sizes = (self.obs_size,) * n
        self.state_size = (n * (3 + s + self.num_types) + m * (2 + s + self.num_types)
                           + n * self.num_actions)
        self.num_features = F.num_features(n, m)
        self.feature_names = F.feature_names(n, m)
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)],
                                dtype=np.int32).reshape(n, n - 1)

    # ----------------------------------------------------------------------------- helpers
    def _fractions(self, units: E.Units) -> Tuple[jax.Array, jax.Array]:
        """Health and shield fractions `[U]` (shield 0 for units without shields)."""
        max_h = jnp.asarray(self.table.max_health)[units.utype]
        max_s = jnp.asarray(self.table.max_shield)[units.utype]
        return units.health / max_h, jnp.where(max_s > 0, units.shield / jnp.maximum(max_s, 1.0),
                                               0.0)

    def _unit_block(self, units: E.Units) -> jax.Array:
        """`[U, S + T]` health, (shield), type one-hot of every unit."""
        health, shield = self._fractions(units)
        cols = [health[:, None]] + ([shield[:, None]] if self._health_bits == 2 else [])
        onehot = jax.nn.one_hot(units.utype, self.num_types)
        return jnp.concatenate(cols + [onehot], axis=-1)

    def avail_actions(self, units: E.Units) -> jax.Array:
        """`[n, num_actions]` bool availability for the allies."""
        n, m = self.num_allies, self.num_enemies
        alive = units.health > 0
        t = units.utype[:n]
        pos = units.pos[:n]
        heals = jnp.asarray(self.table.is_healer)[t]
        shoot = jnp.asarray(self.table.shoot_range)[t]
        probe = pos[:, None, :] + jnp.asarray(E.MOVE_DIRECTIONS[E.ACTION_MOVE_FIRST:]) * MOVE_PROBE
        moves = jnp.all((probe >= 0) & (probe <= U.MAP_SIZE), axis=-1)            # [n, 4]
        d_enemy = jnp.linalg.norm(units.pos[n:][None] - pos[:, None], axis=-1)   # [n, m]
        d_ally = jnp.linalg.norm(pos[None] - pos[:, None], axis=-1)              # [n, n]
        reachable = jnp.asarray(self.table.can_hit)[t[:, None], units.utype[n:][None, :]]
        attack = alive[n:][None] & (d_enemy <= shoot[:, None]) & reachable
        healable = jnp.asarray(self.table.healable)[t] & alive[:n]
        heal = healable[None] & ~np.eye(n, dtype=bool) & (d_ally <= shoot[:, None]) & heals[:, None]
        width = self.num_actions - E.NUM_NON_TARGET
        targets = (jnp.pad(attack, ((0, 0), (0, width - m)))
                   | jnp.pad(heal, ((0, 0), (0, width - n))))
        live = jnp.concatenate([jnp.zeros((n, 1), bool), jnp.ones((n, 1), bool), moves, targets],
                               axis=-1)
        dead = jnp.zeros_like(live).at[:, E.ACTION_NOOP].set(True)
        return jnp.where(alive[:n, None], live, dead)

    def observe(self, units: E.Units, avail: jax.Array) -> jax.Array:
        """`[n, obs_size]` observations (layout in the module docstring)."""
        n, m = self.num_allies, self.num_enemies
        alive = units.health > 0
        t = units.utype[:n]
        sight = jnp.asarray(self.table.sight_range)[t][:, None, None]           # [n, 1, 1]
        block = self._unit_block(units)                                          # [U, S+T]
        me = alive[:n]

        def rel(others_pos, others_alive, others_block, first):
            delta = others_pos[None] - units.pos[:n][:, None]                    # [n, k, 2]
            dist = jnp.linalg.norm(delta, axis=-1, keepdims=True)
            seen = (dist < sight) & others_alive[None, :, None] & me[:, None, None]
            feats = jnp.concatenate(
                [first, dist / sight, delta / sight,
                 jnp.broadcast_to(others_block[None], (n,) + others_block.shape)], axis=-1)
            return jnp.where(seen, feats, 0.0)

        heals = jnp.asarray(self.table.is_healer)[t]
        attackable = (avail[:, E.NUM_NON_TARGET:E.NUM_NON_TARGET + m] & ~heals[:, None])
        enemy = rel(units.pos[n:], alive[n:], block[n:],
                       attackable[..., None].astype(jnp.float32))
        ally_all = rel(units.pos[:n], alive[:n], block[:n], jnp.ones((n, n, 1)))
        ally = jnp.take_along_axis(ally_all, jnp.asarray(self._others)[..., None], axis=1)
        own_pos = units.pos[:n] / U.MAP_SIZE
        health_shield = block[:n, :self._health_bits]
        own = jnp.concatenate([health_shield, own_pos, block[:n, self._health_bits:]], axis=-1)
        own = jnp.where(me[:, None], own, 0.0)
        moves = avail[:, E.ACTION_MOVE_FIRST:E.NUM_NON_TARGET].astype(jnp.float32) * me[:, None]
        return jnp.concatenate(
            [moves, enemy.reshape(n, -1), ally.reshape(n, -1), own, agent_ids(n)], axis=-1)

    def global_state(self, internal: Internal) -> jax.Array:
        """`[state_size]` centralised state (layout in the module docstring)."""
        n = self.num_allies
        units = internal.units
        alive = (units.health > 0)[:, None]
        block = self._unit_block(units)
        health, rest = block[:, :1], block[:, 1:]
        xy = (units.pos - U.MAP_SIZE / 2) / U.MAP_SIZE
        heals = jnp.asarray(self.table.is_healer)[units.utype]
        weapon = jnp.where(heals, units.energy / U.MEDIVAC_MAX_ENERGY,
                           units.cooldown / jnp.asarray(self.table.cooldown)[units.utype])
        ally = jnp.concatenate([health[:n], weapon[:n, None], xy[:n], rest[:n]], axis=-1)
        enemy = jnp.concatenate([health[n:], xy[n:], rest[n:]], axis=-1)
        last = jax.nn.one_hot(internal.last_actions[:n], self.num_actions)
        return jnp.concatenate([jnp.where(alive[:n], ally, 0.0).reshape(-1),
                                jnp.where(alive[n:], enemy, 0.0).reshape(-1),
                                last.reshape(-1)])

    def features(self, internal: Internal, won: jax.Array, lost: jax.Array) -> jax.Array:
        """`[num_features]` episode features (`envs.combat.features` layout)."""
        n = self.num_allies
        units = internal.units
        health, shield = self._fractions(units)
        dead = units.health <= 0
        t = units.utype.astype(jnp.float32)
        return F.pack(t[:n], health[:n], shield[:n], t[n:], health[n:], shield[n:],
                      jnp.sum(dead[:n]), jnp.sum(dead[n:]), internal.steps, lost, won)

    def fighters_left(self, units: E.Units) -> Tuple[jax.Array, jax.Array]:
        """(allies, enemies) `[]` bool: the side still has a living non-Medivac unit."""
        n = self.num_allies
        fighting = (units.health > 0) & ~jnp.asarray(self.table.is_healer)[units.utype]
        return jnp.any(fighting[:n]), jnp.any(fighting[n:])

    def outcome(self, units: E.Units) -> Tuple[jax.Array, jax.Array, jax.Array]:
        """(won, lost, terminated), each `[]` bool: fighters (non-Medivacs) left on each side
        decide; both sides wiped out in one step is a draw, except for terran (a loss)."""
        allies_left, enemies_left = self.fighters_left(units)
        wiped_is_loss = self.race == "terran"
        lost = ~allies_left & (enemies_left | wiped_is_loss)
        return allies_left & ~enemies_left, lost, ~(allies_left & enemies_left)

    def _max_reward(self, units: E.Units) -> jax.Array:
        n = self.num_allies
        t = units.utype[n:]
        hp = jnp.asarray(self.table.max_health)[t] + jnp.asarray(self.table.max_shield)[t]
        return self.num_enemies * REWARD_DEATH_VALUE + REWARD_WIN + jnp.sum(hp)

    def dense_reward(self, before: E.Units, after: E.Units, won: jax.Array) -> jax.Array:
        """SMAC's scaled dense reward for one step: damage dealt, kills, win bonus."""
        n = self.num_allies
        was_alive = before.health[n:] > 0
        hp_before = before.health[n:] + before.shield[n:]
        hp_after = after.health[n:] + after.shield[n:]
        delta = jnp.sum(jnp.where(was_alive, hp_before - hp_after, 0.0))
        kills = jnp.sum(was_alive & (after.health[n:] <= 0)) * REWARD_DEATH_VALUE
        raw = jnp.maximum(delta + kills, 0.0) + jnp.where(won, REWARD_WIN, 0.0)
        return raw * REWARD_SCALE_RATE / self._max_reward(before)

    def _metrics(self, units: E.Units, won: jax.Array, lost: jax.Array, terminated: jax.Array
                 ) -> Dict[str, jax.Array]:
        n = self.num_allies
        t = units.utype
        cap = jnp.asarray(self.table.max_health)[t] + jnp.asarray(self.table.max_shield)[t]
        hp = units.health + units.shield
        dead = (units.health <= 0).astype(jnp.float32)
        return {
            "won": won.astype(jnp.float32),
            "lost": lost.astype(jnp.float32),
            "draw": (terminated & ~won & ~lost).astype(jnp.float32),
            "ally_health": jnp.sum(hp[:n]) / jnp.sum(cap[:n]),
            "enemy_health": jnp.sum(hp[n:]) / jnp.sum(cap[n:]),
            "ally_deaths": jnp.sum(dead[:n]),
            "enemy_deaths": jnp.sum(dead[n:]),
        }

    # ----------------------------------------------------------------------------- contract
    def reset(self, key: jax.Array) -> EnvState:
        """First state of an episode drawn from `key`."""
        n, m = self.num_allies, self.num_enemies
        key_start, key_engine, key_next = jax.random.split(key, 3)
        utype, pos = scenarios.sample_start(
            key_start, self.table.weights, self.table.exception, n, m, self.p_reflect)
        units = E.spawn(self.table, pos, utype)
        internal = Internal(units=units, last_actions=jnp.zeros(n + m, jnp.int32),
                            fired=jnp.zeros(n + m, bool), target=jnp.full(n + m, -1, jnp.int32),
                            steps=jnp.zeros((), jnp.int32), key=key_engine)
        avail = self.avail_actions(units)
        obs = self.observe(units, avail)
        gs = self.global_state(internal)
        false = jnp.zeros((), bool)
        metrics = {"episode_return": jnp.zeros(()), "episode_length": jnp.zeros((), jnp.int32)}
        metrics.update(self._metrics(units, false, false, false))
        return EnvState(obs=obs, global_state=gs, reward=jnp.zeros(()), terminated=false,
                        truncated=false, final_obs=obs, final_global_state=gs,
                        avail_actions=avail, features=self.features(internal, false, false),
                        metrics=metrics, internal=internal, key=key_next)

    def enemy_actions(self, internal: Internal) -> jax.Array:
        """`[m]` the built-in AI's actions for the enemies."""
        return ai_actions(self.table, internal.units, internal.last_actions,
                          self.num_allies, self.num_enemies, side=1)

    def heuristic_actions(self, state: EnvState) -> jax.Array:
        """`[n]` the built-in AI's actions for the allies (a scripted baseline policy)."""
        return ai_actions(self.table, state.internal.units, state.internal.last_actions,
                          self.num_allies, self.num_enemies, side=0)

    def advance(self, internal: Internal, actions: jax.Array
                ) -> Tuple[Internal, jax.Array, jax.Array]:
        """One step without auto-reset: (internal after, won `[]`, terminated `[]`)."""
        nxt, won, _, terminated = self._advance(internal, actions)
        return nxt, won, terminated

    def _advance(self, internal: Internal, actions: jax.Array):
        """`advance` with `lost` too: (internal, won, lost, terminated)."""
        alive = internal.units.health[:self.num_allies] > 0
        actions = jnp.where(alive, actions.astype(jnp.int32), E.ACTION_NOOP)
        joint = jnp.concatenate([actions, self.enemy_actions(internal)])
        key_step, key_next = jax.random.split(internal.key)
        units, fired, target = E.step_units(self.table, internal.units, joint,
                                            self.num_allies, self.num_enemies, key_step,
                                            sequential=self.sequential_shots)
        won, lost, terminated = self.outcome(units)
        nxt = Internal(units=units, last_actions=joint, fired=fired, target=target,
                       steps=internal.steps + 1, key=key_next)
        return nxt, won, lost, terminated

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        """Apply the allies' `[n]` actions, the AI's for the enemies; auto-reset when done."""
        key_reset, key_next = jax.random.split(state.key)
        internal, won, lost, terminated = self._advance(state.internal, actions)
        truncated = ~terminated & (internal.steps >= self.episode_length)
        done = terminated | truncated
        dense = self.dense_reward(state.internal.units, internal.units, won)
        outcome = jnp.where(won, 1.0, jnp.where(lost, -1.0, 0.0))
        sparse = jnp.where(terminated, outcome, jnp.where(truncated, self.timeout_reward, 0.0))
        # float32 without a weak type, as reset's: else a carried EnvState recompiles once
        reward = (sparse if self.reward_kind == "sparse" else dense).astype(jnp.float32)

        avail = self.avail_actions(internal.units)
        obs = self.observe(internal.units, avail)
        gs = self.global_state(internal)
        metrics = update_episode_metrics(state, dense, done)
        metrics.update(self._metrics(internal.units, won, lost, terminated))
        reached = EnvState(obs=obs, global_state=gs, reward=reward, terminated=terminated,
                           truncated=truncated, final_obs=obs, final_global_state=gs,
                           avail_actions=avail, features=self.features(internal, won, lost),
                           metrics=metrics, internal=internal, key=key_next)
        fresh = self.reset(key_reset)
        return reached.replace(
            obs=jnp.where(done, fresh.obs, obs),
            global_state=jnp.where(done, fresh.global_state, gs),
            avail_actions=jnp.where(done, fresh.avail_actions, avail),
            internal=select_tree(done, fresh.internal, internal),
        )
