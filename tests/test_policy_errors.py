"""Bad input to the `korr` policy fails early with an error that names the problem."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from policy_fixtures import make_diffusion_base, make_non_chunking_base, random_observation

from lerobot_korr.policy.configuration_korr import KORRConfig
from lerobot_korr.policy.modeling_korr import KORRPolicy


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_diffusion_base(tmp_path_factory.mktemp("tiny_dp"))


def korr(base: Path | str, **overrides) -> KORRPolicy:
    return KORRPolicy(KORRConfig(base_policy_path=str(base), device="cpu", **overrides))


def test_missing_base_path_is_required():
    with pytest.raises(ValueError, match="base_policy_path is required"):
        KORRPolicy(KORRConfig(device="cpu"))


def test_base_path_that_does_not_exist(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        korr(tmp_path / "no_such_checkpoint")


def test_base_reference_that_is_neither_dir_nor_repo_id():
    with pytest.raises(ValueError, match="neither an existing directory nor a valid Hub repo id"):
        korr("not a repo id!")


def test_unknown_hub_repo_offline(monkeypatch, tmp_path):
    import huggingface_hub.constants as hub_constants

    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "empty_cache"))
    with pytest.raises(ValueError, match="could not be fetched from the Hub"):
        korr("someone/not-cached-anywhere")


def test_directory_that_is_not_a_lerobot_checkpoint(tmp_path, base_dir):
    (tmp_path / "random").mkdir()
    (tmp_path / "random" / "notes.txt").write_text("hello")
    with pytest.raises(ValueError, match="not a LeRobot policy checkpoint: missing config.json"):
        korr(tmp_path / "random")
    partial = tmp_path / "partial"
    shutil.copytree(base_dir, partial)
    (partial / "policy_preprocessor.json").unlink()
    with pytest.raises(ValueError, match="missing policy_preprocessor.json"):
        korr(partial)
    untyped = tmp_path / "untyped"
    shutil.copytree(base_dir, untyped)
    config = json.loads((untyped / "config.json").read_text())
    config.pop("type")
    (untyped / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="no 'type' field"):
        korr(untyped)


def test_base_that_is_not_a_chunking_policy(tmp_path):
    tdmpc = make_non_chunking_base(tmp_path / "tdmpc")
    with pytest.raises(ValueError, match="'tdmpc', which is not a supported chunking policy"):
        korr(tdmpc)


def test_base_that_is_itself_korr(tmp_path, base_dir):
    korr(base_dir).save_pretrained(tmp_path / "korr")
    with pytest.raises(ValueError, match="itself a korr policy"):
        korr(tmp_path / "korr")


def test_corrupt_base_weights(tmp_path, base_dir):
    broken = tmp_path / "broken_base"
    shutil.copytree(base_dir, broken)
    data = (broken / "model.safetensors").read_bytes()
    (broken / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        korr(broken)
    (broken / "model.safetensors").write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        korr(broken)


def test_corrupt_korr_weights_fail_before_the_base_is_built(tmp_path, base_dir, monkeypatch):
    policy = korr(base_dir)
    policy.save_pretrained(tmp_path / "korr")
    weights = tmp_path / "korr" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:-100])
    built = []
    monkeypatch.setattr(KORRPolicy, "__init__", lambda self, *a, **k: built.append(1))
    with pytest.raises(ValueError, match="korr policy weights.*not a readable safetensors file"):
        KORRPolicy.from_pretrained(tmp_path / "korr")
    assert not built


def test_korr_weights_that_do_not_match_the_config(tmp_path, base_dir):
    korr(base_dir, dynamics="mlp").save_pretrained(tmp_path / "korr")
    config_path = tmp_path / "korr" / "config.json"
    config = json.loads(config_path.read_text())
    config["dynamics"] = "koopman"
    config_path.write_text(json.dumps(config))
    with pytest.raises(ValueError, match="do not match its config"):
        KORRPolicy.from_pretrained(tmp_path / "korr")


def test_state_feature_shape_mismatch_with_dataset_names_both_shapes(base_dir):
    from lerobot.configs import FeatureType, PolicyFeature

    cfg = KORRConfig(base_policy_path=str(base_dir), device="cpu")
    cfg.input_features = {
        "observation.state": PolicyFeature(type=FeatureType.STATE, shape=(15,)),
        "observation.environment_state": PolicyFeature(type=FeatureType.ENV, shape=(42,)),
    }
    with pytest.raises(ValueError, match=r"observation.state shape mismatch.*\(16,\).*\(15,\)"):
        KORRPolicy(cfg)
    cfg.input_features = {"observation.state": PolicyFeature(type=FeatureType.STATE, shape=(16,))}
    with pytest.raises(ValueError, match="needs input 'observation.environment_state' of shape"):
        KORRPolicy(cfg)


def test_action_shape_mismatch_with_env_names_both_shapes(tmp_path):
    """`make_policy` with the furniture env: a base trained for 7-D actions is refused at construction."""
    from lerobot.policies.factory import make_policy

    from lerobot_korr.envs.configs import FurnitureEnvConfig

    base7 = make_diffusion_base(tmp_path / "dp7", action_dim=7)
    cfg = KORRConfig(base_policy_path=str(base7), device="cpu")
    with pytest.raises(ValueError, match=r"action shape mismatch.*\(7,\).*\(10,\)"):
        make_policy(cfg, env_cfg=FurnitureEnvConfig())
    # And the matching base builds through the same factory path.
    base10 = make_diffusion_base(tmp_path / "dp10")
    assert isinstance(
        make_policy(KORRConfig(base_policy_path=str(base10), device="cpu"), env_cfg=FurnitureEnvConfig()),
        KORRPolicy,
    )


def test_nan_or_infinite_observations(base_dir):
    policy = korr(base_dir)
    obs = random_observation(3)
    obs["observation.environment_state"][1, 5] = float("nan")
    with pytest.raises(ValueError, match=r"observation.environment_state contains NaN or infinite.*\[1\]"):
        policy.select_action(obs)
    obs = random_observation(3)
    obs["observation.state"][2, 0] = float("inf")
    with pytest.raises(ValueError, match="observation.state contains NaN or infinite"):
        policy.state_vector(obs)
    with pytest.raises(ValueError, match="NaN or infinite"):
        policy.base_action(obs)


def test_observation_of_the_wrong_shape_or_missing_key(base_dir):
    policy = korr(base_dir)
    obs = random_observation(2)
    obs["observation.state"] = torch.zeros(2, 15)
    with pytest.raises(ValueError, match=r"observation.state shape mismatch.*\(16,\).*\(15,\)"):
        policy.select_action(obs)
    with pytest.raises(KeyError, match="lacks 'observation.environment_state'"):
        policy.select_action({"observation.state": torch.zeros(2, 16)})


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"obs_lift_dim": 0}, "obs_lift_dim must be a positive integer"),
        ({"obs_lift_dim": -8}, "obs_lift_dim must be a positive integer"),
        ({"action_scale": 0.0}, "action_scale must be a finite positive number"),
        ({"state_clip": 0.0}, "state_clip must be a finite positive number"),
        ({"action_scale": -0.1}, "action_scale must be a finite positive number"),
        ({"action_scale": float("inf")}, "action_scale must be a finite positive number"),
        ({"dynamics": "linear"}, "dynamics must be one of"),
        ({"koopman_operator": "unitary"}, "koopman_operator must be one of"),
        ({"actor_hidden_size": 0}, "actor_hidden_size must be a positive integer"),
        ({"lift_hidden_dims": (256, 0)}, "lift_hidden_dims must be positive integers"),
        ({"base_num_inference_steps": 0}, "base_num_inference_steps must be a positive integer"),
        ({"init_log_std": float("nan")}, "init_log_std must be finite"),
        ({"koopman_max_spectral_norm": 0.0}, "koopman_max_spectral_norm must be a finite positive"),
    ],
)
def test_nonsensical_config_values(overrides, message):
    with pytest.raises(ValueError, match=message):
        KORRConfig(device="cpu", **overrides)
