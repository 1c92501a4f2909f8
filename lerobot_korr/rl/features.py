"""The env's features against the base policy's: a run or an evaluation is refused, naming each feature
that differs, before any episode is rolled out."""

from __future__ import annotations

from typing import Any


class FeatureMismatchError(ValueError):
    """The env's observation/action features differ from the base policy's."""


def feature_shape(feature: Any) -> tuple[int, ...]:
    shape = feature["shape"] if isinstance(feature, dict) else feature.shape
    return tuple(int(s) for s in shape)


def base_features(policy: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """(input, output) features of the base policy the residual refines."""
    base_cfg = getattr(policy, "base_config", None) or getattr(getattr(policy, "base", None), "config", None)
    for cfg in (base_cfg, getattr(policy, "config", None)):
        if cfg is not None and getattr(cfg, "input_features", None) and getattr(cfg, "output_features", None):
            return dict(cfg.input_features), dict(cfg.output_features)
    raise ValueError("cannot find the base policy's input/output features on the policy")


def check_features(env_features: dict[str, Any], policy: Any) -> None:
    """Every base input (non-image) and the action must exist in the env with the same shape."""
    inputs, outputs = base_features(policy)
    problems = []
    for key, feature in {**inputs, **outputs}.items():
        if key not in env_features:
            problems.append(
                f"the base policy needs '{key}' {feature_shape(feature)}, which the env does not provide"
            )
        elif feature_shape(env_features[key]) != feature_shape(feature):
            kind = "action" if key in outputs else "observation"
            problems.append(
                f"env {kind} feature '{key}' has shape {feature_shape(env_features[key])} but the base "
                f"policy's has shape {feature_shape(feature)}"
            )
    if problems:
        raise FeatureMismatchError("Env and base policy features differ: " + "; ".join(problems))


def check_env_spaces(vec_env: Any, obs: dict[str, Any], policy: Any) -> None:
    """The same check on what the built env actually returns (its spaces may not match its config)."""
    from lerobot_korr.rl.rollout import observation_to_batch

    batch = observation_to_batch(obs, "cpu")
    actual: dict[str, Any] = {key: {"shape": tuple(v.shape[1:])} for key, v in batch.items()}
    action_space = getattr(vec_env, "single_action_space", None)
    if action_space is not None and getattr(action_space, "shape", None) is not None:
        actual["action"] = {"shape": tuple(action_space.shape)}
    check_features(actual, policy)
