"""Hub round trip over real HTTP against the local Hub-compatible server (tests/hub_server.py).

`huggingface_hub` reads `HF_ENDPOINT` at import time, so each stage runs in a fresh subprocess (this file's
`__main__`) with the endpoint, cache and offline mode set in its environment.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
BASE_REPO = "korr-test/tiny-diffusion"
KORR_REPO = "korr-test/korr-refined"
EMBED_REPO = "korr-test/korr-self-contained"


def _stage_env(work: Path, env_extra: dict[str, str]) -> dict[str, str]:
    return {
        **os.environ,
        "HF_HUB_CACHE": str(work / "hub_cache"),
        "HF_HOME": str(work / "hf_home"),
        "HF_TOKEN": "hf_local_test_token",
        "HF_HUB_DISABLE_XET": "1",
        "HF_HUB_DISABLE_TELEMETRY": "1",
        "PYTHONPATH": os.pathsep.join(
            [str(TESTS_DIR), str(TESTS_DIR.parent), os.environ.get("PYTHONPATH", "")]
        ),
        "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"),
        **env_extra,
    }


def _run_stage(stage: str, work: Path, env_extra: dict[str, str]) -> dict:
    result = subprocess.run(
        [sys.executable, str(Path(__file__)), stage, str(work)],
        env=_stage_env(work, env_extra),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, f"stage {stage} failed:\n{result.stdout[-3000:]}\n{result.stderr[-6000:]}"
    return json.loads((work / f"{stage}.json").read_text())


@pytest.fixture(scope="module")
def hub():
    from hub_server import HubServer

    with HubServer() as server:
        yield server


def test_hub_round_trip_base_by_repo_id_push_and_load_back(hub, tmp_path):
    online = {"HF_ENDPOINT": hub.url, "HF_HUB_OFFLINE": "0"}
    pushed = _run_stage("push", tmp_path, online)
    # The base was referenced by repo id and pinned to the commit it was loaded at, not to "main".
    assert pushed["base_revision_pinned"] == pushed["base_commit_v1"]
    assert pushed["base_commit_v2"] != pushed["base_commit_v1"]

    loaded = _run_stage("load", tmp_path, online)
    assert loaded["actions"] == pushed["actions"]
    # The base's later commit changed its weights: the same residual on "main" acts differently, so the
    # equality above holds only because the saved policy keeps loading the pinned first commit.
    assert loaded["main_base_dir"].endswith(pushed["base_commit_v2"])
    assert loaded["actions_on_main"] != pushed["actions"]
    assert loaded["card_metadata"]["base_model"] == BASE_REPO
    assert loaded["card_metadata"]["library_name"] == "lerobot"
    assert {"lerobot", "robotics", "korr"} <= set(loaded["card_metadata"]["tags"])
    assert loaded["embedded_actions"] == pushed["embedded_actions"]
    assert Path(loaded["embedded_base_dir"]).parts[-1] == "base"
    assert loaded["base_revision"] == pushed["base_commit_v1"]
    assert loaded["card_mentions"] == {"base": True, "env": True, "task": True, "success": True}
    # Only the residual side is stored; the base comes from its own (pinned) repo.
    assert loaded["korr_weight_names"] and not any(k.startswith("base.") for k in loaded["korr_weight_names"])
    assert set(loaded["korr_repo_files"]) >= {"config.json", "model.safetensors", "README.md"}

    # `lerobot-eval --policy.path=<repo id>` runs the pushed policy on the furniture env.
    eval_dir = tmp_path / "eval"
    cmd = [
        str(Path(sys.executable).parent / "lerobot-eval"),
        f"--policy.path={KORR_REPO}",
        "--policy.device=cpu",
        "--env.type=furniture",
        "--env.task=one_leg",
        "--env.episode_length=8",
        "--eval.n_episodes=2",
        "--eval.batch_size=2",
        "--eval.use_async_envs=false",
        f"--output_dir={eval_dir}",
    ]
    result = subprocess.run(
        cmd, env=_stage_env(tmp_path, online), capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr[-6000:]
    assert json.loads((eval_dir / "eval_info.json").read_text())["overall"]["n_episodes"] == 2

    # The same policy loads offline from the cache (the endpoint is unreachable).
    offline = {"HF_ENDPOINT": "http://127.0.0.1:9", "HF_HUB_OFFLINE": "1"}
    again = _run_stage("load", tmp_path, offline)
    assert again["actions"] == pushed["actions"]
    assert again["embedded_actions"] == pushed["embedded_actions"]


# ------------------------------------------------------------------------------ subprocess stages


def _stage_push(work: Path) -> dict:
    import torch
    from huggingface_hub import HfApi
    from policy_fixtures import make_diffusion_base, random_observation

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    api = HfApi()
    base_dir = make_diffusion_base(work / "base_local")
    api.create_repo(BASE_REPO, exist_ok=True)
    v1 = api.upload_folder(repo_id=BASE_REPO, folder_path=base_dir, commit_message="tiny diffusion base").oid

    policy = KORRPolicy(KORRConfig(base_policy_path=BASE_REPO, device="cpu"))
    # A later commit on the base repo, with other weights, must not change what the saved korr policy loads.
    retrained = make_diffusion_base(work / "base_retrained", seed=1)
    v2 = api.upload_file(
        path_or_fileobj=retrained / "model.safetensors",
        path_in_repo="model.safetensors",
        repo_id=BASE_REPO,
        commit_message="retrained base",
    ).oid

    torch.manual_seed(0)
    with torch.no_grad():
        for layer in policy.actor_mean:
            if isinstance(layer, torch.nn.Linear):
                layer.weight.normal_(0, 0.3)
    policy.reset()
    torch.manual_seed(7)
    actions = policy.select_action(random_observation(3, seed=5))
    policy.push_to_hub(
        KORR_REPO,
        card_kwargs={
            "env_type": "furniture",
            "task": "one_leg",
            "success_rates": {"base": 0.55, "korr": 0.8},
            "n_episodes": 50,
        },
    )
    # A self-contained variant: refined from a local base and pushed together with a copy of it.
    embedded = KORRPolicy(KORRConfig(base_policy_path=str(base_dir), device="cpu", embed_base=True))
    torch.manual_seed(8)
    embedded_actions = embedded.predict_action_chunk(random_observation(2, seed=6))
    embedded.push_to_hub(EMBED_REPO)
    return {
        "actions": actions.tolist(),
        "embedded_actions": embedded_actions.tolist(),
        "base_commit_v1": v1,
        "base_commit_v2": v2,
        "base_revision_pinned": policy.config.base_policy_revision,
    }


def _stage_load(work: Path) -> dict:
    import torch
    from huggingface_hub import HfApi, ModelCard, hf_hub_download
    from lerobot.configs import PreTrainedConfig
    from policy_fixtures import random_observation
    from safetensors import safe_open

    from lerobot_korr.policy.modeling_korr import KORRPolicy

    offline = os.environ.get("HF_HUB_OFFLINE") == "1"
    policy = KORRPolicy.from_pretrained(KORR_REPO)
    torch.manual_seed(7)
    actions = policy.select_action(random_observation(3, seed=5))
    on_main: dict = {}
    if not offline:
        # The same saved residual with its pin dropped: the base comes from the repo's "main" instead.
        unpinned = PreTrainedConfig.from_pretrained(KORR_REPO)
        unpinned.base_policy_revision = None
        main = KORRPolicy.from_pretrained(KORR_REPO, config=unpinned)
        torch.manual_seed(7)
        on_main = {
            "actions_on_main": main.select_action(random_observation(3, seed=5)).tolist(),
            "main_base_dir": str(main.base_dir),
        }
    embedded = KORRPolicy.from_pretrained(EMBED_REPO)
    torch.manual_seed(8)
    embedded_actions = embedded.predict_action_chunk(random_observation(2, seed=6))
    card = Path(hf_hub_download(KORR_REPO, "README.md")).read_text()
    korr_weights = Path(hf_hub_download(KORR_REPO, "model.safetensors"))
    return {
        **on_main,
        "actions": actions.tolist(),
        "embedded_actions": embedded_actions.tolist(),
        "embedded_base_dir": str(embedded.base_dir),
        "card_metadata": ModelCard(card).data.to_dict(),
        "base_revision": policy.config.base_policy_revision,
        "card_mentions": {
            "base": BASE_REPO in card and policy.config.base_policy_revision in card,
            "env": "furniture" in card,
            "task": "one_leg" in card,
            "success": "80.0%" in card and "55.0%" in card,
        },
        "korr_weight_names": sorted(safe_open(str(korr_weights), framework="pt").keys()),
        "korr_repo_files": HfApi().list_repo_files(KORR_REPO)
        if not offline
        else ["config.json", "README.md"] + ["model.safetensors"],
    }


if __name__ == "__main__":
    stage, work_dir = sys.argv[1], Path(sys.argv[2])
    output = {"push": _stage_push, "load": _stage_load}[stage](work_dir)
    (work_dir / f"{stage}.json").write_text(json.dumps(output))
