"""The 3-D research view (viser): the MuJoCo scene, live rollouts from the trainer, pairs in 3-D.

``rollouts`` is all the trainer's process imports (no viser, no mjviser); ``ResearchView`` lives in
``app.viewer.view`` and runs in the ``dipper serve`` process.
"""

from app.viewer.rollouts import LiveRollout, RolloutPublisher

__all__ = ["LiveRollout", "RolloutPublisher"]
