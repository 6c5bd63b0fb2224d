"""Each higher-level variant trains through Algorithm 1 on the real maze, with labels from the store."""

import csv
import math
import time

import numpy as np
import pytest
import torch

from db import SharedStart, Store, shared_start
from trainer.config import TrainConfig
from trainer.sac import SACConfig
from trainer.train import Trainer, open_metrics, train


def tiny(algo: str, run_dir, **changes) -> TrainConfig:
    """Random pairing of 5-step segments, every label trained on (the tests below say where not)."""
    return TrainConfig(**{
        **dict(algo=algo, run_dir=str(run_dir), segment_length=5, feedback_every=1, pairs_per_feedback=3,
               pairing="random", holdout_share=0.0,
               lower=SACConfig(hidden=32, layers=1, batch_size=32, buffer_episodes=10),
               higher_hidden=32, higher_layers=1, higher_batch_size=8, torch_threads=1),
        **changes,
    })


@pytest.mark.parametrize("algo", ["dipper", "dipper-feasible", "dipper-reparam", "dipper-no-v"])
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
    assert trainer.signed_lam() == (-trainer.lam if algo == "dipper-feasible" else trainer.lam)
    assert any(not torch.equal(a, b) for a, b in zip(before, trainer.policy.parameters()))
    assert math.isfinite(trainer.last_losses["higher_loss"])


def test_hier_trains_its_higher_level_by_sac(tmp_path):
    trainer = Trainer(tiny("hier", tmp_path), Store.for_run(tmp_path))
    for _ in range(2):
        trainer.train_episode()
    assert len(trainer.higher_buffer) == 2
    assert {"higher_critic_loss", "higher_actor_loss", "lower_critic_loss"} <= set(trainer.last_losses)
    assert trainer.dpo_updates == 0


def test_without_a_teacher_only_the_newest_pairs_wait(tmp_path):
    """--max-pairs-waiting 4, 3 pairs a round: after 3 rounds the 4 newest unlabelled pairs wait, the
    older unlabelled ones are retired (kept), and a labelled pair is never retired."""
    import dataclasses

    trainer = Trainer(dataclasses.replace(tiny("dipper", tmp_path), teacher="none", max_pairs_waiting=4,
                                          pairs_per_feedback=3), Store.for_run(tmp_path))
    trainer.train_episode()
    trainer.train_episode()
    trainer.train_episode()
    assert trainer.store.counts()["pairs"] == 9
    counts = trainer.store.queue_counts()
    assert (counts["pairs_ready"], counts["pairs_retired"]) == (4, 5)  # the 4 newest (6 to 9) wait
    trainer.store.add_label(9, "alice", "left")
    trainer.train_episode()  # 10 to 12: of 6, 7, 8, 10, 11, 12 the 4 newest wait
    counts = trainer.store.queue_counts()  # 12 = 1 labelled (never retired) + 7 retired + 4 waiting
    assert trainer.store.counts()["pairs"] == 12 and (counts["pairs_ready"], counts["pairs_retired"]) == (4, 7)
    lease = trainer.store.next_pair("bob")
    assert lease.pair_id == 8  # the oldest of the 4 newest unlabelled (8, 10, 11, 12); 9 is labelled
    with pytest.raises(Exception, match="max-pairs-waiting"):
        dataclasses.replace(tiny("dipper", tmp_path), max_pairs_waiting=-1).validate()


def test_pairs_on_demand_when_an_annotator_waits_or_few_pairs_wait(tmp_path, monkeypatch):
    """Random pairing, people labelling: a label poll forms a feedback round (not waiting for
    --feedback-every episodes) when fewer than --pairs-per-feedback pairs wait for an answer, or when
    an annotator got a 204 since the last such round; each 204 is acted on once."""
    import dataclasses

    import trainer.train as train_module

    monkeypatch.setattr(train_module, "LABEL_POLL_SECONDS", 0.0)
    trainer = Trainer(dataclasses.replace(tiny("dipper", tmp_path), teacher="none", feedback_every=1000,
                                          pairs_per_feedback=3, max_pairs_waiting=0), Store.for_run(tmp_path))
    trainer.train_episode()  # the first round, as soon as two segments make a pair (3: every pair of them)
    trainer.train_episode()  # 3 wait, nobody asked: no round; its segments make new pairs possible
    assert trainer.store.counts()["pairs"] == 3
    trainer.poll_labels()
    assert trainer.store.counts()["pairs"] == 3  # 3 wait, nobody asked: nothing new
    web = Store.for_run(tmp_path)  # the web app's process
    for name in ("alice", "bob"):
        web.add_label(web.next_pair(name).pair_id, name, "left")
    trainer.poll_labels()  # 1 pair waits, fewer than 3: a round at once
    assert trainer.store.counts()["pairs"] == 6 and trainer.store.pairs_waiting() == 4
    assert web.want_pairs()  # carol got a 204 (pairs 3 to 6 are leased to others, say)
    trainer.poll_labels()
    assert trainer.store.counts()["pairs"] == 9
    trainer.poll_labels()  # that 204 was answered; 7 wait
    assert trainer.store.counts()["pairs"] == 9
    web.close()


def test_same_start_pairs_come_sooner_when_a_person_waits(tmp_path, monkeypatch):
    """Same-start pairing, people labelling: when an annotator got a 204, or no pair waits for an
    answer once anyone has asked, the episode's SAC batches stop at the next poll so the twin that
    makes the pair is rolled out at once; the batches cut short are owed and paid (at most n_batches
    more an episode) once a pair waits, so the primitive's update count catches up. A run nobody
    has asked of trains as ever."""
    import dataclasses

    import trainer.train as train_module

    monkeypatch.setattr(train_module, "LABEL_POLL_SECONDS", 0.0)
    trainer = Trainer(dataclasses.replace(tiny("dipper", tmp_path), teacher="none", pairing="same-start",
                                          n_batches=4, max_pairs_waiting=0), Store.for_run(tmp_path))
    n = trainer.config.n_batches
    trainer.train_episode()  # the twin's first rollout: no pair waits, but nobody has asked
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.counts()["pairs"]) == (n, 0, 0)
    trainer.train_episode()  # the second: 3 pairs (segments of 5 of 15 steps) wait
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (2 * n, 0, 3)
    web = Store.for_run(tmp_path)  # the web app's process
    assert web.want_pairs()  # an annotator got a 204 (the 3 pairs leased to others, say)
    trainer.train_episode()  # a twin's first rollout, no pair yet: the 204 stops its batches
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (2 * n, n, 3)
    trainer.train_episode()  # its second rollout answers the 204 with 3 pairs; its 4 and the 4 owed
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (4 * n, 0, 6)
    trainer.train_episode()  # pairs wait, no new 204: an ordinary episode
    assert (trainer.sac_updates, trainer.owed_batches) == (5 * n, 0)
    for _ in range(6):  # every pair answered: nothing waits, so the next twin comes at once
        web.add_label(web.next_pair("alice").pair_id, "alice", "left")
    trainer.train_episode()  # the twin's second rollout: 3 pairs, then nothing new to cut
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (6 * n, 0, 3)
    for _ in range(3):
        web.add_label(web.next_pair("alice").pair_id, "alice", "left")
    trainer.train_episode()  # a first rollout with nothing waiting: its batches are owed
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (6 * n, n, 0)
    trainer.train_episode()
    assert (trainer.sac_updates, trainer.owed_batches, trainer.store.pairs_waiting()) == (8 * n, 0, 3)
    web.close()
    # no pairs from a rollout (hier learns nothing from labels, so branch pairing makes none): no rush
    hier = Trainer(dataclasses.replace(tiny("hier", tmp_path / "hier"), teacher="none", pairing="branch",
                                       segment_length=1, n_batches=4), Store.for_run(tmp_path / "hier"))
    hier.train_episode()
    hier.train_episode()
    assert (hier.sac_updates, hier.owed_batches, hier.store.counts()["pairs"]) == (2 * n, 0, 0)


def test_a_waiting_annotator_puts_off_at_most_max_owed_episodes_of_sac_batches(tmp_path):
    """Someone labelling without a pause keeps ``rush`` set episode after episode; the batches put
    off stop at ``max_owed_episodes`` × ``n_batches``, after which the primitive trains as ever,
    and they are paid back (n_batches more an episode) once nobody waits."""
    import dataclasses

    trainer = Trainer(dataclasses.replace(tiny("dipper", tmp_path), teacher="none", pairing="same-start",
                                          n_batches=4, max_owed_episodes=2), Store.for_run(tmp_path))
    n = trainer.config.n_batches
    trainer.train_episode()  # nobody asked: an ordinary episode fills the replay
    assert (trainer.sac_updates, trainer.owed_batches) == (n, 0)
    trainer.rush = True  # a person waits, and goes on waiting (answers every pair at once)
    trainer.lower_update()
    trainer.lower_update()
    assert (trainer.sac_updates, trainer.owed_batches) == (n, 2 * n)  # two episodes' batches put off
    trainer.lower_update()  # the cap: this episode's batches run although someone waits
    assert (trainer.sac_updates, trainer.owed_batches) == (2 * n, 2 * n)
    trainer.owed_batches = 2 * n - 1  # one short of the cap: one batch put off, the rest run
    trainer.lower_update()
    assert (trainer.sac_updates, trainer.owed_batches) == (3 * n - 1, 2 * n)
    trainer.rush = False  # nobody waits: n owed paid beside the episode's own n
    trainer.lower_update()
    assert (trainer.sac_updates, trainer.owed_batches) == (5 * n - 1, n)
    never = Trainer(dataclasses.replace(tiny("dipper", tmp_path / "never"), teacher="none", pairing="same-start",
                                        n_batches=4, max_owed_episodes=0), Store.for_run(tmp_path / "never"))
    never.train_episode()
    never.rush = True
    never.lower_update()  # 0: no batch is ever put off
    assert (never.sac_updates, never.owed_batches) == (2 * n, 0)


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


def test_same_start_pairs_share_maze_start_and_goal_and_differ_in_subgoals(tmp_path):
    """Each reset is rolled out twice; the two whole-episode segments form one pair, so the clips
    start from the same maze, start and goal. Both rollouts train the primitive."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="same-start", segment_length=0), Store.for_run(tmp_path))
    for _ in range(4):
        trainer.train_episode()
    assert trainer.store.counts() == {"segments": 4, "pairs": 2, "labels": 2}
    assert len(trainer.lower_buffer) == 4
    resets = set()
    for pair_id in (1, 2):
        first, second = (trainer.store.segment(i) for i in trainer.store.pair(pair_id))
        np.testing.assert_array_equal(first.context, second.context)  # the same maze
        np.testing.assert_array_equal(first.desired_goal, second.desired_goal)
        np.testing.assert_allclose(first.achieved[0, 0], second.achieved[0, 0], atol=1e-6)  # the same start
        assert not np.allclose(first.subgoals, second.subgoals)  # two draws of π_U
        assert shared_start(first, second) == SharedStart(scene=True, start=True, goal=True)  # what the page says
        assert first.behaviour_logp.shape == (first.num_steps,) and np.all(np.isfinite(first.behaviour_logp))
        resets.add((first.context.tobytes(), first.desired_goal.tobytes()))
    assert len(resets) == 2  # each twin has a reset of its own


def test_random_pairs_are_distinct_and_the_first_round_waits(tmp_path):
    """No pair of segments is sent twice, and the first round waits for enough distinct segments
    (3 segments make 3 pairs: a round of 4 waits for the second episode)."""
    trainer = Trainer(tiny("dipper", tmp_path, pairs_per_feedback=4, feedback_every=1), Store.for_run(tmp_path))
    trainer.train_episode()
    assert trainer.store.counts()["pairs"] == 0
    for _ in range(3):
        trainer.train_episode()
    pairs = [frozenset(trainer.store.pair(i)) for i in range(1, trainer.store.counts()["pairs"] + 1)]
    assert len(pairs) >= 8 and len(set(pairs)) == len(pairs)
    assert all(len(p) == 2 for p in pairs)


def test_held_out_pairs_share_no_segment_with_training_pairs(tmp_path):
    trainer = Trainer(tiny("dipper", tmp_path, holdout_share=0.4, feedback_every=2, pairs_per_feedback=8),
                      Store.for_run(tmp_path))
    for _ in range(6):
        trainer.train_episode()
    assert len(trainer.held_out) > 0 and len(trainer.preferences) > 0
    assert not trainer.preferences.segment_ids & trainer.held_out.segment_ids
    accuracy = trainer.held_out_accuracy()
    assert math.isnan(accuracy) or 0.0 <= accuracy <= 1.0
    # the split is a function of the stored labels: a resumed trainer makes the same one
    again = Trainer(tiny("dipper", tmp_path, holdout_share=0.4, feedback_every=2, pairs_per_feedback=8),
                    Store.for_run(tmp_path))
    again.ingest_labels()
    assert again.held_out.segment_ids == trainer.held_out.segment_ids
    again.store.close()
    trainer.store.close()


def test_implied_agreement_scores_each_part_of_the_logit_against_the_labels(tmp_path):
    """Labels set to the side π_U's own log-probabilities pick score 1 on ``policy`` and 0 when
    flipped; the V part follows the signed λ ΔV alone; ``both`` is the held-out accuracy; and
    metrics.csv's columns carry the same figures."""
    trainer = Trainer(tiny("dipper", tmp_path, holdout_share=0.4, feedback_every=2, pairs_per_feedback=8, lam=0.05),
                      Store.for_run(tmp_path))
    for _ in range(6):
        trainer.train_episode()
    data = trainer.held_out
    assert len(data) >= 2
    with torch.no_grad():
        f = trainer.dpo_forward(data.batch(np.arange(len(data))))
    policy = (f["logp"][:, 0] - f["logp"][:, 1]).sum(1).numpy()
    value = (f["values"][:, 0] - f["values"][:, 1]).sum(1).numpy()
    data.preference = [1.0 if z > 0 else 0.0 for z in policy]
    agreement = trainer.implied_agreement(data)
    assert agreement["policy"] == 1.0
    assert agreement["value"] == pytest.approx(np.mean((value > 0) == (policy > 0)))  # λ > 0: z's V part is +λΔV
    assert agreement["both"] == trainer.held_out_accuracy()
    data.preference = [0.0 if z > 0 else 1.0 for z in policy]
    assert trainer.implied_agreement(data)["policy"] == 0.0
    data.preference = [0.5] * len(data)  # only "equal" answers: nothing to score
    assert all(math.isnan(v) for v in trainer.implied_agreement(data).values())
    row = trainer.metrics_row(time.perf_counter(), 0)
    train_fit = trainer.implied_agreement(trainer.preferences)["fitted"]
    assert row["train_accuracy_fitted"] == train_fit or (math.isnan(train_fit) and math.isnan(row["train_accuracy_fitted"]))
    assert math.isnan(row["held_out_accuracy"]) and math.isnan(row["held_out_accuracy_policy"])
    trainer.store.close()


def test_held_out_selection_acts_with_the_pi_u_whose_held_out_loss_is_lower(tmp_path):
    """--dpo-select-every: the rollouts act with the untrained π_U until the trained one's eq. 15
    loss on the held-out pairs is lower; with λ = 0 and every held-out pair drawn by the acting π_U
    (the behaviour reference), the acting π_U's loss is about log 2, so held-out labels that agree
    with the trained π_U's logit switch to it and labels that disagree do not."""
    from trainer.losses import preference_logit

    config = tiny("dipper-no-v", tmp_path, holdout_share=0.4, feedback_every=2, pairs_per_feedback=8,
                  dpo_select_every=10**6)  # no comparison during training: the acting π_U stays the initial one
    trainer = Trainer(config, Store.for_run(tmp_path))
    initial = [p.detach().clone() for p in trainer.acting_policy.parameters()]
    for _ in range(6):
        trainer.train_episode()
    assert trainer.dpo_updates > 0 and len(trainer.held_out) >= 2
    assert all(torch.equal(a, b) for a, b in zip(initial, trainer.acting_policy.parameters()))
    assert not all(torch.equal(a, b) for a, b in zip(trainer.acting_policy.parameters(), trainer.policy.parameters()))
    obs = trainer.env.reset(seed=5)[0]
    acting_goal = trainer.propose_subgoal(obs, explore=False)[0]
    with torch.no_grad():  # the trained π_U's mean differs: the rollout used the acting one's
        inputs = trainer.higher_inputs(obs["observation"], obs["desired_goal"])
        anchor = trainer.anchor(obs["desired_goal"], obs["achieved_goal"])
        anchor = None if anchor is None else torch.as_tensor(anchor, dtype=torch.float32)
        trained_goal = trainer.policy.sample(inputs, anchor, deterministic=True).numpy()
        initial_goal = trainer.acting_policy.sample(inputs, anchor, deterministic=True).numpy()
    np.testing.assert_allclose(acting_goal, initial_goal)
    assert not np.allclose(acting_goal, trained_goal)

    data = trainer.held_out
    with torch.no_grad():
        f = trainer.dpo_forward(data.batch(np.arange(len(data))))
        z = preference_logit(f["logp"][:, 0], f["logp"][:, 1], f["values"][:, 0], f["values"][:, 1],
                             trainer.config.alpha, 0.0, f["reference"][:, 0], f["reference"][:, 1]).numpy()
    # near log 2 whatever the labels (not exactly: the higher level's input normaliser moved since)
    acting_loss = trainer.held_out_loss(trainer.acting_policy)
    assert acting_loss == pytest.approx(math.log(2), abs=0.01)
    data.preference = [0.0 if v > 0 else 1.0 for v in z]  # held-out labels against the trained π_U
    trainer.select_policy()
    assert trainer.selection["policy_switches"] == 0 and trainer.selection["trained_held_out_loss"] > math.log(2) + 0.01
    assert all(torch.equal(a, b) for a, b in zip(initial, trainer.acting_policy.parameters()))
    data.preference = [1.0 if v > 0 else 0.0 for v in z]  # and with it
    trainer.select_policy()
    assert trainer.selection["policy_switches"] == 1
    assert trainer.selection["acting_held_out_loss"] == trainer.selection["trained_held_out_loss"] < math.log(2) - 0.01
    assert all(torch.equal(a, b) for a, b in zip(trainer.acting_policy.parameters(), trainer.policy.parameters()))
    # a checkpoint keeps the acting π_U and the figures
    trainer.save(tmp_path)
    from trainer.train import CHECKPOINT, load_checkpoint

    again = Trainer(config, Store.for_run(tmp_path))
    again.load_state_dict(load_checkpoint(tmp_path / CHECKPOINT))
    assert all(torch.equal(a, b) for a, b in zip(again.acting_policy.parameters(), trainer.acting_policy.parameters()))
    assert again.selection == trainer.selection
    row = trainer.metrics_row(time.perf_counter(), 0)
    assert row["policy_switches"] == 1 and row["acting_held_out_loss"] < math.log(2) - 0.01
    again.store.close()
    trainer.store.close()


def test_a_resumed_run_keeps_metrics_rows_written_under_another_header(tmp_path):
    """A metrics.csv from a version with fewer columns is rewritten under the union header (old
    rows' new cells ``nan``), every old figure kept; a row with cells beyond its header is kept
    whole in metrics.csv.bak."""
    path = tmp_path / "metrics.csv"
    path.write_text("env_steps,held_out_accuracy\n100,0.5\n200,0.75\n")
    file, writer = open_metrics(path, ["env_steps", "held_out_accuracy_policy", "held_out_accuracy"])
    writer.writerow({"env_steps": 300, "held_out_accuracy_policy": 0.6, "held_out_accuracy": 0.7})
    file.close()
    with path.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["env_steps", "held_out_accuracy", "held_out_accuracy_policy"]
    assert [r["env_steps"] for r in rows] == ["100", "200", "300"]
    assert [r["held_out_accuracy"] for r in rows] == ["0.5", "0.75", "0.7"]
    assert [r["held_out_accuracy_policy"] for r in rows] == ["nan", "nan", "0.6"]
    assert not path.with_suffix(".csv.bak").exists()
    # the same columns again: appended, nothing rewritten
    file, writer = open_metrics(path, ["env_steps", "held_out_accuracy", "held_out_accuracy_policy"])
    writer.writerow({"env_steps": 400, "held_out_accuracy": 0.8, "held_out_accuracy_policy": 0.9})
    file.close()
    assert path.read_text().count("env_steps") == 1 and path.read_text().endswith("400,0.8,0.9\n")
    # an old row with a cell too many (appended by a version that did not check): the file as it was is kept
    damaged = "env_steps\n100\n200,0.5\n"
    path.write_text(damaged)
    file, _ = open_metrics(path, ["env_steps", "held_out_accuracy"])
    file.close()
    assert path.with_suffix(".csv.bak").read_text() == damaged
    assert path.read_text().splitlines() == ["env_steps,held_out_accuracy", "100,nan", "200,nan"]


def policy_kl(trainer: Trainer, reference: torch.nn.Module, inputs: torch.Tensor) -> float:
    from trainer.losses import gaussian_kl

    with torch.no_grad():
        return float(gaussian_kl(*trainer.policy.gaussian(inputs), *reference.gaussian(inputs)).mean())


@pytest.mark.parametrize("steps_per_label", [4.0, 0.0])
def test_dpo_without_new_labels_stays_at_its_anchor(tmp_path, steps_per_label):
    """Once the label budget is spent, DPO stops (KL 0 from the policy at that moment) unless
    ``dpo_steps_per_label`` is 0, where dipper-reparam's feasibility term keeps moving π_U."""
    import copy

    trainer = Trainer(tiny("dipper-reparam", tmp_path, label_budget=3, dpo_steps_per_label=steps_per_label,
                           higher_updates=4), Store.for_run(tmp_path))
    while trainer.labels_given < 3 or trainer.dpo_allowance() > 0:
        trainer.train_episode()
    frozen = copy.deepcopy(trainer.policy)
    inputs = trainer.higher_inputs(torch.randn(64, trainer.state_dim + trainer.task.context_dims),
                                   torch.randn(64, 3))
    for _ in range(3):
        trainer.train_episode()
    kl = policy_kl(trainer, frozen, inputs)
    if steps_per_label:
        assert kl == 0.0
    else:
        assert kl > 1e-6
    trainer.store.close()


def test_hier_relabelled_actions_keep_their_subgoal(tmp_path):
    """HIER's action means the same subgoal whatever goal hindsight puts beside it (lead 5)."""
    trainer = Trainer(tiny("hier", tmp_path), Store.for_run(tmp_path))
    episode = trainer.train_episode()
    np.testing.assert_allclose(trainer.hier_subgoal(episode.higher_actions, episode.achieved[:: trainer.k][:-1]),
                               episode.subgoals, atol=1e-6)
    sample = trainer.higher_buffer.sample(256, trainer.rng)
    relabelled = ~np.all(np.isclose(sample.goal, episode.desired_goal), axis=1)
    assert relabelled.sum() > 50
    achieved = sample.obs[:, :3]  # the grip position is the maze's achieved goal
    subgoals = trainer.hier_subgoal(sample.action[relabelled], achieved[relabelled])
    distance = np.linalg.norm(subgoals[:, None] - episode.subgoals[None], axis=-1).min(axis=1)
    assert np.all(distance < 1e-5)  # each one is a subgoal the primitive actually chased
    trainer.store.close()


def test_hac_stores_hindsight_actions_and_penalises_missed_tests(tmp_path):
    """HAC (Levy et al. 2019): each higher-level transition's action is the subgoal the primitive
    reached (hindsight action), and every tested subgoal the primitive missed becomes a penalty
    transition (s, proposed action, g*) with reward −H and no bootstrap, mixed into SAC's batches; −H
    is the floor of the higher level's Q (HAC bounds it to [−H, 0]), the sparse reward's −1/(1−γ)
    the floor of the primitive's."""
    trainer = Trainer(tiny("hac", tmp_path, hac_test_share=1.0), Store.for_run(tmp_path))
    episode = trainer.train_episode()
    k, steps = trainer.k, trainer.higher_steps
    before, reached = episode.achieved[::k][:steps], episode.achieved[k::k][:steps]
    stored = trainer.higher_buffer.action[0]
    np.testing.assert_allclose(trainer.hier_subgoal(stored, before),
                               np.clip(reached, trainer.subgoal_low, trainer.subgoal_high), atol=1e-5)
    assert not np.allclose(stored, episode.higher_actions)  # the untrained primitive reaches other points
    gaps = np.linalg.norm(reached - episode.subgoals, axis=-1)
    missed = np.flatnonzero(gaps > trainer.config.lower.distance_threshold)
    assert episode.missed_tests == missed.tolist() and len(missed) > 0  # every subgoal was tested
    assert len(trainer.penalties) == len(missed)
    np.testing.assert_array_equal(trainer.penalties.action[: len(missed)], episode.higher_actions[missed])
    np.testing.assert_array_equal(trainer.penalties.goal[: len(missed)], np.repeat(episode.desired_goal[None], len(missed), 0))
    batch = trainer.penalties.sample(4, trainer.rng)
    assert np.all(batch.reward == -steps) and np.all(batch.done == 1)
    assert trainer.higher_sac.config.q_floor == -steps and trainer.lower.config.q_floor is None
    mixed = trainer.higher_batch(512)
    assert len(mixed.reward) == 512 and 0 < mixed.done.sum() < 512  # penalties in proportion to their share
    row = trainer.metrics_row(time.perf_counter(), 0)  # metrics.csv: how often tests miss, the penalties' share
    assert episode.tests == steps and row["hac_missed_share"] == pytest.approx(len(missed) / steps)
    assert row["hac_penalty_share"] == pytest.approx(len(missed) / (len(missed) + len(trainer.higher_buffer) * steps))
    trainer.store.close()

    untested = Trainer(tiny("hac", tmp_path / "untested", hac_test_share=0.0), Store.for_run(tmp_path / "untested"))
    assert untested.train_episode().missed_tests == [] and len(untested.penalties) == 0
    row = untested.metrics_row(time.perf_counter(), 0)
    assert math.isnan(row["hac_missed_share"]) and row["hac_penalty_share"] == 0.0
    untested.store.close()


def test_dac_discriminator_tells_the_demonstration_from_replay_and_rewards_it(tmp_path):
    """DAC: D learns to separate the maze's scripted demonstration from the untrained agent's replay;
    its reward log D − log(1 − D) is then positive on demonstration transitions and negative on the
    agent's, and it is what SAC's batch carries in place of the environment's reward."""
    trainer = Trainer(tiny("dac", tmp_path, n_batches=0), Store.for_run(tmp_path))
    assert trainer.demo is not None and trainer.demo.success and len(trainer.lower_buffer) == 0  # D's, not SAC's replay
    for _ in range(2):
        trainer.train_episode()
    assert trainer.store.counts()["pairs"] == 0
    for _ in range(150):
        batch = trainer.lower_buffer.sample(64, trainer.rng)
        relabelled, stats = trainer.discriminator_step(batch)
    expected = trainer.discriminator(trainer.lower.transition_inputs(batch)).detach().clamp(-10, 10).numpy()
    np.testing.assert_allclose(relabelled.reward, expected, atol=1e-5)
    demo = trainer.lower.transition_inputs(trainer.demo_buffer.sample(256, trainer.rng))
    agent = trainer.lower.transition_inputs(trainer.lower_buffer.sample(256, trainer.rng))
    demo_reward, agent_reward = trainer.discriminator.reward(demo), trainer.discriminator.reward(agent)
    assert float((demo_reward > 0).float().mean()) > 0.9 and float((agent_reward < 0).float().mean()) > 0.9
    assert stats["discriminator_expert_accuracy"] > 0.9 and stats["discriminator_agent_accuracy"] > 0.9
    trainer.store.close()


@pytest.mark.parametrize("noise", ["common", "independent"])
def test_twins_share_the_primitives_exploration_noise(tmp_path, noise, monkeypatch):
    """With --twin-noise common, the two rollouts of a twin differ only through π_U's subgoals: with
    π_U made deterministic they are the same rollout; with independent noise they are not."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="same-start", segment_length=0, twin_noise=noise),
                      Store.for_run(tmp_path))
    propose = trainer.propose_subgoal
    monkeypatch.setattr(trainer, "propose_subgoal", lambda obs, explore, env=None, **kw: propose(obs, False, env))
    first = trainer.twin_rollout(trainer.reset_env())
    second = trainer.twin_rollout(trainer.reset_env())  # the same twin: its seed is kept until it is paired
    np.testing.assert_array_equal(first.subgoals[0], second.subgoals[0])
    same = np.allclose(first.achieved, second.achieved, atol=1e-6)
    assert same == (noise == "common")
    trainer.store.close()


def test_twin_explore_one_branches_at_one_step(tmp_path):
    """--twin-explore one: the twin's two rollouts share every subgoal before the branch step j and
    the state at j; they differ at j (two draws of π_U in one state)."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="same-start", segment_length=0, twin_explore="one"),
                      Store.for_run(tmp_path))
    first = trainer.twin_rollout(trainer.reset_env())
    second = trainer.twin_rollout(trainer.reset_env())
    j, k = trainer.twin_seed % trainer.higher_steps, trainer.k
    np.testing.assert_allclose(first.subgoals[:j], second.subgoals[:j], atol=1e-6)
    np.testing.assert_allclose(first.achieved[: j * k + 1], second.achieved[: j * k + 1], atol=1e-6)
    assert not np.allclose(first.subgoals[j], second.subgoals[j])
    trainer.store.close()


def test_oracle_proposes_shortest_path_waypoints_and_learns_nothing_above(tmp_path):
    from trainer.train import ORACLE_CELLS

    trainer = Trainer(tiny("oracle", tmp_path), Store.for_run(tmp_path))
    before = [p.detach().clone() for p in trainer.policy.parameters()]
    obs = trainer.env.reset(seed=3)[0]
    episode = trainer.run_episode(trainer.env, obs, explore=True)
    for subgoal, achieved in zip(episode.subgoals, episode.achieved[:: trainer.k]):
        expected = trainer.env.unwrapped.waypoint(achieved, ORACLE_CELLS)
        np.testing.assert_allclose(subgoal, np.clip(expected, trainer.subgoal_low, trainer.subgoal_high), atol=1e-6)
    trainer.train_episode()
    trainer.train_episode()
    assert trainer.store.counts()["labels"] > 0 and trainer.dpo_updates == 0
    assert all(torch.equal(a, b) for a, b in zip(before, trainer.policy.parameters()))
    with pytest.raises(Exception, match="--env maze"):
        TrainConfig(algo="oracle", env="push").validate()
    trainer.store.close()


def test_branch_pairs_compare_two_subgoals_tried_from_one_state(tmp_path):
    """--pairing branch: at 3 steps of each episode a second subgoal is chased for k steps from the
    saved state; each pair is that branch and the episode's own step there (one-step segments from
    one state). The branch steps count as env steps; only the episode itself enters the replay."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, branches_per_episode=3),
                      Store.for_run(tmp_path))
    for _ in range(2):
        trainer.train_episode()
    assert trainer.store.counts() == {"segments": 12, "pairs": 6, "labels": 6}
    assert trainer.env_steps == 2 * (trainer.task.episode_steps + 3 * trainer.k)
    assert len(trainer.lower_buffer) == 2
    for pair_id in range(1, 7):
        first, second = (trainer.store.segment(i) for i in trainer.store.pair(pair_id))
        assert first.num_steps == second.num_steps == 1
        assert (first.episode, first.start_step) == (second.episode, second.start_step)
        np.testing.assert_array_equal(first.context, second.context)
        np.testing.assert_allclose(first.replay_states[0, 0], second.replay_states[0, 0], atol=1e-6)  # one state
        assert not np.allclose(first.subgoals, second.subgoals)  # two draws of π_U there
    trainer.store.close()


def test_branch_candidates_rank_distinct_cells_among_themselves(tmp_path):
    """--branch-candidates 3 (plan π_U): at each of 2 branch steps, 3 cells, all different, are
    chased from the saved state; each is paired with the episode's own step and with the other two:
    3 + 3 pairs a step, every pair's two segments from that one state, no pair seen twice."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, branches_per_episode=2,
                           branch_candidates=3, higher_arch="plan", branch_near=3, branch_against="mode"),
                      Store.for_run(tmp_path))
    trainer.train_episode()
    assert trainer.store.counts() == {"segments": 2 + 6, "pairs": 12, "labels": 12}  # own steps + branches
    assert trainer.env_steps == trainer.task.episode_steps + 6 * trainer.k
    maze = trainer.env.unwrapped
    by_step: dict[int, set] = {}
    seen = set()
    for pair_id in range(1, 13):
        ids = trainer.store.pair(pair_id)
        assert frozenset(ids) not in seen
        seen.add(frozenset(ids))
        first, second = (trainer.store.segment(i) for i in ids)
        assert first.start_step == second.start_step
        np.testing.assert_allclose(first.replay_states[0, 0], second.replay_states[0, 0], atol=1e-6)
        cells = [tuple(int(v) for v in maze.point_cell(s.subgoals[0])) for s in (first, second)]
        assert cells[0] != cells[1]
        by_step.setdefault(first.start_step, set()).update(cells)
    assert len(by_step) == 2 and all(len(cells) == 4 for cells in by_step.values())  # own + 3 distinct draws
    trainer.store.close()
    with pytest.raises(Exception, match="--branch-candidates must be in"):
        TrainConfig(pairing="branch", branch_candidates=0).validate()
    with pytest.raises(Exception, match="add --pairing branch"):
        TrainConfig(branch_candidates=2).validate()


def test_branch_against_mode_pairs_a_draw_with_what_pi_u_would_propose(tmp_path):
    """--branch-against mode: at each branch step the episode goes on with π_U's mode (the subgoal
    evaluation proposes there) and the branch is a draw; at every other step the episode draws."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, branch_against="mode"),
                      Store.for_run(tmp_path))
    obs = trainer.reset_env()
    episode = trainer.twin_rollout(obs)
    mode = lambda i: trainer.policy.sample(  # noqa: E731
        trainer.higher_inputs(np.concatenate([episode.state[i * trainer.k], episode.context]), episode.desired_goal),
        torch.as_tensor(episode.desired_goal), deterministic=True).detach().numpy()
    branch_steps = {b.step for b in episode.branches}
    assert len(branch_steps) == 3
    for i in range(trainer.higher_steps):
        assert np.allclose(episode.subgoals[i], mode(i), atol=1e-5) == (i in branch_steps)
    for branch in episode.branches:
        assert not np.allclose(branch.subgoal, episode.subgoals[branch.step], atol=1e-3)
    trainer.store.close()


@pytest.mark.parametrize("selection", ["uniform", "uncertain"])
def test_query_selection_sends_one_pair_in_query_ratio(tmp_path, selection):
    """--query-ratio 3: of an episode's 3 branch pairs one is stored and labelled; with uncertain
    selection it is the pair whose implied preference under π_U is nearest 0.5 (smallest |z|)."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, branches_per_episode=3,
                           query_ratio=3, query_selection=selection), Store.for_run(tmp_path))
    trainer.train_episode()  # a first episode, so π_U's higher-level normaliser has seen states
    assert trainer.store.counts() == {"segments": 2, "pairs": 1, "labels": 1}
    episode = trainer.twin_rollout(trainer.reset_env())
    segments, branches = trainer.cut_segments(episode), trainer.branch_segments(episode)
    own = {segment.start_step: segment for segment in segments}
    candidates = [(own[b.start_step], b) for b in branches]
    size = np.abs(trainer.candidate_logits(candidates))
    assert len(np.unique(size.round(6))) == 3  # three different answers, so the pick is meaningful
    trainer.collect_pairs(segments, branches)
    assert trainer.store.counts()["pairs"] == 2
    sent = trainer.store.segment(max(trainer.store.pair(2)))
    picked = [i for i, (_, b) in enumerate(candidates) if np.allclose(b.subgoals, sent.subgoals)
              or np.allclose(own[b.start_step].subgoals, sent.subgoals) and b.start_step == sent.start_step]
    assert len(picked) == 1
    if selection == "uncertain":
        assert picked[0] == int(np.argmin(size))
    trainer.store.close()


def test_uncertain_selection_needs_a_pi_u_trained_on_labels():
    with pytest.raises(Exception, match="query-selection uniform"):
        TrainConfig(algo="hier", query_ratio=3, query_selection="uncertain").validate()
    with pytest.raises(Exception, match="query-ratio"):
        TrainConfig(query_ratio=0).validate()


@pytest.mark.parametrize("noise", ["common", "independent"])
def test_a_branch_starts_from_the_restored_state(tmp_path, noise, monkeypatch):
    """With π_U made deterministic and common noise, the branch chases the same subgoal with the same
    noise from the same state as the episode's own step: the same k steps, so the state was put back
    faithfully. With independent noise the two differ."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, twin_noise=noise),
                      Store.for_run(tmp_path))
    propose = trainer.propose_subgoal
    monkeypatch.setattr(trainer, "propose_subgoal", lambda obs, explore, env=None, **kw: propose(obs, False, env))
    episode = trainer.twin_rollout(trainer.reset_env())
    assert len(episode.branches) == 3
    k = trainer.k
    for branch in episode.branches:
        own = episode.achieved[branch.step * k : branch.step * k + k + 1]
        np.testing.assert_allclose(branch.achieved[0], own[0], atol=1e-6)
        assert np.allclose(branch.achieved, own, atol=1e-4) == (noise == "common")
    trainer.store.close()


def test_twin_noise_mean_pairs_the_own_subgoal_and_a_draw_each_chased_with_the_primitive_mean(tmp_path):
    """--twin-noise mean: at each branch step the episode's own subgoal is chased once more from the
    saved state, as a branch, and every branch chase follows the primitive's mean (no exploration
    noise can flip the label); the episode's own chase keeps its noise. Each pair is that own chase
    and a draw, both from one state; their k steps each count as env steps, only the episode is replay."""
    trainer = Trainer(tiny("dipper-feasible", tmp_path, pairing="branch", segment_length=0, twin_noise="mean"),
                      Store.for_run(tmp_path))
    chase, explored = trainer.chase, []

    def recording(env, obs, subgoal, explore, raw=False, primitive=None):
        explored.append((raw, explore))
        return chase(env, obs, subgoal, explore, raw=raw, primitive=primitive)

    trainer.chase = recording
    trainer.train_episode()
    assert set(explored) == {(True, False), (False, True)}  # branch chases: the mean; the episode: explores
    assert explored.count((True, False)) == 2 * 3
    assert trainer.store.counts() == {"segments": 6, "pairs": 3, "labels": 3}
    assert trainer.env_steps == trainer.task.episode_steps + 6 * trainer.k
    assert len(trainer.lower_buffer) == 1
    del trainer.chase
    episode = trainer.twin_rollout(trainer.reset_env())
    own, drawn = episode.branches[::2], episode.branches[1::2]
    assert len(own) == len(drawn) == 3
    k = trainer.k
    for mine, other in zip(own, drawn):
        assert mine.step == other.step
        np.testing.assert_array_equal(mine.subgoal, episode.subgoals[mine.step])
        assert mine.behaviour_logp == pytest.approx(float(episode.behaviour_logp[mine.step]))
        assert not np.allclose(other.subgoal, mine.subgoal)
        np.testing.assert_allclose(mine.achieved[0], other.achieved[0], atol=1e-6)  # one state
        episode_chase = episode.achieved[mine.step * k : mine.step * k + k + 1]
        assert not np.allclose(mine.achieved, episode_chase, atol=1e-4)  # the episode's chase had noise
    for pair_id in range(1, 4):
        first, second = (trainer.store.segment(i) for i in trainer.store.pair(pair_id))
        assert first.num_steps == second.num_steps == 1 and first.start_step == second.start_step
    trainer.store.close()
    with pytest.raises(Exception, match="add --pairing branch"):
        TrainConfig(twin_noise="mean").validate()


def test_branch_pairing_refuses_longer_segments():
    with pytest.raises(Exception, match="one-step segments"):
        TrainConfig(pairing="branch", segment_length=5).validate()
    for bad in (0, 16):
        with pytest.raises(Exception, match="branches-per-episode"):
            TrainConfig(pairing="branch", branches_per_episode=bad).validate()
    assert TrainConfig(pairing="branch").segment_steps() == 1
    with pytest.raises(Exception, match="--pairing branch"):
        TrainConfig(branch_against="mode").validate()


@pytest.mark.parametrize("holdout_share", [0.0, 1.0])
def test_an_undone_label_leaves_the_dpo_data_at_the_next_poll(tmp_path, holdout_share, monkeypatch):
    """The web app undoes a label in the store; the trainer's next poll (every 0.5 s) drops it from
    the training pairs or the held-out ones, and the annotator's new answer on the pair comes in."""
    import dataclasses

    import trainer.train as train_module

    config = dataclasses.replace(tiny("dipper", tmp_path), teacher="none", holdout_share=holdout_share)
    trainer = Trainer(config, Store.for_run(tmp_path))
    trainer.train_episode()  # 3 pairs in the store, no labels
    data, other = (trainer.preferences, trainer.held_out) if holdout_share == 0 else (trainer.held_out, trainer.preferences)
    web = Store.for_run(tmp_path)
    first, second = (web.next_pair(name).pair_id for name in ("alice", "bob"))
    kept = web.add_label(first, "alice", "left")
    undone = web.add_label(second, "bob", "right")
    clock = [1000.0]
    monkeypatch.setattr(train_module.time, "monotonic", lambda: clock[0])
    trainer._polled_at = clock[0] - train_module.LABEL_POLL_SECONDS  # the last poll was one period ago
    trainer.poll_labels()
    assert data.label_ids == [kept, undone] and data.preference == [1.0, 0.0] and len(other) == 0
    segments_of_undone = set(web.pair(second))
    assert segments_of_undone <= data.segment_ids

    web.retract_label(undone, "bob")
    clock[0] += 0.1
    trainer.poll_labels()  # too soon after the last poll: still there
    assert data.label_ids == [kept, undone]
    clock[0] += train_module.LABEL_POLL_SECONDS
    trainer.poll_labels()
    assert data.label_ids == [kept] and data.preference == [1.0] and len(data.obs) == len(data.subgoals) == 1
    assert data.segment_ids == set(web.pair(first))  # the undone pair's segments left with it
    np.testing.assert_array_equal(data.subgoals[0][0], trainer.store.segment(web.pair(first)[0]).subgoals)

    assert web.next_pair("bob").pair_id == second  # shown to bob again; he answers again
    relabelled = web.add_label(second, "bob", "equal")
    clock[0] += train_module.LABEL_POLL_SECONDS
    trainer.poll_labels()
    assert data.label_ids == [kept, relabelled] and data.preference == [1.0, 0.5]
    # a trainer started afresh on the store reads the same data
    again = Trainer(config, Store.for_run(tmp_path))
    again.ingest_labels()
    fresh = again.preferences if holdout_share == 0 else again.held_out
    assert fresh.label_ids == [kept, relabelled] and again.retracted_label_ids == {undone}
    for store in (web, again.store, trainer.store):
        store.close()


def test_a_pair_pools_at_most_a_few_answers(make_segment):
    """30 names answering one pair after two others: the soft label stays the mean of the first
    ANSWERS_PER_PAIR answers, and an undo makes room for the next one."""
    from trainer.train import ANSWERS_PER_PAIR, PreferenceDataset

    data = PreferenceDataset()
    first, second = make_segment(), make_segment()
    first.id, second.id = 1, 2
    data.add(first, second, 0.0, label_id=1, pair_id=7)
    data.add(first, second, 0.0, label_id=2, pair_id=7)
    for label_id in range(3, 33):
        data.add(first, second, 1.0, label_id=label_id, pair_id=7)
    assert len(data) == 1
    assert data.preference[0] == pytest.approx((ANSWERS_PER_PAIR - 2) / ANSWERS_PER_PAIR)
    data.remove({1})
    data.add(first, second, 0.0, label_id=99, pair_id=7)  # room again: the next answer counts
    assert data.preference[0] == pytest.approx((ANSWERS_PER_PAIR - 2) / ANSWERS_PER_PAIR)


def test_several_answers_on_one_pair_are_one_soft_label(tmp_path):
    """Answers of several annotators on one pair are one DPO entry whose P(first preferred) is their
    mean; an undo takes its answer out of the mean; 30 names on one pair still make one entry."""
    import dataclasses

    config = dataclasses.replace(tiny("dipper", tmp_path), teacher="none")
    trainer = Trainer(config, Store.for_run(tmp_path))
    trainer.train_episode()  # 3 pairs in the store, no labels
    web = Store.for_run(tmp_path)
    pair, other = (web.next_pair(name).pair_id for name in ("alice", "bob"))
    alice = web.add_label(pair, "alice", "left")
    bob = web.add_label(pair, "bob", "right")
    carol = web.add_label(pair, "carol", "left")
    web.add_label(other, "alice", "equal")
    trainer.ingest_labels()
    data = trainer.preferences
    assert data.pair_ids == [pair, other] and data.preference == pytest.approx([2 / 3, 0.5])
    web.retract_label(carol, "carol")
    trainer.ingest_labels()
    assert data.preference == [0.5, 0.5]  # alice's left and bob's right
    for label_id, name in ((alice, "alice"), (bob, "bob")):
        web.retract_label(label_id, name)
    trainer.ingest_labels()
    assert data.pair_ids == [other] and len(data.obs) == 1 and data.segment_ids == set(web.pair(other))
    for i in range(30):
        web.add_label(pair, f"name-{i}", "right")
    trainer.ingest_labels()
    assert data.pair_ids == [other, pair] and data.preference == [0.5, 0.0] and len(data.obs) == 2
    for store in (web, trainer.store):
        store.close()


@pytest.mark.parametrize("eps", [0.0, 0.2])
def test_label_smoothing_bounds_the_logit_dpo_fits(tmp_path, eps):
    """Conservative DPO: on a strict label repeated, eq. 15's logit (with its reference) settles
    at log((1 − ε)/ε) under ``--label-smoothing ε``; without it, it keeps growing past that."""
    from trainer.losses import preference_logit
    from trainer.train import PreferenceDataset

    trainer = Trainer(tiny("dipper-no-v", tmp_path, dpo_kl=0.0, label_smoothing=eps, higher_lr=3e-3),
                      Store.for_run(tmp_path))
    trainer.train_episode()
    pair = next(i for i, p in enumerate(trainer.preferences.preference) if p != 0.5)
    one = PreferenceDataset()
    for name in ("obs", "goal", "achieved", "subgoals", "reference", "preference", "label_ids"):
        getattr(one, name).append(getattr(trainer.preferences, name)[pair])
    trainer.preferences = one
    preferred = 1.0 if one.preference[0] > 0.5 else -1.0

    def logit() -> float:
        with torch.no_grad():
            f = trainer.dpo_forward(one.batch(np.array([0])))
            z = preference_logit(f["logp"][:, 0], f["logp"][:, 1], f["values"][:, 0], f["values"][:, 1],
                                 trainer.config.alpha, 0.0, f["reference"][:, 0], f["reference"][:, 1])
        return preferred * float(z[0])

    for _ in range(600):
        trainer.dpo_step()
    target = math.log(4.0)  # (1 − 0.2) / 0.2
    if eps:
        assert logit() == pytest.approx(target, abs=0.15)
    else:
        assert logit() > 2 * target
    trainer.store.close()


def test_flat_chases_the_desired_goal_and_forms_no_pairs(tmp_path):
    """--algo flat: no higher level. Every subgoal is g* clipped to the box, each reset is rolled out
    once (no twin, no branch), nothing goes to the store, no DPO step; the primitive trains by SAC
    and a checkpoint round trip keeps its counters and networks."""
    import time

    from trainer.train import CHECKPOINT, load_checkpoint

    trainer = Trainer(tiny("flat", tmp_path, pairing="same-start", segment_length=0), Store.for_run(tmp_path))
    for _ in range(3):
        episode = trainer.train_episode()
        expected = np.clip(episode.desired_goal, trainer.subgoal_low, trainer.subgoal_high)
        np.testing.assert_array_equal(episode.subgoals, np.broadcast_to(expected, episode.subgoals.shape))
        assert episode.branches == [] and trainer.twin_seed is None  # no twin kept for a second rollout
    assert trainer.store.counts() == {"segments": 0, "pairs": 0, "labels": 0}
    assert len(trainer.preferences) == len(trainer.held_out) == 0 and trainer.labels_given == 0
    assert trainer.dpo_updates == 0 and trainer.sac_updates == 3 * trainer.config.n_batches
    assert trainer.env_steps == 3 * trainer.task.episode_steps and len(trainer.lower_buffer) == 3
    assert math.isfinite(trainer.last_losses["lower_critic_loss"])
    assert math.isnan(trainer.metrics_row(time.perf_counter(), 0)["held_out_accuracy"])

    trainer.save(tmp_path)
    again = Trainer(tiny("flat", tmp_path, pairing="same-start", segment_length=0), Store.for_run(tmp_path))
    again.load_state_dict(load_checkpoint(tmp_path / CHECKPOINT))
    for name in ("env_steps", "episodes", "sac_updates", "dpo_updates", "labels_given"):
        assert getattr(again, name) == getattr(trainer, name)
    assert all(torch.equal(a, b) for a, b in zip(trainer.lower.actor.parameters(), again.lower.actor.parameters()))
    again.train_episode()
    assert again.episodes == 4 and again.store.counts()["pairs"] == 0
    again.store.close()
    trainer.store.close()


def test_dipper_random_regularises_with_a_fixed_random_value(tmp_path):
    """--algo dipper-random: eq. 15's λΔV term takes V_rand, a never-trained random network in V_L^k's
    range [−1/(1−γ), 0], not the primitive's V_L^k; it stays the same while the primitive trains and
    through a checkpoint round trip, and DPO steps on it with dipper-feasible's sign (−λ)."""
    from trainer.train import CHECKPOINT, load_checkpoint

    trainer = Trainer(tiny("dipper-random", tmp_path), Store.for_run(tmp_path))
    assert trainer.signed_lam() == -trainer.config.lam
    for _ in range(2):
        trainer.train_episode()
    assert trainer.dpo_updates > 0 and math.isfinite(trainer.last_losses["higher_loss"])
    batch = trainer.preferences.batch(np.arange(len(trainer.preferences)))
    obs, subgoals = (torch.as_tensor(x).reshape(-1, x.shape[-1]) for x in (batch[0], batch[3]))
    values = trainer.dpo_forward(batch)["values"].reshape(-1)
    np.testing.assert_array_equal(values.numpy(), trainer.reference_values(obs, subgoals).numpy())
    with torch.no_grad():
        lower = trainer.lower.value(obs, subgoals)
    assert not torch.allclose(values, lower, atol=1e-3)
    bound = 1.0 / (1.0 - trainer.config.lower.gamma)
    assert values.min() >= -bound and values.max() <= 0.0
    assert values.std() > 0.01  # a function of (s, g), not a constant

    trainer.save(tmp_path)
    again = Trainer(tiny("dipper-random", tmp_path), Store.for_run(tmp_path))
    again.load_state_dict(load_checkpoint(tmp_path / CHECKPOINT))
    np.testing.assert_array_equal(again.reference_values(obs, subgoals).numpy(), values.numpy())
    critic = [p.detach().clone() for p in trainer.lower.critic.parameters()]
    trainer.train_episode()  # the primitive trains (and its normalisers move); V_rand does not
    assert any(not torch.equal(a, b) for a, b in zip(critic, trainer.lower.critic.parameters()))
    np.testing.assert_array_equal(trainer.reference_values(obs, subgoals).numpy(), values.numpy())
    with torch.no_grad():
        assert not torch.equal(trainer.lower.value(obs, subgoals), lower)
    again.store.close()
    trainer.store.close()


def test_evaluation_and_checkpoint_wait_while_a_person_waits_for_a_pair(tmp_path, monkeypatch):
    """An evaluation or checkpoint that falls due while an annotator waits for a pair (``rush``)
    runs after the episode that makes the pair, not before it; and never more than its period
    late, however often people wait."""
    import dataclasses

    import trainer.train as train_module
    from trainer.tasks import TASKS

    monkeypatch.setattr(train_module, "LABEL_POLL_SECONDS", 0.0)
    done: dict[str, list[tuple[int, bool]]] = {"evaluate": [], "save": []}
    for name in done:  # a spy: the real evaluation and checkpoint run, and say at which episode
        real = getattr(Trainer, name)

        def spy(self, *args, _real=real, _name=name, **kwargs):
            done[_name].append((self.episodes, self.rush))
            return _real(self, *args, **kwargs)

        monkeypatch.setattr(Trainer, name, spy)

    def run(folder, on_episode, episodes: int, every: int) -> list[list[tuple[int, bool]]]:
        for calls in done.values():
            calls.clear()
        config = dataclasses.replace(tiny("dipper", folder), teacher="none", pairing="same-start", n_batches=2,
                                     max_pairs_waiting=0, eval_every=every, checkpoint_every=every,
                                     eval_episodes=1, steps=TASKS['maze'].horizon * episodes)
        trainer = train(config, progress=False, on_episode=on_episode)
        assert trainer.episodes == episodes
        return [list(calls) for calls in done.values()]

    web: list[Store] = []
    rushed: list[int] = []

    def ask_after_four(trainer, episode):
        if trainer.episodes == 4:  # an annotator gets a 204: the twin rolled out next makes no pair yet
            web.append(Store.for_run(tmp_path / "asked"))
            assert web[0].want_pairs()
        if trainer.rush:
            rushed.append(trainer.episodes)

    # due at 5, while the annotator waits for the twin of episode 5: done after episode 6, which makes
    # the pair (and the last ones at the end, episode 8); none while someone waits
    assert run(tmp_path / "asked", ask_after_four, 8, 5) == [[(6, False), (8, False)]] * 2
    assert rushed == [5]
    web[0].close()

    def always_waiting(trainer, episode):  # someone waits at the end of every episode from the fourth on
        if trainer.episodes >= 4:
            trainer.rush = True

    # due at 4, 6, 8 while someone waits: each is put off at most 2 episodes (then the last ones)
    assert run(tmp_path / "always", always_waiting, 10, 2) == [[(2, False), (6, True), (10, True), (10, True)]] * 2
