"""Pre/post-processors of the `korr` policy.

They deliberately do not normalize: `KORRPolicy` owns the frozen base policy's own saved processors and
applies them itself (its residual, critic and dynamics all live in the base's normalized spaces), so the
`korr` pipelines only rename, batch and move data (their (un)normalizer steps are identities), and its
`select_action` takes and returns raw values.
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.processor import (
    AddBatchDimensionProcessorStep,
    DeviceProcessorStep,
    NormalizerProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    RenameObservationsProcessorStep,
    UnnormalizerProcessorStep,
)
from lerobot.processor.converters import policy_action_to_transition, transition_to_policy_action
from lerobot.utils.constants import POLICY_POSTPROCESSOR_DEFAULT_NAME, POLICY_PREPROCESSOR_DEFAULT_NAME

from .configuration_korr import KORRConfig


def make_korr_pre_post_processors(
    config: KORRConfig,
    dataset_stats: dict[str, dict[str, torch.Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """Build the `korr` pipelines: Rename -> Batch -> Device -> identity Normalizer in, identity
    Unnormalizer -> Device(cpu) out.

    The (un)normalizer steps use `config.normalization_mapping`, empty by default, so they pass data
    through unchanged: the statistics that matter are the base policy's, saved with the base checkpoint
    and applied by `KORRPolicy` itself. `dataset_stats` is kept only for LeRobot's factory signature.
    """
    features = {**(config.input_features or {}), **(config.output_features or {})}
    preprocessor = PolicyProcessorPipeline[dict[str, Any], dict[str, Any]](
        steps=[
            RenameObservationsProcessorStep(rename_map={}),
            AddBatchDimensionProcessorStep(),
            DeviceProcessorStep(device=config.device),
            NormalizerProcessorStep(
                features=features, norm_map=config.normalization_mapping, stats=dataset_stats
            ),
        ],
        name=POLICY_PREPROCESSOR_DEFAULT_NAME,
    )
    postprocessor = PolicyProcessorPipeline[PolicyAction, PolicyAction](
        steps=[
            UnnormalizerProcessorStep(
                features=config.output_features or {},
                norm_map=config.normalization_mapping,
                stats=dataset_stats,
            ),
            DeviceProcessorStep(device="cpu"),
        ],
        name=POLICY_POSTPROCESSOR_DEFAULT_NAME,
        to_transition=policy_action_to_transition,
        to_output=transition_to_policy_action,
    )
    return preprocessor, postprocessor
