"""GET /api/stats: store counts, and training figures from the trainer's status.json."""

import json

import pytest

from trainer.status import STATUS_FIELDS, STATUS_FILE, read_status, write_status

ZERO_TRAINING = {"env_steps": 0, "episodes": 0, "sac_updates": 0, "dpo_updates": 0, "success_rate": 0.0,
                 "status_updated_at": None,
                 "label_budget": 0, "pairs_answered_twice": 0, "agreement_alpha": None}


def test_empty_run(client):
    assert client.get("/api/stats").json() == {
        "segments": 0, "pairs": 0, "pairs_ready": 0, "pairs_leased": 0, "pairs_retired": 0, "labels": 0,
        **ZERO_TRAINING}


def test_counts_follow_the_store(client, seed, store):
    _, pair_ids = seed(3)
    store.add_label(pair_ids[0], "scripted-teacher", "left")
    store.add_label(pair_ids[0], "alice", "right")
    client.get("/api/pairs/next", params={"annotator": "bob"})  # leases pair 2, the oldest unlabelled
    stats = client.get("/api/stats").json()
    assert {k: stats[k] for k in ("segments", "pairs", "pairs_ready", "pairs_leased", "labels")} == {
        "segments": 6, "pairs": 3, "pairs_ready": 2, "pairs_leased": 1, "labels": 2}


def test_training_figures_come_from_status_json(client, settings):
    write_status(settings.run_dir, env_steps=12000, episodes=240, sac_updates=9000, dpo_updates=31, success_rate=0.25)
    stats = client.get("/api/stats").json()
    assert {k: stats[k] for k in ("env_steps", "episodes", "sac_updates", "dpo_updates", "success_rate")} == {
        "env_steps": 12000, "episodes": 240, "sac_updates": 9000, "dpo_updates": 31, "success_rate": 0.25}
    assert stats["status_updated_at"].startswith("20")
    write_status(settings.run_dir, env_steps=13000)  # figures not given are written as 0
    assert client.get("/api/stats").json()["env_steps"] == 13000
    assert client.get("/api/stats").json()["dpo_updates"] == 0


@pytest.mark.parametrize("content", ["{not json", "[1, 2]", '{"env_steps": "many", "dpo_updates": 4}', ""])
def test_unusable_status_file_reads_as_zeros(client, settings, content):
    (settings.run_dir / STATUS_FILE).write_text(content)
    stats = client.get("/api/stats").json()
    assert stats["env_steps"] == 0 and stats["success_rate"] == 0.0
    assert stats["dpo_updates"] == (4 if "dpo_updates" in content else 0)  # the usable figures still count


def test_write_status_is_atomic_and_checked(tmp_path):
    path = write_status(tmp_path, env_steps=5, success_rate=1)
    assert path == tmp_path / STATUS_FILE
    assert json.loads(path.read_text())["success_rate"] == 1.0
    assert set(json.loads(path.read_text())) == {*STATUS_FIELDS, "updated_at"}
    before = path.read_bytes()
    for bad in ({"env_step": 1}, {"env_steps": 1.5}, {"success_rate": float("nan")}, {"dpo_updates": "3"},
                {"sac_updates": True}):
        with pytest.raises(ValueError):
            write_status(tmp_path, **bad)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == [STATUS_FILE]  # no temporary files left behind
    assert read_status(tmp_path)["env_steps"] == 5
