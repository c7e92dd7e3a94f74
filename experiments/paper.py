"""The paper's reported numbers (mean, std over 5 seeds, 10M steps), for side-by-side tables.

MaMuJoCo: total episode reward (Table "Performance on MAMuJoCo tasks" and the IMAP-GA/LA
ablation); combat (SMACv2 in the paper): win rate in %. Keys are this project's task names and
experiment labels (`experiments/run.py`); the paper's "-v2" MuJoCo tasks are matched to the
`*_2x3`/`*_3x1`/`*_2x1` splits this project uses.
"""
from __future__ import annotations

from typing import Dict, Tuple

Score = Tuple[float, float]

MAMUJOCO: Dict[str, Dict[str, Score]] = {
    "sparse_mappo": {"hopper_3x1": (188.6, 18.3), "reacher_2x1": (-488.9, 76.1),
                     "halfcheetah_2x3": (1824.3, 181.5), "swimmer_2x1": (16.3, 2.1)},
    "online_ipl": {"hopper_3x1": (243.5, 9.7), "reacher_2x1": (-359.2, 17.3),
                   "halfcheetah_2x3": (1777.6, 341.4), "swimmer_2x1": (23.1, 0.8)},
    "sl_mappo": {"hopper_3x1": (296.5, 19.1), "reacher_2x1": (-358.2, 15.5),
                 "halfcheetah_2x3": (2479.4, 337.5), "swimmer_2x1": (29.8, 1.2)},
    "imap": {"hopper_3x1": (361.22, 16.19), "reacher_2x1": (-182.10, 13.25),
             "halfcheetah_2x3": (3853.58, 359.02), "swimmer_2x1": (33.98, 1.04)},
    "imap_ga": {"hopper_3x1": (296.48, 27.55), "reacher_2x1": (-316.83, 67.58),
                "halfcheetah_2x3": (3328.71, 285.84), "swimmer_2x1": (31.89, 1.18)},
}

_SCENARIOS = tuple(f"{race}_{size}" for race in ("protoss", "terran", "zerg")
                   for size in ("5_vs_5", "10_vs_10", "10_vs_11"))


def _row(*pairs: float) -> Dict[str, Score]:
    return {name: (pairs[2 * i], pairs[2 * i + 1]) for i, name in enumerate(_SCENARIOS)}


COMBAT: Dict[str, Dict[str, Score]] = {
    "sparse_mappo": _row(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 31.96, 3.26, 23.12, 4.24, 0.0, 0.0,
                         18.45, 3.99, 10.40, 2.54, 4.63, 1.63),
    "online_ipl": _row(15.03, 3.80, 9.35, 2.50, 7.54, 2.33, 32.47, 4.42, 23.40, 2.66, 10.65, 1.78,
                       28.23, 3.46, 14.40, 2.26, 4.78, 1.91),
    "sl_mappo": _row(26.97, 6.00, 21.38, 3.58, 15.67, 3.48, 38.11, 5.57, 28.22, 4.16, 14.72, 2.45,
                     25.80, 3.74, 20.98, 1.37, 8.73, 2.72),
    "imap": _row(44.00, 3.16, 33.64, 2.78, 23.08, 3.99, 46.84, 2.93, 38.18, 2.82, 19.71, 2.08,
                 42.14, 3.44, 27.78, 3.65, 17.24, 1.77),
    "imap_llm": _row(48.34, 2.76, 37.76, 2.30, 25.24, 4.69, 55.53, 3.11, 38.12, 3.06, 26.30, 4.59,
                     43.82, 5.12, 29.75, 2.75, 18.39, 2.22),
    "imap_ga": _row(43.52, 2.21, 31.71, 2.19, 22.01, 3.75, 45.26, 2.15, 36.23, 3.26, 17.46, 4.25,
                    38.48, 5.48, 26.15, 1.51, 14.42, 2.80),
}
# the judge comparison: IMAP-Rule and IMAP-LLM are the paper's; the features judge is ours.
COMBAT["imap_rule"] = COMBAT["imap"]


def paper_score(env: str, label: str):
    """`(mean, std)` the paper reports for this task and experiment label, or None."""
    for table in (MAMUJOCO, COMBAT):
        if label in table and env in table[label]:
            return table[label][env]
    return None
