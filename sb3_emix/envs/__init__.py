"""Tasks: PettingZoo ParallelEnv adapters (matrix games, Level-Based Foraging, RWARE, mpe2 by task
name) and JaxMARL's SMAX as a batched team VecEnv.

lbforaging and rware are optional (``pip install -e ".[envs]"`` from a clone of the repository),
jaxmarl too (``pip install -e ".[smax]"``); they are imported only when an env is built.
"""

from sb3_emix.envs.lbf import LBFParallelEnv
from sb3_emix.envs.matrix_games import MatrixGameEnv, climbing_game, penalty_game
from sb3_emix.envs.mpe import mpe2_env, mpe2_module, mpe2_module_name, simple_speaker_listener, simple_spread
from sb3_emix.envs.rware import RwareParallelEnv
from sb3_emix.envs.smax import SMAXVecEnv, smax, smax_maps

__all__ = [
    "LBFParallelEnv",
    "MatrixGameEnv",
    "RwareParallelEnv",
    "SMAXVecEnv",
    "climbing_game",
    "mpe2_env",
    "mpe2_module",
    "mpe2_module_name",
    "penalty_game",
    "simple_speaker_listener",
    "simple_spread",
    "smax",
    "smax_maps",
]
