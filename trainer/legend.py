"""The markers drawn in the clips, and their colours: the one place both the renderer and the page read.

The clip renderer draws each marker with ``rgba`` (MuJoCo's 0-to-1 floats); ``GET /api/legend``
serves the same colours as CSS for the labelling page's legend, so the two can never disagree.
The goal marker is the maze's ``target0`` site (``rgba="1 0 0 1"`` in ``trainer/envs/maze.py``).

This module imports nothing, so the trainer and the clip worker can import it cheaply.
"""

from __future__ import annotations

GOAL_RGBA: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 1.0)
"""The desired goal g*: a red sphere (the maze's ``target0`` site)."""

SUBGOAL_RGBA: tuple[float, float, float, float] = (0.0, 0.8, 1.0, 1.0)
"""The subgoal the higher level proposed for the current step: a cyan sphere."""

# name -> (rgba, what the annotator is told it is)
MARKERS: dict[str, tuple[tuple[float, float, float, float], str]] = {
    "goal": (GOAL_RGBA, "where the gripper should end up"),
    "subgoal": (SUBGOAL_RGBA, "the subgoal the higher level proposed for the current step"),
}


def css_color(rgba: tuple[float, float, float, float]) -> str:
    """``rgba`` (0 to 1) as a CSS colour: ``#rrggbb``, or ``rgba(r, g, b, a)`` when not opaque."""
    red, green, blue, alpha = (min(max(float(c), 0.0), 1.0) for c in rgba)
    channels = [round(c * 255) for c in (red, green, blue)]
    if alpha >= 1.0:
        return "#" + "".join(f"{c:02x}" for c in channels)
    return f"rgba({channels[0]}, {channels[1]}, {channels[2]}, {alpha:g})"


def legend() -> list[dict[str, object]]:
    """The markers as ``GET /api/legend`` serves them: name, description, CSS colour and rgba."""
    return [
        {"name": name, "description": description, "css_color": css_color(rgba), "rgba": list(rgba)}
        for name, (rgba, description) in MARKERS.items()
    ]


__all__ = ["GOAL_RGBA", "MARKERS", "SUBGOAL_RGBA", "css_color", "legend"]
