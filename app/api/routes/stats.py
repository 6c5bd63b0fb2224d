"""GET /api/stats: how far labelling and training have come."""

from fastapi import APIRouter

from app.api.deps import NowDep, SettingsDep, StoreDep
from app.api.schemas import StatsOut
from app.quality import krippendorff_alpha
from trainer.status import read_status

router = APIRouter(prefix="/api/stats", tags=["stats"])


@router.get("", summary="Store counts and training figures")
def stats(store: StoreDep, settings: SettingsDep, now: NowDep) -> StatsOut:
    """Counts from the store, and the training figures of the trainer's `run_dir/status.json`
    (zeros until the trainer writes one), and the inter-annotator agreement over the pairs several
    annotators answered."""
    figures = read_status(settings.run_dir)
    several = store.several_answer_labels()
    return StatsOut(
        **store.counts(),
        **store.queue_counts(now),
        env_steps=figures["env_steps"],
        episodes=figures["episodes"],
        sac_updates=figures["sac_updates"],
        dpo_updates=figures["dpo_updates"],
        success_rate=figures["success_rate"],
        status_updated_at=figures["updated_at"],
        label_budget=figures["label_budget"],
        pairs_answered_twice=len({pair for pair, _, _ in several}),
        agreement_alpha=krippendorff_alpha(several),
    )
