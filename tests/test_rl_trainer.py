"""The training loop on a fast stand-in env (`rl_fixtures.PointVecEnv`) with a real `korr` policy around a
tiny random diffusion base: outputs, resume, Ctrl-C, bad input, non-finite values, reproducibility."""

import errno
import json
import logging
import math
import os
import shutil
import signal
from pathlib import Path

import pytest
import torch
from rl_fixtures import (
    CtrlCAt,
    PointVecEnv,
    checkpoint_weights,
    make_point_env,
    make_tiny_base,
    metric_rows,
    train_config,
)

from lerobot_korr.rl import trainer as trainer_mod
from lerobot_korr.rl.checkpoint import CheckpointError, last_checkpoint, load_training_state, lock_run_dir
from lerobot_korr.rl.features import FeatureMismatchError
from lerobot_korr.rl.rollout import NonFiniteError
from lerobot_korr.rl.trainer import train


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_tiny_base(tmp_path_factory.mktemp("base") / "diffusion")


def test_run_writes_checkpoints_metrics_curve_and_best(tmp_path, base_dir):
    cfg = train_config(tmp_path, base_dir, keep_last_n_checkpoints=2)
    result = train(cfg, make_env=make_point_env)
    run = tmp_path / "run"
    assert result.iterations == 3 and result.env_steps == 3 * 4 * 8 and not result.interrupted
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == ["000002", "000003", "last"]
    assert last_checkpoint(run) == (run / "checkpoints" / "000003").resolve()
    ckpt = run / "checkpoints" / "000003"
    for name in ("config.json", "model.safetensors", "train_config.json", "policy_preprocessor.json"):
        assert (ckpt / "pretrained_model" / name).is_file(), name
    state, meta = load_training_state(ckpt / "training_state")
    assert meta["iteration"] == 3 and meta["env_steps"] == 96
    assert set(state) == {"actor_optimizer", "critic_optimizer", "reward_normalizer", "rng"}
    assert state["actor_optimizer"]["state"], "the actor optimizer has moments after 3 updates"
    # Metrics: the start evaluation (iteration 0, the base policy) and one row per iteration.
    rows = metric_rows(run)
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    assert (
        "eval/success_rate" in rows[0] and "eval/success_rate" in rows[2] and "eval/success_rate" in rows[3]
    )
    assert all(math.isfinite(r["loss/value"]) for r in rows[1:])
    raw = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert all(r["memory/trainer_rss_mb"] > 10 and r["memory/workers_rss_mb"] >= 0 for r in raw[1:])
    csv_lines = (run / "metrics.csv").read_text().splitlines()
    assert csv_lines[0].startswith("iteration,env_steps,") and len(csv_lines) == 5
    assert (run / "training_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((run / "best" / "eval_info.json").read_text())["iteration"] in (0, 2, 3)
    assert (run / "best" / "pretrained_model" / "model.safetensors").is_file()


def test_policy_from_checkpoint_loads_and_acts(tmp_path, base_dir):
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.rollout import observation_to_batch

    train(train_config(tmp_path, base_dir, num_iterations=1), make_env=make_point_env)
    policy = KORRPolicy.from_pretrained(tmp_path / "run" / "checkpoints" / "last" / "pretrained_model")
    obs, _ = PointVecEnv(train_config(tmp_path, base_dir).env, 2).reset(seed=0)
    action = policy.select_action(observation_to_batch(obs, "cpu"))
    assert action.shape == (2, 10) and torch.isfinite(action).all()


def test_same_seed_same_iterations(tmp_path, base_dir):
    train(train_config(tmp_path / "a", base_dir, num_iterations=2), make_env=make_point_env)
    train(train_config(tmp_path / "b", base_dir, num_iterations=2), make_env=make_point_env)
    assert metric_rows(tmp_path / "a" / "run") == metric_rows(tmp_path / "b" / "run")
    wa, wb = (
        checkpoint_weights(tmp_path / "a" / "run" / "checkpoints" / "last"),
        checkpoint_weights(tmp_path / "b" / "run" / "checkpoints" / "last"),
    )
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    other = train_config(tmp_path / "c", base_dir, num_iterations=2, seed=8)
    train(other, make_env=make_point_env)
    assert metric_rows(tmp_path / "c" / "run") != metric_rows(tmp_path / "a" / "run")


def test_ctrl_c_saves_and_resumed_run_matches_uninterrupted(tmp_path, base_dir):
    full = train_config(tmp_path / "full", base_dir, num_iterations=4, save_freq=10)
    train(full, make_env=make_point_env)

    # Ctrl-C in the middle of iteration 3's rollout (the start eval takes 20 steps, iterations 8 each).
    killed = train_config(tmp_path / "killed", base_dir, num_iterations=4, save_freq=10)
    handler_before = signal.getsignal(signal.SIGINT)
    result = train(killed, make_env=CtrlCAt(at_step=20 + 2 * 8 + 3))
    run = tmp_path / "killed" / "run"
    assert result.interrupted and result.iterations == 2
    assert last_checkpoint(run).name == "000002"
    assert signal.getsignal(signal.SIGINT) is handler_before  # the caller's handler is restored

    resumed = train_config(tmp_path / "killed", base_dir, num_iterations=4, save_freq=10, resume=True)
    result = train(resumed, make_env=make_point_env)
    assert result.iterations == 4 and not result.interrupted
    assert metric_rows(run) == metric_rows(tmp_path / "full" / "run")
    w_full = checkpoint_weights(tmp_path / "full" / "run" / "checkpoints" / "last")
    w_resumed = checkpoint_weights(run / "checkpoints" / "last")
    assert w_full.keys() == w_resumed.keys() and all(torch.equal(w_full[k], w_resumed[k]) for k in w_full)


def test_stop_between_iterations_checkpoints_that_iteration(tmp_path, base_dir):
    def stop_after_first(trainer, row):
        trainer.stop.requested = True

    cfg = train_config(tmp_path, base_dir, num_iterations=5, save_freq=10)
    result = train(cfg, make_env=make_point_env, on_iteration_end=stop_after_first)
    assert result.interrupted and result.iterations == 1
    # A stop requested between iterations saves that iteration even off the save_freq grid.
    assert last_checkpoint(tmp_path / "run").name == "000001"


def _files(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def test_resume_refuses_another_config_and_loses_nothing(tmp_path, base_dir):
    train(train_config(tmp_path, base_dir, num_iterations=1), make_env=make_point_env)
    run = tmp_path / "run"
    before = _files(run)
    for overrides, named in (
        ({"policy": {"obs_lift_dim": 32}}, r"policy\.obs_lift_dim \(checkpoint: 16, now: 32\)"),
        ({"num_envs": 8}, r"num_envs \(checkpoint: 4, now: 8\)"),
        ({"ppo": {"clip_coef": 0.1}}, r"ppo\.clip_coef \(checkpoint: 0\.2, now: 0\.1\)"),
        ({"policy": {"action_scale": 0.5}}, r"policy\.action_scale \(checkpoint: 0\.1, now: 0\.5\)"),
        ({"seed": 8}, r"seed \(checkpoint: 7, now: 8\)"),
    ):
        changed = train_config(tmp_path, base_dir, num_iterations=2, resume=True, **overrides)
        with pytest.raises(ValueError, match="another config.*" + named + ".*Only these may change"):
            train(changed, make_env=make_point_env)
        assert _files(run) == before, f"a refused resume ({overrides}) changed the run directory"
    # Run-control fields (a longer run, checkpoint spacing, threads) may change.
    ok = train_config(tmp_path, base_dir, num_iterations=2, resume=True, save_freq=5, torch_num_threads=1)
    assert train(ok, make_env=make_point_env).iterations == 2


def test_resume_while_the_run_is_still_training_is_refused(tmp_path, base_dir):
    train(train_config(tmp_path, base_dir, num_iterations=1), make_env=make_point_env)
    run = tmp_path / "run"
    before = _files(run)
    running = lock_run_dir(run)  # what the first trainer holds while it trains
    try:
        with pytest.raises(CheckpointError, match="in use by another trainer"):
            train(train_config(tmp_path, base_dir, num_iterations=2, resume=True), make_env=make_point_env)
        assert _files(run) == before
    finally:
        running.close()
    assert (
        train(
            train_config(tmp_path, base_dir, num_iterations=2, resume=True), make_env=make_point_env
        ).iterations
        == 2
    )


def test_resume_without_checkpoint_and_existing_dir_without_resume(tmp_path, base_dir):
    with pytest.raises(CheckpointError, match="no checkpoint"):
        train(train_config(tmp_path, base_dir, resume=True), make_env=make_point_env)
    train(train_config(tmp_path, base_dir, num_iterations=1), make_env=make_point_env)
    with pytest.raises(FileExistsError, match="already exists"):
        train(train_config(tmp_path, base_dir, num_iterations=1), make_env=make_point_env)


def test_feature_mismatch_is_refused_before_any_env_is_built(tmp_path, base_dir):
    calls = []

    def make_env(*args):
        calls.append(args)
        return make_point_env(*args)

    cfg = train_config(tmp_path, base_dir, env={"state_dim": 18})
    with pytest.raises(FeatureMismatchError) as info:
        train(cfg, make_env=make_env)
    message = str(info.value)
    assert "observation.state" in message and "(18,)" in message and "(16,)" in message
    assert calls == []


def test_env_whose_spaces_disagree_with_its_config_is_refused(tmp_path, base_dir):
    def lying_env(env_cfg, num_envs, num_workers):
        from dataclasses import replace

        return PointVecEnv(replace(env_cfg, state_dim=12), num_envs)

    with pytest.raises((FeatureMismatchError, ValueError), match="observation.state"):
        train(train_config(tmp_path, base_dir), make_env=lying_env)


def test_nan_observation_stops_with_the_iteration_and_a_checkpoint(tmp_path, base_dir):
    cfg = train_config(tmp_path, base_dir, env={"nan_after_steps": 12}, eval={"at_start": False})
    with pytest.raises(
        NonFiniteError, match=r"iteration 2.*observation 'observation.environment_state'"
    ) as info:
        train(cfg, make_env=make_point_env)
    saved = tmp_path / "run" / "checkpoints" / "000001-nonfinite"
    assert str(saved) in str(info.value)
    assert (saved / "pretrained_model" / "model.safetensors").is_file()
    assert last_checkpoint(tmp_path / "run").name == "000001"  # the regular checkpoint stays the resume point


def test_nan_loss_stops_with_the_iteration_and_a_checkpoint(tmp_path, base_dir):
    def make_policy(cfg, pretrained_dir):
        policy = trainer_mod.default_make_policy(cfg, pretrained_dir)
        policy.dynamics_loss = lambda *args, **kwargs: torch.tensor(float("nan"))
        return policy

    cfg = train_config(tmp_path, base_dir, eval={"at_start": False})
    with pytest.raises(NonFiniteError, match=r"iteration 1: non-finite loss in epoch 0") as info:
        train(cfg, make_policy=make_policy, make_env=make_point_env)
    saved = tmp_path / "run" / "checkpoints" / "000000-nonfinite"
    assert str(saved) in str(info.value)
    weights = checkpoint_weights(saved)
    assert all(torch.isfinite(v).all() for v in weights.values()), "no NaN step was taken"


def test_disk_full_during_a_checkpoint_keeps_the_previous_one(tmp_path, base_dir, monkeypatch):
    real_save = trainer_mod.save_training_state
    calls = {"n": 0}

    def flaky_save(directory, state, meta):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(errno.ENOSPC, "No space left on device")
        return real_save(directory, state, meta)

    monkeypatch.setattr(trainer_mod, "save_training_state", flaky_save)
    cfg = train_config(tmp_path, base_dir, eval={"at_start": False})
    with pytest.raises(CheckpointError, match="No space left on device"):
        train(cfg, make_env=make_point_env)
    checkpoints = tmp_path / "run" / "checkpoints"
    assert sorted(os.listdir(checkpoints)) == ["000001", "last"]  # no half-written 000002, no temp dirs
    _, meta = load_training_state(checkpoints / "last" / "training_state")
    assert meta["iteration"] == 1


def test_unwritable_output_dir_is_a_clear_error(tmp_path, base_dir):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    cfg = train_config(tmp_path, base_dir)
    cfg.output_dir = blocker / "run"
    with pytest.raises(CheckpointError, match="not writable"):
        train(cfg, make_env=make_point_env)


def test_detach_switch_stops_rl_gradients_reaching_the_dynamics(tmp_path, base_dir):
    """With the dynamics loss weighted 0, only RL gradients could move the Koopman model."""

    def run(detach: bool, name: str) -> dict[str, torch.Tensor]:
        cfg = train_config(
            tmp_path / name,
            base_dir,
            num_iterations=1,
            policy={"detach_dynamics_from_rl": detach, "actor_last_layer_std": 0.1},
            ppo={"dynamics_coef": 0.0},
            eval={"at_start": False},
        )
        train(cfg, make_env=make_point_env)
        return checkpoint_weights(tmp_path / name / "run" / "checkpoints" / "last")

    initial = train_config(tmp_path / "init", base_dir, policy={"actor_last_layer_std": 0.1})
    initial.validate()
    torch.manual_seed(initial.seed)  # as the trainer does before building the policy
    fresh = trainer_mod.default_make_policy(initial, None)
    dyn_keys = [k for k in fresh.state_dict() if k.startswith("dynamics.")]
    assert dyn_keys
    start = {k: v.clone() for k, v in fresh.state_dict().items()}
    detached, attached = run(True, "detached"), run(False, "attached")
    assert all(torch.equal(detached[k], start[k]) for k in dyn_keys)
    assert any(not torch.equal(attached[k], start[k]) for k in dyn_keys)


@pytest.mark.parametrize("dynamics", ["none", "mlp", "koopman"])
def test_other_variants_train(tmp_path, base_dir, dynamics):
    cfg = train_config(tmp_path, base_dir, num_iterations=1, policy={"dynamics": dynamics})
    result = train(cfg, make_env=make_point_env)
    rows = metric_rows(tmp_path / "run")
    assert result.iterations == 1
    if dynamics == "none":
        assert rows[-1]["loss/dynamics"] == 0.0
    else:
        assert rows[-1]["loss/dynamics"] > 0.0
    # Only a Koopman model has an A whose spectral radius is logged; the CSV carries the column.
    radius = rows[-1].get("dynamics/spectral_radius_a")
    assert (radius is not None and radius > 0) == (dynamics == "koopman")
    # A model that learns has a scale-free one-step error; ResiP has none.
    relative = rows[-1].get("dynamics/relative_error")
    assert (relative is not None and math.isfinite(relative) and relative > 0) == (dynamics != "none")
    header = (tmp_path / "run" / "metrics.csv").read_text().splitlines()[0].split(",")
    assert "dynamics/spectral_radius_a" in header


def test_evaluation_with_disturbances_and_separate_eval_envs(tmp_path, base_dir):
    built = []

    def make_env(env_cfg, num_envs, num_workers):
        built.append((env_cfg.disturbance, num_envs))
        return make_point_env(env_cfg, num_envs, num_workers)

    cfg = train_config(
        tmp_path, base_dir, num_iterations=1, eval={"with_disturbance": True, "n_episodes": 5, "num_envs": 3}
    )
    train(cfg, make_env=make_env)
    assert sorted(built) == [(False, 3), (False, 4), (True, 3)]
    row = metric_rows(tmp_path / "run")[-1]
    assert row["eval/episodes"] == 5 and row["eval_disturbed/episodes"] == 5


def test_wandb_logging_the_lerobot_way(tmp_path, base_dir, monkeypatch):
    monkeypatch.setenv("WANDB_MODE", "disabled")
    cfg = train_config(tmp_path, base_dir, num_iterations=1)
    cfg.wandb.enable, cfg.wandb.project, cfg.wandb.mode = True, "korr-tests", "disabled"
    assert train(cfg, make_env=make_point_env).iterations == 1


def test_resume_after_moving_the_run_and_its_base_together(tmp_path, base_dir):
    # A committed run and the base beside it, cloned elsewhere: the train config's absolute base path
    # is stale there, the policy's relative one is not.
    shutil.copytree(base_dir, tmp_path / "a" / "base")
    train(train_config(tmp_path / "a", tmp_path / "a" / "base", num_iterations=1), make_env=make_point_env)
    shutil.move(tmp_path / "a", tmp_path / "b")
    moved = train_config(tmp_path / "b", tmp_path / "b" / "base", num_iterations=2, resume=True)
    assert train(moved, make_env=make_point_env).iterations == 2
    # Another base at the new place is still refused.
    shutil.copytree(base_dir, tmp_path / "other")
    other = train_config(tmp_path / "b", tmp_path / "other", num_iterations=3, resume=True)
    with pytest.raises(ValueError, match=r"policy\.base_policy_path"):
        train(other, make_env=make_point_env)


def test_policy_path_starts_a_new_run_from_a_saves_weights(tmp_path, base_dir, monkeypatch, caplog):
    # `lerobot-korr-train --policy.path=<korr save>`, as `lerobot-train --policy.path=` fine-tunes a save:
    # the save's config (CLI flags over it) and its weights, the base found relative to the save.
    import sys

    from safetensors.torch import load_file

    shutil.copytree(base_dir, tmp_path / "a" / "base")
    train(train_config(tmp_path / "a", tmp_path / "a" / "base", num_iterations=1), make_env=make_point_env)
    shutil.move(tmp_path / "a", tmp_path / "moved")
    save = tmp_path / "moved" / "run" / "checkpoints" / "last" / "pretrained_model"
    saved = load_file(save / "model.safetensors")

    cfg = train_config(tmp_path / "b", base_dir, num_iterations=1)
    cfg.policy = None
    argv = ["lerobot-korr-train", f"--policy.path={save}", "--policy.state_clip=9.0"]
    monkeypatch.setattr(sys, "argv", argv)
    started = []

    def make_policy(cfg, pretrained_dir):
        policy = trainer_mod.default_make_policy(cfg, pretrained_dir)
        started.append((pretrained_dir, {k: v.clone() for k, v in policy.state_dict().items()}))
        return policy

    assert train(cfg, make_policy=make_policy, make_env=make_point_env).iterations == 1
    assert cfg.policy.state_clip == 9.0 and cfg.policy.obs_lift_dim == 16  # the flag over the save's config
    assert cfg.policy.base_policy_path == str((tmp_path / "moved" / "base").resolve())
    (pretrained_dir, weights) = started[0]
    assert Path(pretrained_dir) == save
    assert all(torch.equal(weights[k], saved[k]) for k in saved)
    # The run's own saves then refine on from there, and it resumes like any run.
    resumed = train_config(tmp_path / "b", base_dir, num_iterations=2, resume=True)
    resumed.policy = None
    assert train(resumed, make_env=make_point_env).iterations == 2
    # A base named beside --policy.path is relative to the working directory, as every CLI path is.
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [*argv, "--policy.base_policy_path=moved/base"])
    named = train_config(tmp_path / "c", base_dir)
    named.policy = None
    named.validate()
    assert named.policy.base_policy_path == str((tmp_path / "moved" / "base").resolve())
    # A policy read from a config file's `policy:` section gives way to the save's, and the user is told.
    from_file = train_config(tmp_path / "d", base_dir)
    assert from_file.policy is not None and from_file.policy.state_clip != 9.0
    with caplog.at_level(logging.WARNING, logger="lerobot_korr.rl.config"):
        from_file.validate()
    assert from_file.policy.state_clip == 9.0
    assert "replaces the config file's policy section (korr policy)" in caplog.text
