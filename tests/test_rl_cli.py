"""`lerobot-korr-train` on the real furniture env (one_leg): config files, a few iterations that write a
checkpoint and push the best policy to a (local) Hub that `lerobot-eval` loads it back from, a Ctrl-C'd run
resumed with --resume=true that matches the uninterrupted one, a refused shape change, refused features."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import draccus
import pytest
from rl_fixtures import make_tiny_base, metric_rows, tiny_policy_args, wait_for_checkpoint

import lerobot_korr  # noqa: F401  (registers the furniture env and the korr policy)
from lerobot_korr.rl.config import KORRTrainConfig

REPO = Path(__file__).resolve().parents[1]
REFINED_REPO = "korr-test/rl-refined"


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_tiny_base(tmp_path_factory.mktemp("cli_base") / "diffusion")


def _command(base_dir: Path, output_dir: Path, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "lerobot_korr.scripts.train_ppo",
        *tiny_policy_args(base_dir),
        "--env.type=furniture",
        "--env.task=one_leg",
        "--env.randomness=low",
        "--env.episode_length=12",
        "--num_envs=2",
        # In-process envs: worker start-up would dominate these short runs (the vector env's worker path is
        # the env tests' and the benchmark's business).
        "--num_workers=0",
        "--steps_per_iteration=10",
        "--ppo.update_epochs=2",
        "--ppo.num_minibatches=2",
        "--eval.n_episodes=2",
        "--eval.freq=2",
        "--seed=3",
        f"--output_dir={output_dir}",
        *extra,
    ]


def _env(work: Path | None = None, hub_url: str | None = None) -> dict:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    if hub_url is not None:
        env.update(
            HF_ENDPOINT=hub_url,
            HF_HUB_OFFLINE="0",
            HF_TOKEN="hf_local_test_token",
            HF_HUB_DISABLE_XET="1",
            HF_HUB_CACHE=str(work / "hub_cache"),
            HF_HOME=str(work / "hf_home"),
        )
    return env


@pytest.fixture(scope="module")
def hub():
    from hub_server import HubServer

    with HubServer() as server:
        yield server


@pytest.mark.parametrize("path", sorted((REPO / "configs" / "train").glob("*.yaml")), ids=lambda p: p.name)
def test_config_files_parse(path):
    cfg = draccus.parse(
        KORRTrainConfig,
        config_path=str(path),
        args=["--policy.base_policy_path=some/base", "--policy.device=cpu"],
    )
    assert cfg.policy.type == "korr" and cfg.env.type == "furniture"
    assert cfg.policy.dynamics in ("koopman", "none", "mlp")


def test_train_push_ctrl_c_resume_and_refused_shape_change(tmp_path, base_dir, hub, spawn):
    full = tmp_path / "full"
    done = subprocess.run(
        _command(
            base_dir,
            full,
            "--num_iterations=5",
            "--policy.push_to_hub=true",
            f"--policy.repo_id={REFINED_REPO}",
        ),
        env=_env(tmp_path, hub.url),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    ckpt = full / "checkpoints" / "last"
    assert os.readlink(ckpt) == "000005"
    assert (ckpt / "pretrained_model" / "model.safetensors").is_file()
    assert (full / "training_curve.png").is_file() and (full / "best" / "eval_info.json").is_file()
    assert [r["iteration"] for r in metric_rows(full)] == [0, 1, 2, 3, 4, 5]

    # The pushed best policy runs under stock `lerobot-eval --policy.path=<repo>`.
    eval_dir = tmp_path / "eval"
    evaluated = subprocess.run(
        [
            str(Path(sys.executable).parent / "lerobot-eval"),
            f"--policy.path={REFINED_REPO}",
            "--policy.device=cpu",
            "--env.type=furniture",
            "--env.task=one_leg",
            "--env.episode_length=6",
            "--eval.n_episodes=1",
            "--eval.batch_size=1",
            "--eval.use_async_envs=false",
            f"--output_dir={eval_dir}",
        ],
        env=_env(tmp_path, hub.url),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert evaluated.returncode == 0, evaluated.stderr[-3000:]
    assert json.loads((eval_dir / "eval_info.json").read_text())["overall"]["n_episodes"] == 1

    # A new run from the pushed policy (`--policy.path=<repo id>`, as `lerobot-train` fine-tunes a Hub
    # policy): the Hub's config (no --policy.* flag here but the path), its weights, the base it names.
    from_hub = tmp_path / "from_hub"
    command = [a for a in _command(base_dir, from_hub, "--num_iterations=1") if not a.startswith("--policy.")]
    started = subprocess.run(
        [*command, f"--policy.path={REFINED_REPO}"],
        env=_env(tmp_path, hub.url),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert started.returncode == 0, started.stderr[-3000:]
    save = from_hub / "checkpoints" / "last" / "pretrained_model"
    config = json.loads((save / "config.json").read_text())
    assert config["obs_lift_dim"] == 16 and config["actor_hidden_size"] == 32  # the pushed config's
    assert (save / config["base_policy_path"]).resolve() == base_dir.resolve()

    # Ctrl-C (SIGINT to the trainer) once the first checkpoint exists; the run must save and exit 130.
    killed = tmp_path / "killed"
    proc = spawn(
        _command(base_dir, killed, "--num_iterations=5", "--save_freq=1"),
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    wait_for_checkpoint(killed, [proc], timeout=180)
    proc.send_signal(signal.SIGINT)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr
    stopped_at = int(os.readlink(killed / "checkpoints" / "last"))
    assert 1 <= stopped_at < 5

    resumed = subprocess.run(
        _command(base_dir, killed, "--num_iterations=5", "--save_freq=1", "--resume=true"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert metric_rows(killed) == metric_rows(full)

    # Continuing it with another dynamics model would not fit the saved weights: refused, naming the field.
    changed = subprocess.run(
        _command(base_dir, killed, "--num_iterations=6", "--resume=true", "--policy.dynamics=mlp"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert changed.returncode == 1
    assert "policy.dynamics (checkpoint: 'koopman', now: 'mlp')" in changed.stderr
    assert "Traceback" not in changed.stderr


def test_env_and_base_feature_mismatch_is_refused_naming_both(tmp_path):
    # A base trained on a 30-dim environment state cannot drive one_leg (42).
    base = make_tiny_base(tmp_path / "base30", env_dim=30)
    out = subprocess.run(
        _command(base, tmp_path / "run", "--num_iterations=1"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 1
    assert "observation.environment_state" in out.stderr and "(42,)" in out.stderr and "(30,)" in out.stderr
    assert not (tmp_path / "run" / "checkpoints").exists()


def test_sigterm_to_the_process_group_saves_and_stops_cleanly(tmp_path, base_dir, spawn):
    """`kill -- -<pgid>` (how a background run is stopped, and what a session's end sends) reaches the
    trainer and its env workers at once: the trainer still saves, closes its workers and exits 130."""
    import psutil

    run = tmp_path / "run"
    proc = spawn(
        _command(base_dir, run, "--num_iterations=200", "--save_freq=1", "--num_envs=4", "--num_workers=2"),
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    wait_for_checkpoint(run, [proc], timeout=180)
    workers = psutil.Process(proc.pid).children(recursive=True)
    os.killpg(proc.pid, signal.SIGTERM)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 130, stderr[-3000:]
    assert "Traceback" not in stderr and "Stop requested (SIGTERM)" in stderr
    stopped_at = int(os.readlink(run / "checkpoints" / "last"))
    assert 1 <= stopped_at < 200
    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, [p.cmdline() for p in alive]
