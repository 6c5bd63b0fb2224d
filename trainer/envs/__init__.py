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
