"""Take π_U's implied preference (eq. 15's logit) apart on a finished run's labelled pairs.

For the training pairs and the held-out pairs (``Trainer.ingest_labels``' split) of each run folder,
the share of strict labels whose side each part of the logit picks:

- ``alpha``: α Σ Δlog π_U (what π_U itself prefers, as ``Trainer.held_out_accuracy`` reports);
- ``alpha_vs_ref``: α Σ (Δlog π_U − Δlog π_ref), the part DPO fits (the reference is the behaviour
  log-probability stored with each subgoal);
- ``lam``: the signed λ Σ ΔV_L^k part (−λ for dipper-feasible);
- ``both``: alpha + lam.

High ``alpha_vs_ref`` on training pairs with ``alpha`` near 0.5 on held-out ones is over-fitting.

    python benchmarks/implied_split.py benchmarks/results/e2/maze__dipper_pairing_branch__0 ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from db import Store
from trainer.config import TrainConfig
from trainer.train import CHECKPOINT, PreferenceDataset, Trainer, load_checkpoint


def split(trainer: Trainer, data: PreferenceDataset) -> dict[str, float]:
    preference = np.asarray(data.preference)
    strict = np.flatnonzero(preference != 0.5)
    if len(strict) == 0:
        return {"pairs": 0}
    with torch.no_grad():
        f = trainer.dpo_forward(data.batch(strict))
        alpha = (trainer.config.alpha * (f["logp"][:, 0] - f["logp"][:, 1])).sum(1).numpy()
        lam = (trainer.signed_lam() * (f["values"][:, 0] - f["values"][:, 1])).sum(1).numpy()
        reference = f["reference"]
        ratio = alpha if reference is None else alpha - (trainer.config.alpha * (reference[:, 0] - reference[:, 1])).sum(1).numpy()
    left = preference[strict] > 0.5
    agree = lambda z: float(np.mean((z > 0) == left))  # noqa: E731
    return {"pairs": int(len(strict)), "alpha": agree(alpha), "alpha_vs_ref": agree(ratio), "lam": agree(lam),
            "both": agree(alpha + lam), "mean_abs_alpha": float(np.abs(alpha).mean()),
            "mean_abs_lam": float(np.abs(lam).mean())}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for folder in args.run_dirs:
        state = load_checkpoint(folder / CHECKPOINT)
        config = TrainConfig.from_dict(state["config"])
        config.run_dir = str(folder)
        trainer = Trainer(config, Store.for_run(folder))
        trainer.load_state_dict(state)
        trainer.preferences, trainer.held_out, trainer.last_label_id = PreferenceDataset(), PreferenceDataset(), 0
        trainer.ingest_labels()  # every stored label, split as the run split them
        for name, data in (("train", trainer.preferences), ("held_out", trainer.held_out)):
            print(json.dumps({"run": folder.name, "pairs_of": name, **split(trainer, data)}))
        trainer.store.close()


if __name__ == "__main__":
    main()
