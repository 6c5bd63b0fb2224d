"""Take π_U's implied preference (eq. 15's logit) apart on a finished run's labelled pairs.

For the training pairs and the held-out pairs (``Trainer.ingest_labels``' split) of each run folder,
the share of strict labels whose side each part of the logit picks:

- ``alpha``: α Σ Δlog π_U (what π_U itself prefers; metrics.csv's ``held_out_accuracy_policy``);
- ``alpha_vs_ref``: α Σ (Δlog π_U − Δlog π_ref), the part DPO fits (the reference is the behaviour
  log-probability stored with each subgoal);
- ``lam``: the signed λ Σ ΔV_L^k part (−λ for dipper-feasible);
- ``both``: alpha + lam (``held_out_accuracy``).

These are ``Trainer.implied_agreement``'s figures. High ``alpha_vs_ref`` on training pairs
(metrics.csv's ``train_accuracy_fitted``) with ``alpha`` near 0.5 on held-out ones is over-fitting.

    python benchmarks/implied_split.py benchmarks/results/e2/maze__dipper_pairing_branch__0 ...
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from trainer.train import PreferenceDataset, Trainer, load_run


def split(trainer: Trainer, data: PreferenceDataset) -> dict[str, float]:
    agreement = trainer.implied_agreement(data)  # the same figures metrics.csv logs as the run goes
    strict = int(np.sum(np.asarray(data.preference) != 0.5))
    return {"pairs": strict, "alpha": agreement["policy"], "alpha_vs_ref": agreement["fitted"],
            "lam": agreement["value"], "both": agreement["both"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dirs", nargs="+", type=Path)
    args = parser.parse_args()
    torch.set_num_threads(1)
    for folder in args.run_dirs:
        trainer = load_run(folder)
        trainer.preferences, trainer.held_out, trainer.last_label_id = PreferenceDataset(), PreferenceDataset(), 0
        trainer.ingest_labels()  # every stored label, split as the run split them
        for name, data in (("train", trainer.preferences), ("held_out", trainer.held_out)):
            print(json.dumps({"run": folder.name, "pairs_of": name, **split(trainer, data)}))
        trainer.store.close()


if __name__ == "__main__":
    main()
