"""Hand-made combat episode features for the LLM judge tests (the layout of
`envs.combat.features` for a 2 vs 2 battle)."""
import numpy as np


def episode(ally_health, enemy_health, steps):
    """`[F]` features of a 2 vs 2 battle: health fractions per unit, deaths, length, lost, won."""
    ally_health, enemy_health = np.asarray(ally_health), np.asarray(enemy_health)
    return np.concatenate([
        (0, 1), ally_health, (0, 0), (0, 1), enemy_health, (0, 0),
        [(ally_health == 0).sum(), (enemy_health == 0).sum(), steps,
         float((ally_health == 0).all() and not (enemy_health == 0).all()),
         float((enemy_health == 0).all())]]).astype(np.float32)
