"""Unit tests of the `korr` policy: base reproduction, chunk queues, the PPO API, dynamics, save/load."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from policy_fixtures import (
    ACTION_DIM,
    ENV_STATE_DIM,
    STATE_DIM,
    make_act_base,
    make_diffusion_base,
    random_observation,
)

from lerobot_korr.policy.configuration_korr import KORRConfig
from lerobot_korr.policy.modeling_korr import KORRActionValue, KORRPolicy

STATE_VECTOR_DIM = STATE_DIM + ENV_STATE_DIM


@pytest.fixture(scope="session")
def base_dir(tmp_path_factory) -> Path:
    return make_diffusion_base(tmp_path_factory.mktemp("tiny_dp"))


@pytest.fixture(scope="session")
def base_dir_two_obs(tmp_path_factory) -> Path:
    return make_diffusion_base(tmp_path_factory.mktemp("tiny_dp_obs2"), n_obs_steps=2, seed=1)


def make_korr(base: Path, **overrides) -> KORRPolicy:
    overrides.setdefault("device", "cpu")
    return KORRPolicy(KORRConfig(base_policy_path=str(base), **overrides))


def load_base_alone(base: Path):
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    cfg = PreTrainedConfig.from_pretrained(base)
    cfg.device = "cpu"
    policy = get_policy_class(cfg.type).from_pretrained(base, config=cfg)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(base))
    return policy, pre, post


def perturb_residual(policy: KORRPolicy, seed: int = 0, std: float = 0.3) -> None:
    """Give the zero-initialized actor head non-zero weights so the residual actually acts."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for module in policy.actor_mean:
            if isinstance(module, torch.nn.Linear):
                module.weight.copy_(torch.randn(module.weight.shape, generator=generator) * std)


def test_state_is_clipped_against_degenerate_base_stats(base_dir):
    korr = make_korr(base_dir, state_clip=3.0)
    obs = random_observation(4)
    inside = korr.state_vector(obs)
    far = {k: v * 1e4 for k, v in obs.items()}  # far outside the base's data range
    x = korr.state_vector(far)
    assert x.abs().max() <= 3.0 and (x.abs() == 3.0).any()
    normalized = korr.base_preprocessor(dict(obs))
    unclipped = torch.cat([normalized[k] for k in korr.state_keys], dim=-1)
    assert torch.equal(inside, unclipped.clamp(-3.0, 3.0))


@pytest.mark.parametrize("dynamics", ["koopman", "none", "mlp"])
def test_zero_initialized_residual_reproduces_base_actions_exactly(base_dir, dynamics):
    korr = make_korr(base_dir, dynamics=dynamics)
    base, pre, post = load_base_alone(base_dir)
    korr.reset()
    base.reset()
    # 20 steps cross two chunk boundaries (n_action_steps=8).
    for step in range(20):
        obs = random_observation(4, seed=step)
        torch.manual_seed(100 + step)
        ours = korr.select_action(obs)
        torch.manual_seed(100 + step)
        theirs = post(base.select_action(pre(obs)))
        assert torch.equal(ours, theirs), f"step {step}: max diff {(ours - theirs).abs().max()}"


def test_zero_residual_reproduces_base_with_observation_history(base_dir_two_obs):
    korr = make_korr(base_dir_two_obs)
    base, pre, post = load_base_alone(base_dir_two_obs)
    assert korr.n_obs_steps == 2
    for step in range(12):
        obs = random_observation(2, seed=step)
        torch.manual_seed(step)
        ours = korr.select_action(obs)
        torch.manual_seed(step)
        theirs = post(base.select_action(pre(obs)))
        assert torch.equal(ours, theirs), f"step {step}"


def test_act_base_is_supported(tmp_path):
    act_dir = make_act_base(tmp_path / "act")
    korr = make_korr(act_dir)
    base, pre, post = load_base_alone(act_dir)
    for step in range(10):
        obs = random_observation(2, seed=step)
        assert torch.allclose(korr.select_action(obs), post(base.select_action(pre(obs))), atol=1e-6)


def test_per_env_queues_refill_only_reset_sub_envs(base_dir):
    korr = make_korr(base_dir)
    calls: list[int] = []
    original = korr.base.predict_action_chunk

    def spy(batch, **kwargs):
        calls.append(next(iter(batch.values())).shape[0])
        return original(batch, **kwargs)

    korr.base.predict_action_chunk = spy
    noise = torch.randn(3, 16, ACTION_DIM)
    obs = random_observation(3, seed=0)
    chunk = torch.stack([korr.base_action(obs, noise=noise) for _ in range(3)], dim=1)  # (3, 3, A)
    assert calls == [3]

    korr.reset(env_ids=[1])
    obs_new = random_observation(3, seed=1)
    torch.manual_seed(5)  # DDPM draws fresh noise at every denoising step too
    a = korr.base_action(obs_new, noise=noise)
    assert calls == [3, 1], "only the reset sub-env may get a new chunk, in a batch of its own"
    # The other sub-envs keep executing their chunk; the reset one starts a fresh chunk from its own obs.
    fresh = make_korr(base_dir)
    torch.manual_seed(5)
    expected = fresh.base_action({k: v[1:2] for k, v in obs_new.items()}, noise=noise[1:2])
    assert torch.allclose(a[1], expected[0], atol=1e-6)
    assert not torch.allclose(a[1], chunk[1, 2])
    for env in (0, 2):
        full = korr.frozen_base._chunk[env]
        assert torch.equal(a[env], full[3])

    # The untouched sub-envs (at index 4 of 8 now) run out four steps before the reset one does.
    for _ in range(4):
        korr.base_action(obs_new, noise=noise)
    assert calls == [3, 1]
    korr.base_action(obs_new, noise=noise)
    assert calls == [3, 1, 2]
    korr.reset()
    korr.base_action(obs_new, noise=noise)
    assert calls[-1] == 3


def test_state_vector_order_and_normalization(base_dir):
    korr = make_korr(base_dir)
    assert korr.state_keys == ["observation.state", "observation.environment_state"]
    obs = random_observation(5)
    x = korr.state_vector(obs)
    assert x.shape == (5, STATE_VECTOR_DIM)
    stats = (
        korr.base_preprocessor.steps[-1].stats if hasattr(korr.base_preprocessor.steps[-1], "stats") else None
    )
    normalized = korr.base_preprocessor(dict(obs))
    assert torch.equal(x[:, :STATE_DIM], normalized["observation.state"])
    assert torch.equal(x[:, STATE_DIM:], normalized["observation.environment_state"])
    assert stats is not None
    low = torch.as_tensor(stats["observation.state"]["min"])
    high = torch.as_tensor(stats["observation.state"]["max"])
    manual = 2 * (obs["observation.state"] - low) / (high - low) - 1
    assert torch.allclose(x[:, :STATE_DIM], manual, atol=1e-5)
    x2, a2 = korr.normalized_inputs(obs)
    assert torch.equal(x2, x) and a2.shape == (5, ACTION_DIM)


@pytest.mark.parametrize("dynamics", ["koopman", "none", "mlp"])
def test_get_action_and_value_distribution(base_dir, dynamics):
    korr = make_korr(base_dir, dynamics=dynamics)
    x = torch.randn(6, STATE_VECTOR_DIM)
    a_base = torch.randn(6, ACTION_DIM)
    out = korr.get_action_and_value(x, a_base)
    assert isinstance(out, KORRActionValue)
    assert out.residual.shape == (6, ACTION_DIM) and out.mean.shape == (6, ACTION_DIM)
    assert out.log_prob.shape == out.entropy.shape == out.value.shape == (6,)
    # Zero-initialized head: the mean residual is exactly zero, so a_exe == a_base deterministically.
    assert torch.equal(out.mean, torch.zeros_like(out.mean))
    det = korr.get_action_and_value(x, a_base, deterministic=True)
    assert torch.equal(korr.executed_action(a_base, det.residual), a_base)
    # Fixed log std of -1 (Table 7): the Gaussian's entropy and log-prob in closed form.
    sigma = math.exp(-1.0)
    expected_entropy = ACTION_DIM * (0.5 + 0.5 * math.log(2 * math.pi) + math.log(sigma))
    assert torch.allclose(out.entropy, torch.full((6,), expected_entropy), atol=1e-5)
    given = torch.randn(6, ACTION_DIM)
    scored = korr.get_action_and_value(x, a_base, residual=given)
    assert torch.equal(scored.residual, given)
    manual = torch.distributions.Normal(torch.zeros(6, ACTION_DIM), sigma).log_prob(given).sum(-1)
    assert torch.allclose(scored.log_prob, manual, atol=1e-5)
    assert torch.allclose(korr.get_value(x), out.value)
    assert torch.allclose(korr.executed_action(a_base, given), a_base + 0.1 * given)
    # Sampling explores with the fixed std.
    samples = torch.stack([korr.get_action_and_value(x, a_base).residual for _ in range(200)])
    assert abs(samples.std().item() - sigma) < 0.03


def test_unnormalize_inverts_the_base_normalization(base_dir):
    korr = make_korr(base_dir)
    raw = torch.randn(4, ACTION_DIM)
    assert torch.allclose(korr.unnormalize_action(korr.normalize_action(raw)), raw, atol=1e-5)


def test_koopman_dynamics_loss_and_mask(base_dir):
    korr = make_korr(base_dir, obs_lift_dim=32, lift_hidden_dims=(64,))
    x, x_next = torch.randn(5, STATE_VECTOR_DIM), torch.randn(5, STATE_VECTOR_DIM)
    a = torch.randn(5, ACTION_DIM)
    g = korr.dynamics.lift
    matrix_a, matrix_b = korr.dynamics.operator.matrix_a(), korr.dynamics.operator.matrix_b
    z_pred = g(x) @ matrix_a.T + a @ matrix_b.T
    assert torch.allclose(korr.imagine(x, a), z_pred, atol=1e-5)
    expected = ((g(x_next) - z_pred) ** 2).mean()
    assert torch.allclose(korr.dynamics_loss(x, a, x_next), expected, atol=1e-5)
    mask = torch.tensor([1, 0, 1, 0, 0])
    rows = ((g(x_next) - z_pred) ** 2).mean(-1)
    assert torch.allclose(korr.dynamics_loss(x, a, x_next, mask), (rows[0] + rows[2]) / 2, atol=1e-5)


def test_mlp_and_none_dynamics_loss(base_dir):
    mlp = make_korr(base_dir, dynamics="mlp", mlp_dynamics_hidden_dim=32)
    x, x_next, a = (
        torch.randn(4, STATE_VECTOR_DIM),
        torch.randn(4, STATE_VECTOR_DIM),
        torch.randn(4, ACTION_DIM),
    )
    assert torch.allclose(mlp.dynamics_loss(x, a, x_next), ((mlp.imagine(x, a) - x_next) ** 2).mean())
    none = make_korr(base_dir, dynamics="none")
    zero = none.dynamics_loss(x, a, x_next)
    assert zero.item() == 0.0 and not zero.requires_grad
    assert torch.equal(none.imagine(x, a), torch.cat([x, a], -1))
    assert list(none.dynamics_parameters()) == []


@pytest.mark.parametrize("detach", [False, True])
def test_rl_gradients_reach_dynamics_unless_detached(base_dir, detach):
    korr = make_korr(base_dir, obs_lift_dim=32, detach_dynamics_from_rl=detach)
    perturb_residual(korr)
    x, a = torch.randn(8, STATE_VECTOR_DIM), torch.randn(8, ACTION_DIM)
    out = korr.get_action_and_value(x, a)
    (out.log_prob.mean() + out.value.mean()).backward()
    dyn_grads = [p.grad for p in korr.dynamics_parameters()]
    actor_grads = [p.grad for p in korr.actor_parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in actor_grads)
    if detach:
        assert all(g is None for g in dyn_grads)
    else:
        assert all(g is not None and g.abs().sum() > 0 for g in dyn_grads)
    assert all(p.grad is None for p in korr.base.parameters())


def test_parameter_groups_are_disjoint_and_base_is_frozen(base_dir):
    korr = make_korr(base_dir, learn_std=True)
    groups = [list(korr.actor_parameters()), list(korr.critic_parameters()), list(korr.dynamics_parameters())]
    ids = [{id(p) for p in g} for g in groups]
    assert all(ids) and not (ids[0] & ids[1]) and not (ids[0] & ids[2]) and not (ids[1] & ids[2])
    trainable = {id(p) for p in korr.parameters() if p.requires_grad}
    assert trainable == ids[0] | ids[1] | ids[2]
    assert korr.actor_log_std.requires_grad
    assert not any(p.requires_grad for p in korr.base.parameters())
    korr.train()
    assert korr.training and not korr.base.training


def test_stable_koopman_operator_bounds_the_spectral_radius(base_dir):
    korr = make_korr(base_dir, obs_lift_dim=48, koopman_operator="stable", koopman_init_std=3.0)
    operator = korr.dynamics.operator
    assert operator.spectral_radius() <= 1.0 + 1e-5
    free = make_korr(base_dir, obs_lift_dim=48, koopman_operator="free")
    assert free.dynamics.operator.spectral_radius() > 2.0  # N(0, 1) entries, the official initialization
    optimizer = torch.optim.Adam(korr.dynamics_parameters(), lr=0.05)
    x, a = torch.randn(32, STATE_VECTOR_DIM), torch.randn(32, ACTION_DIM)
    for _ in range(20):
        # Pushing z' towards 3 * g(x) asks for an expanding A; the parameterization must refuse.
        loss = ((korr.imagine(x, a) - 3.0 * korr.dynamics.lift(x).detach()) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        assert operator.spectral_radius() <= 1.0 + 1e-5
    # In no-grad inference the contracted matrix is cached, and refreshed after an update.
    with torch.no_grad():
        first = operator.matrix_a()
        assert operator.matrix_a() is first
        operator.weight_a.mul_(2.0)
        assert operator.matrix_a() is not first


@pytest.mark.parametrize(
    "overrides",
    [
        {"dynamics": "koopman", "koopman_operator": "stable"},
        {"dynamics": "mlp"},
        {"dynamics": "none", "learn_std": True},
        {"dynamics": "koopman", "goal_conditioned": True},
    ],
    ids=["koopman-stable", "mlp", "none", "koopman-goal"],
)
def test_save_load_gives_identical_actions(base_dir, tmp_path, overrides):
    korr = make_korr(base_dir, obs_lift_dim=64, **overrides)
    perturb_residual(korr)
    if korr.config.goal_conditioned:
        korr.set_goal(random_observation(1, seed=42))
    korr.save_pretrained(tmp_path / "korr")
    files = sorted(p.name for p in (tmp_path / "korr").iterdir())
    assert files == [
        "config.json",
        "model.safetensors",
        "policy_postprocessor.json",
        "policy_preprocessor.json",
    ]
    from safetensors import safe_open

    with safe_open(str(tmp_path / "korr" / "model.safetensors"), framework="pt") as f:
        assert not [k for k in f.keys() if k.startswith("base.")], (
            "the base must not be saved with the residual"
        )
    loaded = KORRPolicy.from_pretrained(tmp_path / "korr")
    for step in range(10):
        obs = random_observation(3, seed=step)
        torch.manual_seed(step)
        a = korr.select_action(obs)
        torch.manual_seed(step)
        b = loaded.select_action(obs)
        assert torch.equal(a, b), f"step {step}"
    # The residual really acted (so the equality above is not the zero-residual one).
    korr.reset()
    base, pre, post = load_base_alone(base_dir)
    torch.manual_seed(0)
    a = korr.select_action(random_observation(3, seed=0))
    torch.manual_seed(0)
    assert not torch.allclose(a, post(base.select_action(pre(random_observation(3, seed=0)))))


def test_predict_action_chunk(base_dir):
    korr = make_korr(base_dir)
    obs = random_observation(2, seed=3)
    torch.manual_seed(0)
    chunk = korr.predict_action_chunk(obs)
    assert chunk.shape == (2, 8, ACTION_DIM)
    # With the zero-initialized residual the chunk is the base's, and select_action executes it step by step.
    korr.reset()
    torch.manual_seed(0)
    steps = torch.stack([korr.select_action(obs) for _ in range(8)], dim=1)
    assert torch.allclose(steps, chunk, atol=1e-6)


def test_goal_conditioning_requires_a_goal(base_dir):
    korr = make_korr(base_dir, goal_conditioned=True, obs_lift_dim=32)
    x, a = torch.randn(2, STATE_VECTOR_DIM), torch.randn(2, ACTION_DIM)
    with pytest.raises(RuntimeError, match="no goal was set"):
        korr.get_action_and_value(x, a)
    korr.set_goal(torch.randn(STATE_VECTOR_DIM))
    perturb_residual(korr)
    before = korr.get_action_and_value(x, a, deterministic=True).residual
    korr.set_goal(torch.randn(STATE_VECTOR_DIM))
    assert not torch.allclose(before, korr.get_action_and_value(x, a, deterministic=True).residual)


def test_offline_forward_trains_the_dynamics(base_dir):
    korr = make_korr(base_dir, obs_lift_dim=32)
    generator = torch.Generator().manual_seed(0)
    state = torch.randn(16, 2, STATE_DIM, generator=generator)
    env_state = torch.randn(16, 2, ENV_STATE_DIM, generator=generator)
    state[:, 1] = 0.9 * state[:, 0]
    env_state[:, 1] = env_state[:, 0]
    pad = torch.zeros(16, 2, dtype=torch.bool)
    pad[:4, 1] = True  # episode ends: no successor, excluded from the loss
    batch = {
        "observation.state": state,
        "observation.environment_state": env_state,
        "observation.state_is_pad": pad,
        "action": torch.randn(16, 1, ACTION_DIM, generator=generator),
        "action_is_pad": torch.zeros(16, 1, dtype=torch.bool),
    }
    optimizer = torch.optim.Adam(korr.get_optim_params(), lr=1e-3)
    losses = []
    for _ in range(30):
        loss, info = korr.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        losses.append(loss.item())
    assert info["valid_transitions"] == 12
    assert losses[-1] < 0.5 * losses[0]
    with pytest.raises(ValueError, match="no dynamics model"):
        make_korr(base_dir, dynamics="none").get_optim_params()


def test_make_policy_with_dataset_features(base_dir, tmp_path):
    """LeRobot's factory builds korr from a dataset's metadata and checks it against the base."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy
    from policy_fixtures import make_synthetic_dataset

    make_synthetic_dataset(tmp_path / "ds", episodes=1, length=4)
    meta = LeRobotDatasetMetadata("local/korr_synthetic", root=tmp_path / "ds")
    policy = make_policy(KORRConfig(base_policy_path=str(base_dir), device="cpu"), ds_meta=meta)
    assert isinstance(policy, KORRPolicy)
    assert policy.config.input_features["observation.environment_state"].shape == (ENV_STATE_DIM,)


def test_base_inference_steps_override_and_portable_base_reference(base_dir, monkeypatch):
    monkeypatch.chdir(base_dir.parent)
    korr = make_korr(Path(base_dir.name), base_num_inference_steps=2)
    assert korr.base.diffusion.num_inference_steps == 2
    # In memory a relative local base is its absolute path, whatever the working directory does next.
    assert korr.config.base_policy_path == str(base_dir.resolve())
    assert korr.config.base_policy_revision is None


def test_reset_sub_env_restarts_its_observation_history(base_dir_two_obs):
    korr = make_korr(base_dir_two_obs)
    seen: list[dict[str, torch.Tensor]] = []
    original = korr.base.predict_action_chunk

    def spy(batch, **kwargs):
        seen.append({k: v.clone() for k, v in batch.items()})
        return original(batch, **kwargs)

    korr.base.predict_action_chunk = spy
    first = random_observation(2, seed=0)
    korr.base_action(first)
    for step in range(1, 7):  # sub-env 1 is at the last step of its chunk now
        korr.base_action(random_observation(2, seed=step))
    korr.reset(env_ids=[0])
    after_reset = random_observation(2, seed=99)
    korr.base_action(after_reset)
    history = seen[-1]["observation.state"]  # only sub-env 0 asked for a chunk
    assert history.shape == (1, 2, STATE_DIM)
    normalized = korr.base_preprocessor(dict(after_reset))["observation.state"][0]
    assert torch.allclose(history[0, 0], normalized) and torch.allclose(history[0, 1], normalized)
    # Sub-env 1 keeps a real two-frame history (its previous and current observation) at its next chunk.
    nxt = random_observation(2, seed=100)
    korr.base_action(nxt)
    assert seen[-1]["observation.state"].shape[0] == 1
    prev1 = korr.base_preprocessor(dict(after_reset))["observation.state"][1]
    cur1 = korr.base_preprocessor(dict(nxt))["observation.state"][1]
    assert torch.allclose(seen[-1]["observation.state"][0, 0], prev1)
    assert torch.allclose(seen[-1]["observation.state"][0, 1], cur1)


@pytest.mark.parametrize(
    ("name", "dynamics"), [("korr.yaml", "koopman"), ("resip.yaml", "none"), ("resip_mlp.yaml", "mlp")]
)
def test_ready_policy_configs_parse_with_table7_defaults(name, dynamics, base_dir, tmp_path):
    import draccus
    import yaml

    path = Path(__file__).resolve().parents[1] / "configs" / "policy" / name
    section = yaml.safe_load(path.read_text())["policy"]
    assert section.pop("type") == "korr"
    # Parse the section the way LeRobot's CLIs do (draccus), then build the policy from it.
    flat = tmp_path / "policy.yaml"
    flat.write_text(yaml.safe_dump({**section, "base_policy_path": str(base_dir), "device": "cpu"}))
    cfg = draccus.parse(KORRConfig, config_path=str(flat), args=[])
    assert cfg.dynamics == dynamics
    assert (cfg.action_scale, cfg.init_log_std, cfg.learn_std) == (0.1, -1.0, False)
    assert (cfg.actor_hidden_size, cfg.actor_num_layers, cfg.critic_hidden_size, cfg.critic_num_layers) == (
        256,
        2,
        256,
        2,
    )
    assert (cfg.critic_last_layer_std, cfg.critic_last_layer_bias_const, cfg.actor_last_layer_std) == (
        0.25,
        0.25,
        0.0,
    )
    policy = KORRPolicy(cfg)
    assert policy.actor_mean[-1].bias is None and torch.count_nonzero(policy.actor_mean[-1].weight) == 0
    assert torch.allclose(policy.critic[-1].bias, torch.tensor([0.25]))
    if dynamics == "koopman":
        assert cfg.obs_lift_dim == 256 and policy.dynamics.operator.weight_a.shape == (256, 256)


def test_embed_base_makes_a_self_contained_checkpoint(tmp_path):
    base = make_diffusion_base(tmp_path / "dp")
    korr = make_korr(base, embed_base=True, obs_lift_dim=32)
    perturb_residual(korr)
    korr.save_pretrained(tmp_path / "korr")
    assert (tmp_path / "korr" / "base" / "model.safetensors").is_file()
    obs = random_observation(2, seed=1)
    torch.manual_seed(0)
    expected = korr.select_action(obs)
    base.rename(tmp_path / "dp_moved")  # the original base is gone
    loaded = KORRPolicy.from_pretrained(tmp_path / "korr")
    assert loaded.base_dir == tmp_path / "korr" / "base"
    assert loaded.config.base_policy_path == str(base.resolve())  # provenance kept
    torch.manual_seed(0)
    assert torch.equal(loaded.select_action(obs), expected)
    # Without the embedded copy the reference no longer resolves, and the error says so.
    korr.config.embed_base = False
    korr.save_pretrained(tmp_path / "korr_ref_only")
    with pytest.raises(ValueError, match="does not exist"):
        KORRPolicy.from_pretrained(tmp_path / "korr_ref_only")


def test_korr_processors_pass_data_through_unchanged(base_dir, tmp_path):
    """Evaluated as `lerobot-eval` runs it (factory-built from the save, its saved pre/post-processors around
    `select_action`), a korr policy acts exactly as `select_action` called directly on raw observations."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    from lerobot_korr.envs.configs import FurnitureEnvConfig

    korr = make_korr(base_dir, obs_lift_dim=32, deterministic_eval=False)
    perturb_residual(korr)
    korr.save_pretrained(tmp_path / "korr")
    cfg = PreTrainedConfig.from_pretrained(tmp_path / "korr")
    cfg.pretrained_path = tmp_path / "korr"
    evaluated = make_policy(cfg, env_cfg=FurnitureEnvConfig())
    preprocessor, postprocessor = make_pre_post_processors(
        policy_cfg=cfg,
        pretrained_path=cfg.pretrained_path,
        preprocessor_overrides={
            "device_processor": {"device": "cpu"},
            "rename_observations_processor": {"rename_map": {}},
        },
    )
    direct = KORRPolicy.from_pretrained(tmp_path / "korr")
    for step in range(12):  # crosses a chunk boundary; the residual is sampled, so RNG use must match too
        obs = random_observation(3, seed=step)
        torch.manual_seed(step)
        through = postprocessor(evaluated.select_action(preprocessor({**obs, "task": ["one_leg"] * 3})))
        torch.manual_seed(step)
        assert torch.equal(through, direct.select_action(obs)), f"step {step}"
    # A single unbatched observation gets its batch dimension from the pre-processor and loses nothing.
    obs = random_observation(1, seed=50)
    evaluated.reset()
    direct.reset()
    torch.manual_seed(0)
    through = postprocessor(evaluated.select_action(preprocessor({k: v[0] for k, v in obs.items()})))
    torch.manual_seed(0)
    assert torch.equal(through, direct.select_action(obs))


def test_model_card_metadata_is_valid_yaml_naming_the_local_base(base_dir):
    from huggingface_hub import ModelCard

    korr = make_korr(base_dir, tags=["extra"])
    card = korr.make_model_card(
        env_type="furniture",
        task="one_leg",
        success_rates={"base": 0.5, "korr": 0.75},
        n_episodes=20,
        dataset_repo_id="local/furniture_one_leg_low",
        notes="Trained for 3 iterations.",
    )
    metadata = ModelCard(str(card)).data.to_dict()
    assert metadata == {
        "datasets": "local/furniture_one_leg_low",
        "library_name": "lerobot",
        "license": "apache-2.0",
        "pipeline_tag": "robotics",
        "tags": ["extra", "koopman", "korr", "lerobot", "residual-rl", "robotics"],
    }  # a local base is no Hub model: no base_model entry
    text = card.text
    assert f"**Base policy:** `{korr.config.base_policy_path}` (diffusion, 8-step chunks)" in text
    assert "| policy | success rate (20 episodes) |" in text and "| korr | 75.0% |" in text
    assert "--env.type=furniture --env.task=one_leg" in text and text.rstrip().endswith("3 iterations.")


def _clone_layout(root: Path, seed: int = 0) -> Path:
    """A repo-like folder: a base under policies/, where the korr saves go under results/."""
    return make_diffusion_base(root / "policies" / "dp_one_leg_low", seed=seed)


def test_a_saved_policy_and_its_base_move_together(tmp_path, monkeypatch):
    import json
    import shutil

    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import make_policy

    from lerobot_korr.envs.configs import FurnitureEnvConfig

    base = _clone_layout(tmp_path / "clone_a")
    korr = make_korr(base, obs_lift_dim=32)
    perturb_residual(korr)
    save = tmp_path / "clone_a" / "results" / "one_leg_low" / "korr"
    korr.save_pretrained(save)
    # Recorded relative to the save, so it survives a move of the whole tree.
    reference = json.loads((save / "config.json").read_text())["base_policy_path"]
    assert reference == "../../../policies/dp_one_leg_low"
    assert korr.config.base_policy_path == str(base.resolve())  # the live policy is untouched
    obs = random_observation(3, seed=4)
    torch.manual_seed(0)
    expected = korr.select_action(obs)

    shutil.move(tmp_path / "clone_a", tmp_path / "elsewhere" / "clone_b")
    moved = tmp_path / "elsewhere" / "clone_b" / "results" / "one_leg_low" / "korr"
    # A decoy base where the same reference points from the working directory: it must not be picked up.
    _clone_layout(tmp_path / "decoy", seed=1)
    cwd = tmp_path / "decoy" / "a" / "b" / "c"
    cwd.mkdir(parents=True)
    monkeypatch.chdir(cwd)
    loaded = KORRPolicy.from_pretrained(moved)
    assert loaded.base_dir == (tmp_path / "elsewhere" / "clone_b" / "policies" / "dp_one_leg_low").resolve()
    torch.manual_seed(0)
    assert torch.equal(loaded.select_action(obs), expected)
    # LeRobot's CLIs read the config themselves and set `pretrained_path`; the reference follows the save.
    cfg = PreTrainedConfig.from_pretrained(moved)
    cfg.pretrained_path = moved
    evaluated = make_policy(cfg, env_cfg=FurnitureEnvConfig())
    torch.manual_seed(0)
    assert torch.equal(evaluated.select_action(obs), expected)
    # Saved again from the new place, the reference is still the relative one.
    loaded.save_pretrained(moved.parent / "korr_again")
    again = json.loads((moved.parent / "korr_again" / "config.json").read_text())["base_policy_path"]
    assert again == reference


def test_a_save_moved_without_its_base_names_where_it_looked(tmp_path):
    import shutil

    base = _clone_layout(tmp_path / "clone")
    save = tmp_path / "clone" / "results" / "korr"
    make_korr(base, obs_lift_dim=32).save_pretrained(save)
    moved = tmp_path / "other_clone" / "results" / "korr"
    shutil.move(save, moved)
    with pytest.raises(ValueError, match="does not exist") as error:
        KORRPolicy.from_pretrained(moved)
    looked_in = (tmp_path / "other_clone" / "policies" / "dp_one_leg_low").resolve()
    assert f"looked in {looked_in} (relative to the korr save {moved.resolve()})" in str(error.value)


def test_a_base_inside_the_save_folder_and_a_config_given_by_a_training_run(tmp_path, monkeypatch):
    import json

    save = tmp_path / "korr"
    base = make_diffusion_base(save / "dp")
    make_korr(base, obs_lift_dim=32).save_pretrained(save)
    assert json.loads((save / "config.json").read_text())["base_policy_path"] == "./dp"
    # A config handed over without `pretrained_path` (a training run's own) keeps working-directory paths.
    monkeypatch.chdir(tmp_path)
    run_config = KORRConfig(base_policy_path="korr/dp", device="cpu", obs_lift_dim=32)
    assert KORRPolicy.from_pretrained(save, config=run_config).base_dir == base.resolve()
