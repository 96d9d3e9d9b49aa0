"""Simulators and their tasks, with no bus: importing ``sim`` registers the Gymnasium envs.

>>> import gymnasium, sim
>>> env = gymnasium.make("skybridge/C172-v0", task="hold")
>>> drones = gymnasium.make_vec("skybridge/Drone-v0", num_envs=1024)  # the numpy batch
"""

import gymnasium

C172_ENV_ID = "skybridge/C172-v0"
DRONE_ENV_ID = "skybridge/Drone-v0"

if C172_ENV_ID not in gymnasium.registry:
    # No max_episode_steps: the task owns its time limit and reports it as truncation.
    gymnasium.register(id=C172_ENV_ID, entry_point="sim.c172:C172Env")

if DRONE_ENV_ID not in gymnasium.registry:
    # The env owns its time limit (max_steps) and reports it as truncation, as the C172 does.
    gymnasium.register(
        id=DRONE_ENV_ID,
        entry_point="sim.drone:DroneEnv",
        vector_entry_point="sim.drone:DroneVectorEnv",
    )
