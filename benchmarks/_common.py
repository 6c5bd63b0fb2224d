"""What every benchmark script shares (they run as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np


def write_csv(path: Path, rows: list[dict]) -> None:
    """Write ``rows`` to ``path``, making its folder; a column some rows lack (cells merged from records
    written before it) is left empty in theirs."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(dict.fromkeys(key for row in rows for key in row)))
        writer.writeheader()
        writer.writerows(rows)
    print(f"wrote {path}")


def near_cell(env, rng: np.random.Generator, achieved: np.ndarray, reach: int) -> np.ndarray | None:
    """Maze: the centre of a free cell drawn uniformly among those 1 to ``reach`` maze steps (BFS)
    from the cell of ``achieved``, at its height (None when there is none)."""
    from trainer.envs.maze import bfs_steps

    unwrapped = env.unwrapped
    steps = bfs_steps(unwrapped.maze, tuple(int(v) for v in unwrapped.point_cell(achieved)))
    cells = np.argwhere((steps >= 1) & (steps <= reach))
    if len(cells) == 0:
        return None
    return np.array([*unwrapped.cell_center(cells[rng.integers(len(cells))]), achieved[2]], np.float32)
