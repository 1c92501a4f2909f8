"""experiments/kl_sources.py: a checkpoint's next update split into the KL its head and its input cause."""

import json

import pytest
from experiment_modules import load_experiment
from rl_fixtures import make_point_env, make_tiny_base, train_config

from lerobot_korr.rl.checkpoint import last_checkpoint
from lerobot_korr.rl.trainer import train


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return make_tiny_base(tmp_path_factory.mktemp("base") / "diffusion")


def _checkpoint(tmp_path, base_dir, dynamics):
    """Iteration 2 of a 3-iteration run (the last one has no update after it)."""
    cfg = train_config(tmp_path, base_dir, policy={"dynamics": dynamics}, eval={"freq": 0})
    train(cfg, make_env=make_point_env)
    return tmp_path / "run" / "checkpoints" / "000002"


def test_koopman_modes_separate_the_head_from_the_input(tmp_path, base_dir):
    ckpt = _checkpoint(tmp_path, base_dir, "koopman")
    before = sorted(p.name for p in ckpt.parent.iterdir())
    record = load_experiment("kl_sources").kl_sources(ckpt, epochs=3, make_env=make_point_env)
    assert record["iteration"] == 2 and record["rollout_rows"] == 4 * 8
    assert set(record["modes"]) == {"as_trained", "no_dynamics_loss", "detached", "frozen_dynamics"}
    for rows in record["modes"].values():
        assert [r["epoch"] for r in rows] == [1, 2, 3]
    frozen = record["modes"]["frozen_dynamics"]
    # Neither loss reaches g, A, B: the input is the rollout's, so every shift is the head's.
    assert all(r["input_relative_change"] == 0 and r["from_input"] == 0 for r in frozen)
    assert frozen[-1]["from_head"] > 0
    trained = record["modes"]["as_trained"][-1]
    assert trained["input_relative_change"] > 0
    assert trained["input_change_from_lift"] > 0 and trained["input_change_from_operator"] > 0
    # Only the Koopman loss moves the dynamics when detached: its loss falls from where the run left it.
    detached = record["modes"]["detached"]
    assert detached[-1]["dynamics_loss"] < detached[0]["dynamics_loss"]
    # The run's own checkpoints are read, never written.
    assert sorted(p.name for p in ckpt.parent.iterdir()) == before


def test_resip_runs_only_its_own_mode_and_main_writes_the_record(tmp_path, base_dir):
    ckpt = _checkpoint(tmp_path, base_dir, "none")
    kl = load_experiment("kl_sources")
    out = tmp_path / "kl.json"
    original = kl.kl_sources
    kl.kl_sources = lambda c, e: original(c, e, make_env=make_point_env)
    assert kl.main([f"--checkpoint={ckpt}", "--epochs=2", f"--output={out}"]) == 0
    record = json.loads(out.read_text())
    assert list(record["modes"]) == ["as_trained"]
    assert all(r["input_relative_change"] == 0 for r in record["modes"]["as_trained"])


def test_the_last_checkpoint_is_refused(tmp_path, base_dir):
    _checkpoint(tmp_path, base_dir, "koopman")
    with pytest.raises(ValueError, match="last iteration"):
        load_experiment("kl_sources").kl_sources(
            last_checkpoint(tmp_path / "run"), epochs=1, make_env=make_point_env
        )


def test_a_folder_without_training_state_is_refused(tmp_path):
    with pytest.raises(SystemExit):
        load_experiment("kl_sources").main([f"--checkpoint={tmp_path}", f"--output={tmp_path / 'o.json'}"])


def test_a_train_config_gives_the_runs_first_update(tmp_path, base_dir):
    cfg = train_config(tmp_path, base_dir, policy={"dynamics": "koopman"}, eval={"freq": 0})
    cfg.validate()
    cfg.save(tmp_path / "train_config.json")
    record = load_experiment("kl_sources").kl_sources(
        tmp_path / "train_config.json", epochs=1, make_env=make_point_env
    )
    assert record["iteration"] == 0 and set(record["modes"]) >= {"as_trained", "frozen_dynamics"}
    assert not (tmp_path / "run").exists(), "the config's own output_dir is never created"
