"""The Hub side of a `korr` policy: its model card and `push_to_hub`.

The card is built as LeRobot's `PreTrainedPolicy.generate_model_card` builds its own: the YAML metadata is a
huggingface_hub `ModelCardData` (valid by construction) and the text a template rendered by
`ModelCard.from_template`. It names the base (pinned), the env and task, and the measured success rates.
"""

from __future__ import annotations

import logging
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import TYPE_CHECKING, Any

from huggingface_hub import HfApi, ModelCard, ModelCardData

if TYPE_CHECKING:
    from .modeling_korr import KORRPolicy

logger = logging.getLogger(__name__)

KORR_TAGS = ("lerobot", "robotics", "korr", "residual-rl", "koopman")
METHOD_NAMES = {"koopman": "KORR (Koopman-guided residual)", "none": "ResiP", "mlp": "ResiP + MLP dynamics"}

# `card_data` is the YAML block ModelCard.from_template renders from the ModelCardData.
CARD_TEMPLATE = """---
{{ card_data }}
---

# {{ method }} residual policy (`korr`)

A residual refinement of a frozen LeRobot chunking policy, trained with online RL. Only the
residual actor, critic and dynamics are stored here; the base is rebuilt from the reference
below.

- **Base policy:** `{{ base_path }}`{% if base_revision %} at revision `{{ base_revision }}`{% endif %} \
({{ base_type }}, {{ n_action_steps }}-step chunks)
- **Environment:** `{{ env_type or 'unspecified' }}`
- **Task:** `{{ task or 'unspecified' }}`
- **Dynamics:** `{{ dynamics }}`{% if dynamics == 'koopman' %} (lift dim {{ obs_lift_dim }}, \
A `{{ koopman_operator }}`){% endif %}
- **Residual scale:** {{ action_scale }} (base's normalized action space), log std {{ init_log_std }}

## Measured success rates

{% if success_rates -%}
| policy | success rate{% if n_episodes is not none %} ({{ n_episodes }} episodes){% endif %} |
|---|---|
{% for name, rate in success_rates.items() -%}
| {{ name }} | {{ '%.1f' | format(100.0 * rate) }}% |
{% endfor -%}
{% else -%}
Not measured.
{% endif %}
## Usage

```bash
lerobot-eval --policy.path=<this repo> --env.type={{ env_type or '<env>' }}\
{% if task %} --env.task={{ task }}{% endif %}
```
{% if notes %}
{{ notes }}
{% endif %}
"""


def make_model_card(
    policy: KORRPolicy,
    env_type: str | None = None,
    task: str | None = None,
    success_rates: dict[str, float] | None = None,
    n_episodes: int | None = None,
    dataset_repo_id: str | None = None,
    notes: str | None = None,
) -> ModelCard:
    """A model card naming the base (pinned), the env and task, and the measured success rates."""
    cfg = policy.config
    card_data = ModelCardData(
        license=cfg.license or "apache-2.0",
        library_name="lerobot",
        pipeline_tag="robotics",
        tags=sorted({*KORR_TAGS, *(cfg.tags or [])}),
        base_model=cfg.base_policy_path if policy.base_source.on_hub else None,
        datasets=dataset_repo_id,
    )
    return ModelCard.from_template(
        card_data,
        template_str=CARD_TEMPLATE,
        method=METHOD_NAMES[cfg.dynamics],
        base_path=cfg.base_policy_path,
        base_revision=cfg.base_policy_revision,
        base_type=policy.base_config.type,
        n_action_steps=policy.n_action_steps,
        env_type=env_type,
        task=task,
        dynamics=cfg.dynamics,
        obs_lift_dim=cfg.obs_lift_dim,
        koopman_operator=cfg.koopman_operator,
        action_scale=cfg.action_scale,
        init_log_std=cfg.init_log_std,
        success_rates={name: float(rate) for name, rate in (success_rates or {}).items()},
        n_episodes=n_episodes,
        notes=notes,
    )


def push_to_hub(
    policy: KORRPolicy,
    repo_id: str,
    *,
    commit_message: str | None = None,
    private: bool | None = None,
    token: str | None = None,
    branch: str | None = None,
    create_pr: bool | None = None,
    allow_patterns: list[str] | str | None = None,
    ignore_patterns: list[str] | str | None = None,
    delete_patterns: list[str] | str | None = None,
    card_kwargs: dict[str, Any] | None = None,
) -> str:
    """Upload the korr checkpoint (config, weights, processors) and a model card in one commit.

    `card_kwargs` are `make_model_card`'s: env_type, task, success_rates, n_episodes, dataset_repo_id, notes.
    """
    if not policy.base_source.on_hub and not policy.config.embed_base:
        logger.warning(
            "pushing a korr policy whose base is the local directory %s: others cannot load it unless "
            "they have the same path; push the base to the Hub and refine that, or set embed_base=True",
            policy.config.base_policy_path,
        )
    api = HfApi(token=token)
    repo_id = api.create_repo(repo_id=repo_id, private=private, exist_ok=True).repo_id
    with TemporaryDirectory(ignore_cleanup_errors=True) as tmp:
        folder = Path(tmp) / "korr"
        with policy.recording_base_for_upload():
            policy.save_pretrained(folder)
        make_model_card(policy, **(card_kwargs or {})).save(str(folder / "README.md"))
        return api.upload_folder(
            repo_id=repo_id,
            repo_type="model",
            folder_path=folder,
            commit_message=commit_message or "Upload korr residual policy",
            revision=branch,
            create_pr=create_pr,
            allow_patterns=allow_patterns,
            ignore_patterns=ignore_patterns,
            delete_patterns=delete_patterns,
        )
