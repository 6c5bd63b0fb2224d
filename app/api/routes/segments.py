"""GET /api/segments/{segment_id}: what a segment holds, for the page that shows it."""

from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Path, status

from app.api.deps import StoreDep
from app.api.schemas import MAX_ID, ErrorOut, SegmentOut

router = APIRouter(prefix="/api/segments", tags=["segments"])


def finite_list(array: np.ndarray) -> list:
    """``array`` as nested lists of floats, with None where a value is NaN or infinite (JSON has neither)."""
    values = np.asarray(array, dtype=np.float64)
    return np.where(np.isfinite(values), values, None).tolist()


@router.get(
    "/{segment_id}",
    summary="One segment's goals, subgoals and progress",
    responses={status.HTTP_404_NOT_FOUND: {"model": ErrorOut, "description": "no such segment"}},
)
def get_segment(
    segment_id: Annotated[int, Path(ge=1, le=MAX_ID, description="a segment_id from GET /api/pairs/next")],
    store: StoreDep,
) -> SegmentOut:
    """The desired goal, the subgoal of each higher-level step, the achieved goal along each step
    (start, end and every low-level instant), the teacher's per-step progress and its sum."""
    segment = store.segment(segment_id)
    if segment is None:
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            f"segment {segment_id} does not exist; use a segment_id from GET /api/pairs/next",
        )
    task_return = segment.task_return
    return SegmentOut(
        segment_id=segment_id,
        env=segment.env,
        episode=segment.episode,
        start_step=segment.start_step,
        num_steps=segment.num_steps,
        desired_goal=finite_list(segment.desired_goal),
        subgoals=finite_list(segment.subgoals),
        achieved_start=finite_list(segment.achieved[:, 0]),
        achieved_end=finite_list(segment.achieved[:, -1]),
        achieved=finite_list(segment.achieved),
        step_rewards=finite_list(segment.step_rewards),
        task_return=task_return if np.isfinite(task_return) else None,
    )
