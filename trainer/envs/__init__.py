"""Environments of the DIPPER tasks, registered with gymnasium on import."""

import gymnasium

MAZE_ENV_ID = "dipper/FourRoomMaze-v0"
"""Gymnasium id of the four-room maze (``trainer.envs.maze.FourRoomMazeEnv``, 225-step episodes)."""

if MAZE_ENV_ID not in gymnasium.registry:  # importing twice (or reloading) must not re-register
    gymnasium.register(
        MAZE_ENV_ID,
        entry_point="trainer.envs.maze:FourRoomMazeEnv",
        max_episode_steps=225,
    )

PUSH_ENV_ID = "dipper/FetchPush-v0"
"""Gymnasium id of ``FetchPush-v4`` with the A.5.2 observation (``trainer.envs.fetch.PushEnv``, 50 steps)."""
PICK_AND_PLACE_ENV_ID = "dipper/FetchPickAndPlace-v0"
"""Gymnasium id of ``FetchPickAndPlace-v4`` with the A.5.2 observation (``trainer.envs.fetch.PickAndPlaceEnv``)."""

for _env_id, _entry_point in ((PUSH_ENV_ID, "trainer.envs.fetch:PushEnv"),
                              (PICK_AND_PLACE_ENV_ID, "trainer.envs.fetch:PickAndPlaceEnv")):
    if _env_id not in gymnasium.registry:
        gymnasium.register(_env_id, entry_point=_entry_point, max_episode_steps=50)

KITCHEN_ENV_ID = "dipper/KitchenMicrowave-v0"
"""Gymnasium id of ``FrankaKitchen-v1``'s microwave task (``trainer.envs.kitchen.KitchenMicrowaveEnv``, 225 steps)."""

if KITCHEN_ENV_ID not in gymnasium.registry:
    gymnasium.register(KITCHEN_ENV_ID, entry_point="trainer.envs.kitchen:KitchenMicrowaveEnv", max_episode_steps=225)
