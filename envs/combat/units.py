"""The unit stat table of the combat grid: written once, here, with its sources.

Sources:
  - StarCraft II: Legacy of the Void unit statistics at "Faster" game speed (the speed SC2 and
    SMAC run at: 22.4 game loops per second), as listed on Liquipedia's unit pages (health,
    shields, armor, damage and bonus, attack cooldown, range, movement speed, unit radius,
    attributes, Medivac heal rate and energy, Baneling burst radius).
  - oxwhirl/smacv2 `smacv2/env/starcraft2/starcraft2.py`: sight ranges (`unit_sight_range`),
    attack ranges (`unit_shoot_range`, with `min_attack_range: 2` from
    `smacv2/examples/configs/sc2_gen_*.yaml`) and maximum shields (`unit_max_shield`).

Simplifications (see docs/combat.md): the Colossus' line attack is modelled as splash in a disc
around its target; no upgrades; no collisions between units.

All times are in game seconds at Faster speed, distances in map units.
"""
from __future__ import annotations

import dataclasses
from typing import Dict

import numpy as np

from envs.combat.features import RACE_UNITS

# SMAC steps SC2 8 game loops per env step (`step_mul: 8`) at 22.4 loops per second.
GAME_LOOPS_PER_STEP = 8
GAME_LOOPS_PER_SECOND = 22.4
STEP_SECONDS = GAME_LOOPS_PER_STEP / GAME_LOOPS_PER_SECOND

MAP_SIZE = 32.0                  # SMACv2's 32x32 map
MIN_ATTACK_RANGE = 2.0           # SMACv2 `min_attack_range`: melee units may be ordered from 2
# Protoss shields: 2 per Normal-speed second = 2.8 per Faster second, after 10 Normal seconds
# (= 7.14 Faster seconds) without damage (Liquipedia "Shields"; SC2 game speed Faster = 1.4x).
SHIELD_REGEN_PER_SECOND = 2.8
SHIELD_REGEN_DELAY = 10.0 / 1.4
SHIELD_ARMOR = 0.0               # shields have their own armor (0 without upgrades)
MIN_DAMAGE = 0.5                 # SC2: armor never reduces a hit below 0.5
MEDIVAC_HP_PER_ENERGY = 3.0      # Heal costs 1 energy per 3 health restored
MEDIVAC_START_ENERGY = 50.0
MEDIVAC_MAX_ENERGY = 200.0
MEDIVAC_ENERGY_PER_SECOND = 0.7875
MEDIVAC_HEAL_MIN_ENERGY = 5.0    # Heal needs 5 energy to start


@dataclasses.dataclass(frozen=True)
class UnitStats:
    """One unit type. Damage is per hit; `hits` hits per attack; bonus applies vs `bonus_vs`."""

    health: float
    shield: float
    armor: float
    damage: float
    hits: int
    bonus: float
    bonus_vs: str          # "light", "armored" or ""
    cooldown: float        # seconds between attacks
    attack_range: float    # edge to edge, as SC2 measures it
    sight_range: float
    speed: float           # map units per second
    radius: float
    light: bool
    armored: bool
    biological: bool
    splash_radius: float = 0.0     # > 0: area damage around the target (or the unit itself)
    splash_on_self: bool = False   # Baneling: explodes where it stands and dies
    heal_rate: float = 0.0         # > 0: heals a friendly biological unit instead of attacking
    air: bool = False              # Medivac: only anti-air weapons hit it
    hits_air: bool = True          # False for ground-only weapons (melee, Punisher Grenades)


UNITS: Dict[str, UnitStats] = {
    # Protoss
    "stalker": UnitStats(80, 80, 1, 13, 1, 5, "armored", 1.34, 6, 10, 4.13, 0.625,
                         light=False, armored=True, biological=False),
    "zealot": UnitStats(100, 50, 1, 8, 2, 0, "", 0.86, 0.1, 9, 3.15, 0.5,
                        light=True, armored=False, biological=True, hits_air=False),
    "colossus": UnitStats(200, 150, 1, 10, 2, 5, "light", 1.07, 7, 10, 3.15, 1.0,
                          light=False, armored=True, biological=False, splash_radius=1.0,
                          hits_air=False),
    # Terran
    "marine": UnitStats(45, 0, 0, 6, 1, 0, "", 0.61, 5, 9, 3.15, 0.375,
                        light=True, armored=False, biological=True),
    "marauder": UnitStats(125, 0, 1, 10, 1, 10, "armored", 1.07, 6, 10, 3.15, 0.5625,
                          light=False, armored=True, biological=True, hits_air=False),
    "medivac": UnitStats(150, 0, 1, 0, 0, 0, "", 1.0, 4, 11, 3.5, 0.75,
                         light=False, armored=True, biological=False, heal_rate=12.6, air=True),
    # Zerg
    "zergling": UnitStats(35, 0, 0, 5, 1, 0, "", 0.497, 0.1, 8, 4.13, 0.375,
                          light=True, armored=False, biological=True, hits_air=False),
    "hydralisk": UnitStats(90, 0, 0, 12, 1, 0, "", 0.59, 5, 9, 3.15, 0.625,
                           light=True, armored=False, biological=True),
    "baneling": UnitStats(30, 0, 0, 16, 1, 19, "light", 1.0, 0.25, 8, 3.5, 0.375,
                          light=False, armored=False, biological=True,
                          splash_radius=2.2, splash_on_self=True, hits_air=False),
}

# SMACv2 `sc2_gen_{race}.yaml` `team_gen.weights`, in RACE_UNITS order.
RACE_WEIGHTS: Dict[str, tuple] = {
    "protoss": (0.45, 0.45, 0.1),
    "terran": (0.45, 0.45, 0.1),
    "zerg": (0.45, 0.45, 0.1),
}
# SMACv2 `team_gen.exception_unit_types`: a team (or the group of extra enemies) is redrawn
# while every member is one of these.
RACE_EXCEPTIONS: Dict[str, tuple] = {
    "protoss": (),
    "terran": ("medivac",),
    "zerg": ("baneling",),
}


@dataclasses.dataclass(frozen=True)
class RaceTable:
    """Per-type stats of one race as arrays indexed by the type index (`[T]`, T = 3).

    `hit[a, b]` is the damage of one hit of type a against type b with its bonus, before armor
    or shields (`[T, T]`); `hits[a]` the hits per attack; `damage[a, b]` one attack's damage
    against hull (all hits, armor applied: the stat table's "damage vs"); `can_hit[a, b]` whether
    a's weapon reaches b (ground-only weapons do not reach air units); `shoot_range` is SMACv2's
    centre-to-centre range for the attack mask.
    """

    names: tuple
    weights: np.ndarray
    exception: np.ndarray
    max_health: np.ndarray
    max_shield: np.ndarray
    cooldown: np.ndarray
    attack_range: np.ndarray
    shoot_range: np.ndarray
    sight_range: np.ndarray
    speed: np.ndarray
    radius: np.ndarray
    splash_radius: np.ndarray
    splash_on_self: np.ndarray
    heal_rate: np.ndarray
    is_healer: np.ndarray
    healable: np.ndarray
    armor: np.ndarray
    hit: np.ndarray
    hits: np.ndarray
    damage: np.ndarray
    can_hit: np.ndarray
    has_shields: bool


def raw_hit(attacker: UnitStats, target: UnitStats) -> float:
    """Damage of one hit of `attacker` on `target`, bonus included, before armor or shields."""
    if attacker.heal_rate > 0 or (target.air and not attacker.hits_air):
        return 0.0
    bonus = {"light": target.light, "armored": target.armored, "": False}[attacker.bonus_vs]
    return attacker.damage + (attacker.bonus if bonus else 0.0)


def hit_damage(attacker: UnitStats, target: UnitStats) -> float:
    """Damage of one attack (all its hits) of `attacker` on `target`'s hull (no shields)."""
    raw = raw_hit(attacker, target)
    if raw == 0.0:
        return 0.0
    return attacker.hits * max(raw - target.armor, MIN_DAMAGE)


def race_table(race: str) -> RaceTable:
    """The stat arrays of `race` ('protoss', 'terran' or 'zerg')."""
    names = RACE_UNITS[race]
    stats = [UNITS[n] for n in names]

    def col(field, dtype=np.float32):
        return np.array([getattr(s, field) for s in stats], dtype=dtype)

    is_healer = col("heal_rate") > 0
    return RaceTable(
        names=names,
        weights=np.array(RACE_WEIGHTS[race], dtype=np.float32),
        exception=np.array([n in RACE_EXCEPTIONS[race] for n in names]),
        max_health=col("health"),
        max_shield=col("shield"),
        cooldown=col("cooldown"),
        attack_range=col("attack_range"),
        shoot_range=np.maximum(col("attack_range"), MIN_ATTACK_RANGE),
        sight_range=col("sight_range"),
        speed=col("speed"),
        radius=col("radius"),
        splash_radius=col("splash_radius"),
        splash_on_self=col("splash_on_self", bool),
        heal_rate=col("heal_rate"),
        is_healer=is_healer,
        healable=col("biological", bool) & ~is_healer,
        armor=col("armor"),
        hit=np.array([[raw_hit(a, b) for b in stats] for a in stats], dtype=np.float32),
        hits=col("hits", np.int32),
        damage=np.array([[hit_damage(a, b) for b in stats] for a in stats], dtype=np.float32),
        can_hit=np.array([[a.heal_rate == 0 and (a.hits_air or not b.air) for b in stats]
                          for a in stats]),
        has_shields=bool(col("shield").max() > 0),
    )
