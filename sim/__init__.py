"""Simulators and their tasks, with no bus: importing ``sim`` registers the Gymnasium envs.

>>> import gymnasium, sim
>>> env = gymnasium.make("skybridge/C172-v0", task="hold")
"""

import gymnasium

C172_ENV_ID = "skybridge/C172-v0"

if C172_ENV_ID not in gymnasium.registry:
    # No max_episode_steps: the task owns its time limit and reports it as truncation.
    gymnasium.register(id=C172_ENV_ID, entry_point="sim.c172:C172Env")
