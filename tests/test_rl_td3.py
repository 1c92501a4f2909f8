"""The off-policy learner (`--algorithm=td3`): n-step targets against hand-worked values, the replay (save and
load, rollback, episode cuts), demo relabelling with the base's own action, the tanh residual's execution,
and the trainer with TD3 on the point-mass stand-in: outputs, a save that loads and acts as a PPO one, Ctrl-C
and `--resume` equal to an uninterrupted run, refused config changes and launches, a short learning run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from rl_fixtures import (
    CtrlCAt,
    PointEnvConfig,
    PointVecEnv,
    checkpoint_weights,
    make_point_env,
    make_tiny_base,
    metric_rows,
    td3_config,
    train_config,
    write_point_demos,
)

from lerobot_korr.rl.checkpoint import last_checkpoint, load_training_state, save_training_state
from lerobot_korr.rl.config import TD3Config
from lerobot_korr.rl.replay import TransitionReplay, nstep_returns
from lerobot_korr.rl.trainer import train

# ------------------------------------------------------------------------------------------------------------
# helpers


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_tiny_base(tmp_path_factory.mktemp("td3_base") / "diffusion")


# ------------------------------------------------------------------------------------------------------------
# n-step targets


def test_nstep_returns_against_hand_worked_values():
    gamma = 0.5
    rewards = torch.tensor([[1.0, 2.0, 4.0]] * 6)
    f, t = False, True
    terminal = torch.tensor([[f, f, f], [f, t, f], [f, f, f], [f, f, f], [f, f, t], [t, f, f]])
    ended = torch.tensor([[f, f, f], [f, t, f], [t, f, f], [f, f, f], [f, f, t], [t, f, f]])
    valid = torch.tensor([[t, t, t], [t, t, t], [t, t, t], [t, t, f], [t, t, t], [t, t, t]])
    returns, discount, last = nstep_returns(rewards, terminal, ended, valid, gamma)
    # 0: three steps: 1 + .5*2 + .25*4 = 3, bootstrap gamma^3 at step 2.
    # 1: terminal at step 1: 1 + .5*2 = 2, no bootstrap.
    # 2: truncated (ended, not terminal) at step 0: 1, bootstrap gamma^1 from its x_next.
    # 3: step 2 not written yet: 1 + 1 = 2, bootstrap gamma^2 at step 1.
    # 4: terminal at the window's last step: 3, no bootstrap.
    # 5: terminal at step 0: 1, no bootstrap.
    assert returns.tolist() == [3.0, 2.0, 1.0, 2.0, 3.0, 1.0]
    assert discount.tolist() == [0.125, 0.0, 0.5, 0.25, 0.0, 0.0]
    assert last.tolist() == [2, 1, 0, 1, 2, 0]


def _row(step: int, num_envs: int = 2, terminal=None, ended=None) -> dict[str, torch.Tensor]:
    """Row `step` of a 3-wide state, 1-wide action replay: x = step + env/10, reward = 10 * step + env."""
    env = torch.arange(num_envs, dtype=torch.float32)
    x = (step + env / 10)[:, None].expand(num_envs, 3)
    return {
        "x": x,
        "a_base": x[:, :1] * 0 + step,
        "a_exe": x[:, :1] * 0 - step,
        "reward": 10.0 * step + env,
        "x_next": x + 1,
        "a_base_next": x[:, :1] * 0 + step + 1,
        "terminal": torch.tensor(terminal if terminal is not None else [False] * num_envs),
        "ended": torch.tensor(ended if ended is not None else [False] * num_envs),
    }


def test_replay_windows_follow_each_env_and_stop_at_episode_ends():
    replay = TransitionReplay(5, 2, state_dim=3, action_dim=1, n_step=3, gamma=0.5)
    replay.add(**_row(0))
    replay.add(**_row(1, terminal=[True, False], ended=[True, True]))  # env 0 terminates, env 1 truncates
    replay.add(**_row(2))
    replay.add(**_row(3))
    batch = replay.sample_at(torch.tensor([0, 0, 1, 2, 3]), torch.tensor([0, 1, 1, 0, 1]))
    # env 0 from row 0: rows 0, 1 (terminal): 0 + .5*10; env 1 from row 0: 1 + .5*11, then bootstrap row 1.
    assert batch["reward"].tolist() == [5.0, 6.5, 11.0, 20 + 0.5 * 30, 31.0]
    assert batch["complementary_info"]["discount"].tolist() == [0.0, 0.25, 0.5, 0.25, 0.5]
    assert batch["done"].tolist() == [1.0, 0.0, 0.0, 0.0, 0.0]
    assert batch["truncated"].tolist() == [0.0, 1.0, 1.0, 0.0, 0.0]
    # The bootstrap state is the x_next of the window's last step; the one-step x_next is the start's.
    assert batch["next_state"]["x"][:, 0].tolist() == pytest.approx([2.0, 2.1, 2.1, 4.0, 4.1])
    assert batch["next_state"]["a_base"][:, 0].tolist() == [2.0, 2.0, 2.0, 4.0, 4.0]
    assert batch["complementary_info"]["x_next"][:, 0].tolist() == pytest.approx([1.0, 1.1, 2.1, 3.0, 4.1])
    assert batch["state"]["x"][:, 0].tolist() == pytest.approx([0.0, 0.1, 1.1, 2.0, 3.1])
    assert batch["action"][:, 0].tolist() == [0.0, 0.0, -1.0, -2.0, -3.0]
    # A cut (the envs reset) ends every env's episode at the newest row.
    replay.mark_cut()
    replay.add(**_row(4))
    cut = replay.sample_at(torch.tensor([2, 3]), torch.tensor([1, 1]))
    assert cut["reward"].tolist() == [21 + 0.5 * 31, 31.0]
    assert cut["complementary_info"]["discount"].tolist() == [0.25, 0.5]


def test_replay_ring_overwrites_the_oldest_and_round_trips_through_a_checkpoint(tmp_path):
    replay = TransitionReplay(4, 2, 3, 1, n_step=2, gamma=0.9, generator=torch.Generator().manual_seed(0))
    for step in range(7):
        replay.add(**_row(step))
    assert len(replay) == 8 and replay.total == 7
    oldest = replay.sample_at(torch.tensor([3]), torch.tensor([1]))
    assert oldest["state"]["x"][0, 0].item() == pytest.approx(3.1)
    newest = replay.sample_at(torch.tensor([6]), torch.tensor([0]))
    assert newest["reward"].tolist() == [60.0] and newest["complementary_info"]["discount"].tolist() == [
        pytest.approx(0.9)
    ]
    save_training_state(tmp_path, {"replay": replay.state_dict()}, {})
    state, _ = load_training_state(tmp_path)  # torch.load(weights_only=True)
    copy = TransitionReplay(4, 2, 3, 1, n_step=2, gamma=0.9, generator=torch.Generator().manual_seed(0))
    copy.load_state_dict(state["replay"])
    assert copy.total == replay.total
    for name in replay.storage:
        assert torch.equal(copy.storage[name], replay.storage[name]), name
    a, b = replay.sample(16), copy.sample(16)
    assert torch.equal(a["reward"], b["reward"]) and torch.equal(a["state"]["x"], b["state"]["x"])
    with pytest.raises(ValueError, match="holds 4 rows of 2 envs"):
        TransitionReplay(5, 2, 3, 1, 2, 0.9).load_state_dict(state["replay"])


def test_mixed_batches_flag_their_demo_rows_whichever_source_comes_first():
    """The TD3+BC term finds the demo rows by the replay's flag, not by the mixer's concatenation order."""
    from lerobot.rl.data_sources.data_mixer import OnlineOfflineMixer

    online = TransitionReplay(4, 2, 3, 1, n_step=2, gamma=0.9, generator=torch.Generator().manual_seed(0))
    demos = TransitionReplay(
        4, 1, 3, 1, n_step=2, gamma=0.9, generator=torch.Generator().manual_seed(1), demo=True
    )
    for step in range(3):
        online.add(**_row(step))
        demos.add(**_row(100 + step, num_envs=1))
    for first, second, ratio in ((online, demos, 0.75), (demos, online, 0.25)):
        batch = OnlineOfflineMixer(first, second, online_ratio=ratio).sample(8)  # type: ignore[arg-type]
        flag = batch["complementary_info"]["demo"] > 0
        # Demo rows are the ones whose state came from the demo replay (x >= 100 here).
        assert torch.equal(flag, batch["state"]["x"][:, 0] >= 100), flag
        assert int(flag.sum()) == 2


def test_replay_rollback_restores_overwritten_rows_and_the_cut():
    replay = TransitionReplay(3, 1, 3, 1, n_step=2, gamma=0.9)
    for step in range(3):
        replay.add(**_row(step, num_envs=1))
    before = {k: v.clone() for k, v in replay.storage.items()}
    mark = replay.mark(2)
    replay.mark_cut()
    replay.add(**_row(3, num_envs=1))
    replay.add(**_row(4, num_envs=1))
    replay.rollback(mark)
    assert replay.total == 3
    assert all(torch.equal(replay.storage[k], before[k]) for k in before)


# ------------------------------------------------------------------------------------------------------------
# the tanh residual


def test_tanh_residual_executes_the_same_way_everywhere_and_after_a_reload(tmp_path, base_dir):
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.rollout import observation_to_batch, policy_step

    cfg = KORRConfig(
        device="cpu",
        base_policy_path=str(base_dir),
        residual_squash="tanh",
        actor_last_layer_std=1.0,
        action_scale=0.2,
        obs_lift_dim=16,
        lift_hidden_dims=(32,),
        actor_hidden_size=32,
        critic_hidden_size=32,
    )
    policy = KORRPolicy(cfg)
    obs, _ = PointVecEnv(PointEnvConfig(), 3).reset(seed=0)
    batch = observation_to_batch(obs, "cpu")
    with torch.no_grad():
        policy.actor_mean[-1].weight.mul_(20.0)  # a large head: tanh visibly bounds it
        x = policy.state_vector(batch)
        raw_mean = policy.actor_mean(policy.actor_input(x, torch.zeros(3, policy.action_dim)))
    assert raw_mean.abs().max() > 1.5  # beyond tanh's range: the squash matters

    torch.manual_seed(0)
    policy.reset()
    x, a_base, out, a_exe, env_action = policy_step(policy, batch, deterministic=True)
    expected = a_base + 0.2 * torch.tanh(policy.actor_mean(policy.actor_input(x, a_base)))
    assert torch.allclose(a_exe, expected, atol=1e-5)
    # The rollout's stable A is cached without gradients, this call's is not: a few ulps apart (1 thread).
    assert torch.allclose(out.residual, policy.residual_mean(x, a_base), atol=1e-5)
    assert out.residual.abs().max() <= 1.0

    policy.save_pretrained(tmp_path / "saved")
    assert json.loads((tmp_path / "saved" / "config.json").read_text())["residual_squash"] == "tanh"
    loaded = KORRPolicy.from_pretrained(tmp_path / "saved")
    assert loaded.config.residual_squash == "tanh"
    torch.manual_seed(0)
    loaded.reset()
    action = loaded.select_action(batch)
    assert torch.allclose(action, torch.as_tensor(env_action), atol=1e-5)


def test_residual_squash_is_validated():
    from lerobot_korr.policy.configuration_korr import KORRConfig

    with pytest.raises(ValueError, match="residual_squash must be one of"):
        KORRConfig(base_policy_path="x", residual_squash="sigmoid")


# ------------------------------------------------------------------------------------------------------------
# demos


def test_demo_rewards_must_carry_the_envs_shaping(tmp_path):
    from lerobot_korr.rl.demos import check_demo_reward_shaping
    from lerobot_korr.scripts.collect_demos import COLLECT_RECORD

    root = tmp_path / "demos"
    (root / "meta").mkdir(parents=True)
    # No record (an older collection, another tool's): the sparse reward, which a shaped env refuses.
    check_demo_reward_shaping(root, str(root), 0.0)
    with pytest.raises(ValueError, match=r"has no meta/korr_collect.json .* reward_shaping is 1.0"):
        check_demo_reward_shaping(root, str(root), 1.0)
    (root / COLLECT_RECORD).write_text(json.dumps({"reward_shaping": 1.0}))
    check_demo_reward_shaping(root, str(root), 1.0)
    with pytest.raises(
        ValueError, match=r"collected with reward_shaping=1.0, but the env's reward_shaping is 0.0"
    ):
        check_demo_reward_shaping(root, str(root), 0.0)


def test_demo_relabelling_uses_the_base_action_on_each_demo_observation(tmp_path):
    """With one action per chunk, the base run online over an episode starts a fresh chunk from its real
    observation history at every frame: the relabelling must give exactly those actions."""
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.demos import history_index, load_demo_replay, open_dataset, read_columns

    base = make_tiny_base(tmp_path / "base", n_obs_steps=2, n_action_steps=1)
    policy = KORRPolicy(
        KORRConfig(
            device="cpu",
            base_policy_path=str(base),
            base_noise_scheduler="DDIM",
            base_initial_noise="zero",  # the base is a function of its observation history
            obs_lift_dim=16,
            lift_hidden_dims=(32,),
            actor_hidden_size=32,
            critic_hidden_size=32,
        )
    )
    root = write_point_demos(tmp_path / "demos", episodes=2, failed=1)
    columns = read_columns(open_dataset(str(root)), [*policy.frozen_base.input_keys, "action"], None)
    episode = columns["episode_index"]
    assert history_index(torch.tensor([0, 0, 0, 1, 1]), 2).tolist() == [
        [0, 0],
        [0, 1],
        [1, 2],
        [3, 3],
        [3, 4],
    ]

    online = []
    for e in episode.unique().tolist():
        rows = (episode == e).nonzero().flatten()
        policy.reset()
        for i in rows.tolist():
            frame = {k: columns[k][i : i + 1] for k in policy.frozen_base.input_keys}
            online.append(policy.base_action(frame))
    online = torch.cat(online)

    replay = load_demo_replay(
        policy, [str(root)], None, n_step=3, gamma=0.99, truncation_as_done=False, seed=0
    )
    rows = replay.newest(replay.rows)
    last = torch.ones(len(episode), dtype=torch.bool)
    last[:-1] = episode[1:] != episode[:-1]
    success = columns["next.success"] > 0
    kept = ~last | success  # the failed episode's last frame has no next state: left out
    assert replay.rows == int(kept.sum())
    assert torch.allclose(rows["a_base"], online[kept], atol=1e-5)
    # The demonstrated action, in the space the env executes from: unnormalized, it is the demo's again.
    assert torch.allclose(policy.unnormalize_action(rows["a_exe"]), columns["action"][kept], atol=1e-5)
    assert torch.allclose(rows["a_exe"], policy.normalize_action(columns["action"])[kept], atol=1e-5)
    x = policy.normalized_state(policy.frozen_base.preprocess({k: columns[k] for k in policy.state_keys}))
    assert torch.allclose(rows["x"], x[kept], atol=1e-6)
    # Within an episode the successor is the next frame, with the base's action there.
    nxt = torch.arange(len(episode))[kept] + 1
    inner = ~last[kept]
    assert torch.allclose(rows["x_next"][inner], x[nxt[inner]], atol=1e-6)
    assert torch.allclose(rows["a_base_next"][inner], online[nxt[inner]], atol=1e-5)
    # Successful episodes end in a terminal transition with the reward; the failed one in a cut.
    assert rows["terminal"].sum() == 2 and bool((rows["reward"][rows["terminal"]] == 1).all())
    assert rows["ended"].sum() == 3
    assert torch.equal(rows["dynamics_mask"], (~rows["terminal"]).float())
    # The relabelling leaves the run's random stream alone and is the same every time.
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    again = load_demo_replay(policy, [str(root)], 1, n_step=3, gamma=0.99, truncation_as_done=False, seed=0)
    assert torch.equal(torch.rand(3), expected)
    first = int((episode == episode[0]).sum())
    # (Close, not equal: another batch of frames goes through the base's convolutions.)
    assert again.rows == first
    assert torch.allclose(again.newest(again.rows)["a_base"], rows["a_base"][:first], atol=1e-5)
    # A shaped env refuses these (sparse, unrecorded) rewards before any relabelling.
    with pytest.raises(ValueError, match="has no meta/korr_collect.json"):
        load_demo_replay(
            policy, [str(root)], 1, 3, 0.99, truncation_as_done=False, seed=0, reward_shaping=1.0
        )


# ------------------------------------------------------------------------------------------------------------
# the trainer with TD3


@pytest.fixture(scope="module")
def demos(tmp_path_factory) -> Path:
    return write_point_demos(tmp_path_factory.mktemp("point_demos") / "demos")


@pytest.fixture(scope="module")
def td3_run(tmp_path_factory, base_dir, demos) -> Path:
    tmp = tmp_path_factory.mktemp("td3_run")
    cfg = td3_config(tmp, base_dir, td3={"demo_datasets": [str(demos)]}, keep_last_n_checkpoints=2)
    result = train(cfg, make_env=make_point_env)
    assert result.iterations == 3 and result.env_steps == 96 and not result.interrupted
    return tmp / "run"


def test_td3_run_writes_metrics_checkpoints_and_its_own_state(td3_run):
    rows = metric_rows(td3_run)
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3]
    assert "eval/success_rate" in rows[0] and "eval/success_rate" in rows[3]
    last = rows[-1]
    # 0.5 x 4 envs = 2 updates after every step from the 2nd on (learning_starts: 8 transitions).
    assert last["td3/updates"] == 2 * 23
    # Every 2nd update (the 2nd, 4th, ...) once the first 4 (the critic's warm-up) are done: 5, 7, ..., 45.
    assert last["td3/actor_updates"] == len(range(5, 46, 2))
    assert last["replay/online"] == 96 and last["replay/demos"] > 0
    assert math.isfinite(last["loss/value"]) and math.isfinite(last["loss/policy"])
    assert math.isfinite(last["loss/dynamics"]) and last["dynamics/relative_error"] > 0
    header = (td3_run / "metrics.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["iteration", "env_steps"] and "loss/value" in header
    assert (td3_run / "training_curve.png").read_bytes()[:4] == b"\x89PNG"
    state, meta = load_training_state(last_checkpoint(td3_run) / "training_state")
    assert meta["iteration"] == 3
    assert {
        "td3_critic",
        "td3_critic_target",
        "td3_actor_target",
        "td3_optimizers",
        "replay",
        "demos",
        "rng",
    } <= set(state)
    assert state["replay"]["total"] == 24 and state["demos"]["rows"]["x"].shape[0] > 0
    assert state["td3_critic"]["weights.0"].shape == (4, 58 + 2 * 10, 32)


def test_td3_save_is_a_plain_korr_policy_that_acts_deterministically(td3_run, tmp_path, base_dir):
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.rollout import observation_to_batch

    ppo_cfg = train_config(tmp_path, base_dir, num_iterations=1, eval={"at_start": False, "freq": 0})
    train(ppo_cfg, make_env=make_point_env)
    td3_weights = checkpoint_weights(last_checkpoint(td3_run))
    assert set(td3_weights) == set(checkpoint_weights(last_checkpoint(tmp_path / "run"))), (
        "no critic ensemble"
    )
    policy = KORRPolicy.from_pretrained(last_checkpoint(td3_run) / "pretrained_model")
    assert policy.config.residual_squash == "tanh"
    obs, _ = PointVecEnv(PointEnvConfig(), 2).reset(seed=0)
    batch = observation_to_batch(obs, "cpu")
    torch.manual_seed(0)
    policy.reset()
    with torch.no_grad():
        x, a_base = policy.normalized_inputs(batch)
        expected = policy.unnormalize_action(
            a_base + policy.config.action_scale * torch.tanh(policy.actor_mean(policy.actor_input(x, a_base)))
        )
    torch.manual_seed(0)
    policy.reset()
    assert torch.allclose(policy.select_action(batch), expected, atol=1e-5)


def test_td3_ctrl_c_and_resume_match_an_uninterrupted_run(tmp_path, base_dir, demos):
    td3 = {"demo_datasets": [str(demos)]}
    full = td3_config(tmp_path / "full", base_dir, td3=td3, num_iterations=4, save_freq=10)
    train(full, make_env=make_point_env)

    # Ctrl-C at the 5th step of iteration 3, after updates of that iteration ran: the evaluations at the
    # start and after iteration 2 step the same env 20 times each, the iterations 8 times.
    killed = td3_config(tmp_path / "killed", base_dir, td3=td3, num_iterations=4, save_freq=10)
    result = train(killed, make_env=CtrlCAt(at_step=20 + 8 + 8 + 20 + 5))
    run = tmp_path / "killed" / "run"
    assert result.interrupted and result.iterations == 2 and last_checkpoint(run).name == "000002"
    # The checkpoint is the state at the end of iteration 2: 16 rows, 2 updates after steps 2..16.
    state, _ = load_training_state(last_checkpoint(run) / "training_state")
    assert state["replay"]["total"] == 16 and state["td3_counters"]["updates"] == 2 * 15

    resumed = td3_config(tmp_path / "killed", base_dir, td3=td3, num_iterations=4, save_freq=10, resume=True)
    assert train(resumed, make_env=make_point_env).iterations == 4
    assert metric_rows(run) == metric_rows(tmp_path / "full" / "run")
    w_full, w_resumed = (
        checkpoint_weights(tmp_path / "full" / "run" / "checkpoints" / "last"),
        checkpoint_weights(run / "checkpoints" / "last"),
    )
    assert all(torch.equal(w_full[k], w_resumed[k]) for k in w_full)
    s_full, _ = load_training_state(tmp_path / "full" / "run" / "checkpoints" / "last" / "training_state")
    s_resumed, _ = load_training_state(run / "checkpoints" / "last" / "training_state")
    for key in ("td3_critic", "td3_actor_target"):
        assert all(torch.equal(s_full[key][k], s_resumed[key][k]) for k in s_full[key]), key
    assert all(
        torch.equal(s_full["replay"]["rows"][k], s_resumed["replay"]["rows"][k])
        for k in s_full["replay"]["rows"]
    )


def test_td3_checkpoint_without_the_replay_resumes_by_refilling_it(tmp_path, base_dir, demos):
    td3 = {"demo_datasets": [str(demos)], "checkpoint_replay": False}
    train(td3_config(tmp_path, base_dir, td3=td3, num_iterations=2, save_freq=1), make_env=make_point_env)
    run = tmp_path / "run"
    state, _ = load_training_state(last_checkpoint(run) / "training_state")
    assert "replay" not in state and "demos" not in state
    assert {"td3_critic", "td3_critic_target", "td3_actor_target", "td3_optimizers"} <= set(state)

    # Resumed with the replay kept from now on (a field a resume may switch).
    td3["checkpoint_replay"] = True
    resumed = td3_config(tmp_path, base_dir, td3=td3, num_iterations=4, save_freq=1, resume=True)
    assert train(resumed, make_env=make_point_env).iterations == 4
    rows = metric_rows(run)
    assert [r["iteration"] for r in rows] == [0, 1, 2, 3, 4]
    # Uninterrupted, 0.5 x 4 envs = 2 updates follow every step of an iteration (8 steps). After the
    # resume the replay starts empty: no update until it holds learning_starts = 8 transitions again (a
    # transition is stored once the step after it is known: after step 3), then 2 a step; the demos are
    # back.
    assert rows[2]["td3/updates_this_iteration"] == 16
    assert rows[3]["td3/updates_this_iteration"] == 2 * 6 and rows[3]["replay/online"] == 32
    assert rows[3]["replay/demos"] == rows[2]["replay/demos"] > 0
    assert rows[4]["td3/updates_this_iteration"] == 16
    state, _ = load_training_state(last_checkpoint(run) / "training_state")
    assert state["replay"]["total"] == 16 and state["demos"]["rows"]["x"].shape[0] > 0


def test_td3_resume_refuses_a_changed_config_naming_the_field(td3_run, tmp_path, base_dir, demos):
    run_parent = td3_run.parent
    for overrides, named in (
        ({"td3": {"n_step": 2, "demo_datasets": [str(demos)]}}, r"td3\.n_step \(checkpoint: 3, now: 2\)"),
        ({"td3": {"demo_datasets": []}}, r"td3\.demo_datasets"),
        ({"td3": {"demo_datasets": [str(demos)]}, "algorithm": "ppo"}, r"algorithm \(checkpoint: 'td3'"),
    ):
        td3 = overrides.pop("td3")
        cfg = td3_config(run_parent, base_dir, td3=td3, num_iterations=5, resume=True, **overrides)
        with pytest.raises(ValueError, match="another config.*" + named):
            train(cfg, make_env=make_point_env)


def test_td3_critic_on_the_state_alone_reads_no_base_action(tmp_path, base_dir):
    """ResFiT's critic, Q(x, a_exe): its heads are sized for the state and one action."""
    cfg = td3_config(tmp_path, base_dir, td3={"critic_input": "state"}, num_iterations=1)
    train(cfg, make_env=make_point_env)
    state, _ = load_training_state(last_checkpoint(tmp_path / "run") / "training_state")
    assert state["td3_critic"]["weights.0"].shape == (4, 58 + 10, 32)
    assert state["td3_critic_target"]["weights.0"].shape == (4, 58 + 10, 32)


def test_td3_residual_l2_weight_keeps_the_actor_near_the_base(tmp_path, base_dir):
    """The same run with and without the penalty: with it the residual stays far smaller."""
    sizes = {}
    for weight in (0.0, 1e3):
        td3 = {"residual_l2_weight": weight, "lr_actor": 1e-2}
        cfg = td3_config(tmp_path / str(weight), base_dir, td3=td3, num_iterations=3)
        train(cfg, make_env=make_point_env)
        last = metric_rows(tmp_path / str(weight) / "run")[-1]
        sizes[weight] = last["td3/residual_abs"]
        assert (last["td3/residual_l2"] is None) == (weight == 0)  # NaN is written as null
    assert sizes[0.0] > 0 and sizes[1e3] < 0.5 * sizes[0.0], sizes


def test_td3_bc_weight_pulls_the_residual_toward_the_demonstrated_actions(tmp_path, base_dir, demos):
    """The same run with and without TD3+BC's term: with it the refined action on the demo frames ends
    nearer the demonstrated one."""
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.demos import load_demo_replay

    distance = {}
    for weight in (0.0, 100.0):
        td3 = {"demo_datasets": [str(demos)], "bc_weight": weight, "lr_actor": 1e-2}
        # A bound wide enough for the residual to reach the demos' actions (the tiny base is far off).
        policy = {"action_scale": 1.0}
        cfg = td3_config(tmp_path / str(weight), base_dir, td3=td3, num_iterations=3, policy=policy)
        train(cfg, make_env=make_point_env)
        run = tmp_path / str(weight) / "run"
        last = metric_rows(run)[-1]
        assert (last["td3/bc_loss"] is None) == (weight == 0)  # NaN is written as null
        policy = KORRPolicy.from_pretrained(last_checkpoint(run) / "pretrained_model")
        replay = load_demo_replay(policy, [str(demos)], None, 1, 0.99, False, seed=0)
        rows = replay.newest(replay.rows)
        with torch.no_grad():
            acted = policy.executed_action(rows["a_base"], policy.residual_mean(rows["x"], rows["a_base"]))
        distance[weight] = float((acted - rows["a_exe"]).pow(2).sum(-1).mean())
    assert distance[100.0] < 0.8 * distance[0.0], distance


def test_td3_config_is_checked_field_by_field(tmp_path, base_dir):
    with pytest.raises(ValueError, match=r"td3\.n_step must be >= 1"):
        TD3Config(n_step=0)
    with pytest.raises(ValueError, match=r"td3\.online_ratio must be in \[0, 1\]"):
        TD3Config(online_ratio=1.5)
    with pytest.raises(ValueError, match=r"td3\.target_min_critics \(3\) must be <= td3\.num_critics \(2\)"):
        TD3Config(num_critics=2, target_min_critics=3)
    choices = r"\('state', 'state_base_action'\)"
    with pytest.raises(ValueError, match=rf"td3\.critic_input must be one of {choices}, got 'x'"):
        TD3Config(critic_input="x")
    with pytest.raises(ValueError, match=r"td3\.residual_l2_weight must be >= 0, got -1"):
        TD3Config(residual_l2_weight=-1.0)
    with pytest.raises(ValueError, match=r"td3\.bc_weight=1\.0 clones the demos' actions: it needs"):
        TD3Config(bc_weight=1.0)
    cfg = td3_config(tmp_path, base_dir, policy={"residual_squash": "none"})
    with pytest.raises(ValueError, match="needs --policy.residual_squash=tanh"):
        cfg.validate()
    cfg = train_config(tmp_path, base_dir, algorithm="sac")
    with pytest.raises(ValueError, match=r"algorithm must be one of \('ppo', 'td3'\), got 'sac'"):
        cfg.validate()


def test_td3_is_refused_under_a_launcher_before_anything_is_written(tmp_path, base_dir):
    from lerobot_korr.rl.trainer import Trainer

    class TwoProcesses:
        world_size, rank, is_main = 2, 0, True

        def check_same_config(self, config):
            pass

    cfg = td3_config(tmp_path, base_dir)
    with pytest.raises(ValueError, match=r"--algorithm=td3 runs in one process.*\(torchrun"):
        Trainer(cfg, make_env=make_point_env, dist=TwoProcesses())
    assert not (tmp_path / "run").exists()


def test_td3_non_finite_loss_saves_a_diagnostic_checkpoint(tmp_path, base_dir):
    from lerobot_korr.rl import trainer as trainer_mod
    from lerobot_korr.rl.rollout import NonFiniteError

    def make_policy(cfg, pretrained_dir):
        policy = trainer_mod.default_make_policy(cfg, pretrained_dir)
        policy.dynamics_loss = lambda *args, **kwargs: torch.tensor(float("nan"))
        return policy

    cfg = td3_config(tmp_path, base_dir, eval={"at_start": False})
    with pytest.raises(NonFiniteError, match=r"iteration 1: non-finite loss in update 1"):
        train(cfg, make_policy=make_policy, make_env=make_point_env)
    assert (tmp_path / "run" / "checkpoints" / "000000-nonfinite" / "training_state").is_dir()


# ------------------------------------------------------------------------------------------------------------
# learning


class DenseRewardEnv(PointVecEnv):
    """The point env with a dense reward, -10 x the distance to the goal after the step (no success): a
    signal a short TD3 run can climb."""

    def step(self, actions):
        obs, _, terminated, truncated, info = super().step(actions)
        distance = np.linalg.norm(obs["environment_state"][:, 3:6], axis=1)
        # Rows that just reset report their fresh start; their final observation has the true distance.
        if "final_obs" in info:
            done = terminated | truncated
            final = np.linalg.norm(info["final_obs"]["environment_state"][:, 3:6], axis=1)
            distance = np.where(done, final, distance)
        return obs, -10.0 * distance, terminated, truncated, info


def test_td3_learns_to_correct_the_base_on_a_dense_point_task(tmp_path, base_dir):
    cfg = td3_config(
        tmp_path,
        base_dir,
        td3={
            "utd_ratio": 1.0,
            "batch_size": 64,
            "critic_hidden_size": 64,
            "learning_starts": 80,
            "critic_warmup_updates": 100,
            "lr_actor": 3e-4,
            "lr_critic": 1e-3,
            "exploration_std_start": 0.3,
            "exploration_std_end": 0.3,
            "warmup_noise": 0.5,
            "n_step": 1,
            "gamma": 0.9,
            "replay_capacity": 4000,
        },
        policy={
            "action_scale": 1.0,
            "dynamics": "none",
            "base_noise_scheduler": "DDIM",
            "base_initial_noise": "zero",
        },
        env={"success_tolerance": 0.0},
        eval={"freq": 5, "n_episodes": 8},
        num_envs=8,
        steps_per_iteration=20,
        num_iterations=10,
        save_freq=10,
    )
    train(cfg, make_env=lambda env_cfg, n, w: DenseRewardEnv(env_cfg, n))
    evals = [r["eval/return"] for r in metric_rows(tmp_path / "run") if r.get("eval/return") is not None]
    print("eval returns:", evals)
    assert evals[-1] > evals[0] + 0.3 * abs(evals[0]), evals


def test_relabelled_demo_actions_are_cached_by_what_they_depend_on(tmp_path, monkeypatch):
    """A second load on the same base, sampler, frames and seed reads the cache instead of running the
    base; another seed or another sampler (a DDPM base draws noise) is relabelled afresh."""
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl import demos as demos_module

    base = make_tiny_base(tmp_path / "base", n_obs_steps=2, n_action_steps=1)
    root = write_point_demos(tmp_path / "demos", episodes=2, failed=1)
    cache = tmp_path / "cache"

    def policy(scheduler: str) -> KORRPolicy:
        return KORRPolicy(
            KORRConfig(
                device="cpu",
                base_policy_path=str(base),
                base_noise_scheduler=scheduler,
                obs_lift_dim=16,
                lift_hidden_dims=(32,),
                actor_hidden_size=32,
                critic_hidden_size=32,
            )
        )

    def load(p: KORRPolicy, seed: int) -> torch.Tensor:
        replay = demos_module.load_demo_replay(
            p, [str(root)], None, n_step=3, gamma=0.99, truncation_as_done=False, seed=seed, cache_dir=cache
        )
        return replay.newest(replay.rows)["a_base"]

    calls = []
    original = KORRPolicy.fresh_chunk_actions

    def counted(self, history):
        calls.append(len(next(iter(history.values()))))
        return original(self, history)

    monkeypatch.setattr(KORRPolicy, "fresh_chunk_actions", counted)
    ddpm = policy("DDPM")
    first = load(ddpm, seed=0)
    assert calls and len(list(cache.glob("*.safetensors"))) == 1
    calls.clear()
    again = load(policy("DDPM"), seed=0)  # a fresh policy object on the same base: a cache hit
    assert calls == [] and torch.equal(again, first)
    other_seed = load(ddpm, seed=1)
    assert calls and not torch.allclose(other_seed, first)  # DDPM's noise differs with the seed
    calls.clear()
    load(policy("DDIM"), seed=0)
    assert calls and len(list(cache.glob("*.safetensors"))) == 3
    assert not list(cache.glob("*.tmp"))


def test_a_demo_dataset_that_does_not_fit_the_base_is_refused_by_name(tmp_path, base_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.demos import load_demo_replay

    features = {
        "observation.state": {"dtype": "float32", "shape": (12,), "names": None},
        "observation.environment_state": {"dtype": "float32", "shape": (42,), "names": None},
        "action": {"dtype": "float32", "shape": (10,), "names": None},
    }
    dataset = LeRobotDataset.create(
        repo_id="local/narrow", fps=10, features=features, root=tmp_path / "narrow", use_videos=False
    )
    for _ in range(3):
        dataset.add_frame({k: np.zeros(v["shape"], np.float32) for k, v in features.items()} | {"task": "x"})
    dataset.save_episode()
    dataset.finalize()
    policy = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_dir), obs_lift_dim=16))
    with pytest.raises(ValueError, match=r"narrow does not fit the base: .*observation.state"):
        load_demo_replay(policy, [str(tmp_path / "narrow")], None, 3, 0.99, False, seed=0)


def test_demo_actions_are_stored_as_what_the_env_would_execute(tmp_path, base_dir):
    """A base whose post-processor alone moves its actions (the learning tests' broken base): the demos'
    a_exe must map back to the demonstrated actions through the post-processor, as online a_exe do."""
    from rl_fixtures import shift_base_actions

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.rl.demos import load_demo_replay, open_dataset, read_columns

    broken = shift_base_actions(base_dir, tmp_path / "broken", [0.0, 0.2, 0.0])
    policy = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(broken), obs_lift_dim=16))
    root = write_point_demos(tmp_path / "demos", episodes=2, failed=0)
    replay = load_demo_replay(
        policy, [str(root)], None, n_step=3, gamma=0.99, truncation_as_done=False, seed=0
    )
    actions = read_columns(open_dataset(str(root)), ["action"], None)["action"]
    a_exe = replay.newest(replay.rows)["a_exe"]
    assert torch.allclose(policy.unnormalize_action(a_exe), actions, atol=1e-5)
    assert not torch.allclose(policy.normalize_action(actions), a_exe, atol=1e-3)
