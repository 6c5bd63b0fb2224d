"""Each higher-level variant trains through Algorithm 1 on the real maze, with labels from the store."""

import math

import pytest
import torch

from db import Store
from trainer.config import TrainConfig
from trainer.sac import SACConfig
from trainer.train import Trainer


def tiny(algo: str, run_dir) -> TrainConfig:
    return TrainConfig(
        algo=algo, run_dir=str(run_dir), segment_length=5, feedback_every=1, pairs_per_feedback=3,
        lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
        higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1,
    )


@pytest.mark.parametrize("algo", ["dipper", "dipper-reparam", "dipper-no-v"])
def test_dpo_variants_learn_from_stored_labels(algo, tmp_path):
    trainer = Trainer(tiny(algo, tmp_path), Store.for_run(tmp_path))
    before = [p.detach().clone() for p in trainer.policy.parameters()]
    for _ in range(2):
        trainer.train_episode()
    assert trainer.store.counts() == {"segments": 6, "pairs": 6, "labels": 6}
    assert len(trainer.preferences) + sum(l.p_left is None for l in trainer.store.label_records()) == 6
    assert trainer.dpo_updates == 2 * trainer.config.higher_updates
    assert trainer.sac_updates == 2 * trainer.config.n_batches
    assert trainer.lam == (0.0 if algo == "dipper-no-v" else trainer.config.lam)
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.policy.parameters()))
    assert math.isfinite(trainer.last_losses["higher_loss"])


def test_hier_trains_its_higher_level_by_sac(tmp_path):
    trainer = Trainer(tiny("hier", tmp_path), Store.for_run(tmp_path))
    for _ in range(2):
        trainer.train_episode()
    assert len(trainer.higher_buffer) == 2
    assert {"higher_critic_loss", "higher_actor_loss", "lower_critic_loss"} <= set(trainer.last_losses)
    assert trainer.dpo_updates == 0


def test_labels_are_picked_up_mid_episode_and_reported(tmp_path, monkeypatch):
    """A label stored by the web app's process reaches the DPO dataset at the next poll, before the
    episode ends, and status.json says which label the trainer has read (at most every 0.5 s)."""
    import dataclasses

    import trainer.train as train_module
    from trainer.status import read_status

    trainer = Trainer(dataclasses.replace(tiny("dipper", tmp_path), teacher="none"), Store.for_run(tmp_path))
    trainer.status_dir = tmp_path
    trainer.train_episode()  # segments and pairs in the store, no labels (no teacher)
    assert len(trainer.preferences) == 0 and trainer.store.counts()["pairs"] == 3
    web = Store.for_run(tmp_path)  # the web app's own connection
    pair_id = web.next_pair("alice").pair_id
    label_id = web.add_label(pair_id, "alice", "left")
    clock = [1000.0]
    monkeypatch.setattr(train_module.time, "monotonic", lambda: clock[0])
    trainer._polled_at = clock[0] - 0.1  # polled 0.1 s ago: too soon
    trainer.poll_labels()
    assert len(trainer.preferences) == 0
    clock[0] += train_module.LABEL_POLL_SECONDS
    trainer.poll_labels()
    assert len(trainer.preferences) == 1 and trainer.last_label_id == label_id
    assert read_status(tmp_path)["last_label_id"] == label_id
    # and the rollout itself polls: a label given during an episode is read before it ends
    second = web.add_label(web.next_pair("bob").pair_id, "bob", "right")
    clock[0] += train_module.LABEL_POLL_SECONDS
    polled = []
    monkeypatch.setattr(trainer, "ingest_labels", lambda original=trainer.ingest_labels: polled.append(original()) or polled[-1])
    trainer.run_episode(trainer.env, trainer.env.reset()[0], explore=True)
    assert polled[0] == 1 and trainer.last_label_id == second
    web.close()
    trainer.store.close()
