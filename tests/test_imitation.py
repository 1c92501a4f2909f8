"""The in-memory base trainer: LeRobot's windows, resumable runs, the checkpoints lerobot-train writes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from policy_fixtures import make_synthetic_dataset
from safetensors.torch import load_file

from lerobot_korr.imitation.ema import EMA
from lerobot_korr.imitation.frames import EpochSampler, InMemoryFrames

REPO_ID = "local/korr_synthetic"
# The tiny U-Net of `_cfg`, as command-line flags for the CLI tests.
TINY_UNET_FLAGS = [
    "--policy.down_dims=[16,32]",
    "--policy.diffusion_step_embed_dim=16",
    "--policy.n_groups=4",
    "--policy.kernel_size=3",
]


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synthetic") / "data"
    make_synthetic_dataset(root, repo_id=REPO_ID, episodes=3, length=24)
    return root


def _cfg(root: Path, out: Path, **overrides):
    from lerobot.configs.default import DatasetConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_korr.scripts.train_base import TrainBaseConfig

    policy = DiffusionConfig(
        device="cpu",
        horizon=16,
        n_action_steps=8,
        down_dims=(16, 32),
        diffusion_step_embed_dim=16,
        n_groups=4,
        kernel_size=3,
        noise_scheduler_type="DDIM",
        num_inference_steps=2,
        push_to_hub=False,
    )
    fields = {"steps": 6, "batch_size": 8, "save_freq": 3, "log_freq": 2, "seed": 3}
    fields.update(overrides)
    return TrainBaseConfig(
        dataset=DatasetConfig(repo_id=REPO_ID, root=str(root)), policy=policy, output_dir=out, **fields
    )


def test_windows_are_lerobot_dataset_items(dataset_root: Path, tmp_path: Path) -> None:
    """Each in-memory window equals what LeRobotDataset returns for that frame, normalized the same way."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from lerobot_korr.scripts.train_base import BaseTrainer

    trainer = BaseTrainer(_cfg(dataset_root, tmp_path / "run"))
    policy_cfg = trainer.cfg.policy
    fps = 10
    delta_timestamps = {
        key: [d / fps for d in policy_cfg.observation_delta_indices] for key in policy_cfg.input_features
    }
    delta_timestamps["action"] = [d / fps for d in policy_cfg.action_delta_indices]
    reference = LeRobotDataset(REPO_ID, root=dataset_root, delta_timestamps=delta_timestamps)
    # First and last frames of episodes exercise the clamping and the padding masks.
    frames = torch.tensor([0, 1, 5, 23, 24, 25, 40, 47, 48, 71])
    ours = trainer.frames.batch(frames)
    for row, index in enumerate(frames.tolist()):
        item = reference[index]
        normalized = trainer.preprocessor({k: item[k].unsqueeze(0) for k in delta_timestamps})
        for key in delta_timestamps:
            torch.testing.assert_close(ours[key][row], normalized[key][0].float(), rtol=0, atol=1e-6)
            assert torch.equal(ours[f"{key}_is_pad"][row], item[f"{key}_is_pad"]), (key, index)


def test_samples_start_where_lerobots_sampler_starts(dataset_root: Path, tmp_path: Path) -> None:
    from lerobot.datasets import EpisodeAwareSampler

    from lerobot_korr.scripts.train_base import BaseTrainer

    trainer = BaseTrainer(_cfg(dataset_root, tmp_path / "run"))
    sampler = EpisodeAwareSampler(
        [0, 24, 48], [24, 48, 72], drop_n_last_frames=trainer.cfg.policy.drop_n_last_frames, shuffle=False
    )
    assert sorted(trainer.frames.sample_indices.tolist()) == sorted(int(i) for i in sampler)
    assert len(trainer.frames) == 3 * (24 - trainer.cfg.policy.drop_n_last_frames)


def test_frames_refuse_bad_input() -> None:
    cols = {"action": torch.zeros(10, 2), "observation.state": torch.zeros(9, 2)}
    with pytest.raises(ValueError, match="differ in length"):
        InMemoryFrames(cols, [0], [10], {"action": [0]})
    cols = {"action": torch.zeros(10, 2)}
    with pytest.raises(ValueError, match="lacks.*observation.state"):
        InMemoryFrames(cols, [0], [10], {"action": [0], "observation.state": [0]})
    with pytest.raises(ValueError, match="no frame can start"):
        InMemoryFrames(cols, [0], [10], {"action": [0]}, drop_n_last_frames=10)


def test_epoch_sampler_covers_each_epoch_and_resumes() -> None:
    indices = torch.arange(10, 20)
    sampler = EpochSampler(indices, batch_size=4, seed=1)
    first = [sampler.next_batch() for _ in range(2)]
    state = sampler.state_dict()
    rest = [sampler.next_batch() for _ in range(3)]
    epoch0 = torch.cat([*first, rest[0][:2]])
    assert sorted(epoch0.tolist()) == list(range(10, 20))  # every frame once per epoch
    resumed = EpochSampler(indices, batch_size=4, seed=1)
    resumed.load_state_dict(state)
    for expected in rest:
        assert torch.equal(resumed.next_batch(), expected)
    with pytest.raises(ValueError, match="seed"):
        EpochSampler(indices, 4, seed=2).load_state_dict(state)


def test_ema_warms_up_and_averages() -> None:
    model = torch.nn.Linear(2, 1, bias=False)
    torch.nn.init.zeros_(model.weight)
    ema = EMA(model, power=1.0, max_decay=0.5)
    assert ema.decay() == 0.0  # the first update copies the weights
    with torch.no_grad():
        model.weight.fill_(4.0)
    ema.update(model)
    assert torch.allclose(ema.model.weight, torch.full((1, 2), 4.0))
    assert ema.decay() == 0.5
    with torch.no_grad():
        model.weight.fill_(0.0)
    ema.update(model)
    assert torch.allclose(ema.model.weight, torch.full((1, 2), 2.0))


def test_resumed_run_matches_uninterrupted(dataset_root: Path, tmp_path: Path) -> None:
    from lerobot_korr.scripts.train_base import BaseTrainer

    straight = BaseTrainer(_cfg(dataset_root, tmp_path / "straight"))
    straight.run()
    interrupted = BaseTrainer(_cfg(dataset_root, tmp_path / "resumed", steps=6))
    for _ in range(3):
        interrupted.train_step()
    interrupted.save()
    resumed = BaseTrainer(_cfg(dataset_root, tmp_path / "resumed", resume=True))
    assert resumed.step == 3
    resumed.run()
    last = "checkpoints/last"
    for part in ("pretrained_model/model.safetensors", "training_state/online_model.safetensors"):
        a = load_file(tmp_path / "straight" / last / part)
        b = load_file(tmp_path / "resumed" / last / part)
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=1e-6, msg=f"{part}:{key}")
    # The EMA is what is saved as the policy, and it differs from the online weights.
    ema = load_file(tmp_path / "straight" / last / "pretrained_model/model.safetensors")
    online = load_file(tmp_path / "straight" / last / "training_state/online_model.safetensors")
    assert any(not torch.equal(ema[k], online[k]) for k in ema)
    assert (tmp_path / "straight/checkpoints/last").resolve().name == "000006"
    rows = [json.loads(line) for line in (tmp_path / "straight/metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6]


def test_finished_run_trains_further_with_a_larger_steps(dataset_root: Path, tmp_path: Path) -> None:
    from lerobot_korr.scripts.train_base import BaseTrainer

    def cfg(out: Path, **overrides):
        c = _cfg(dataset_root, out, **overrides)
        c.policy.scheduler_warmup_steps = 2  # past the warm-up the 6- and 12-step cosines differ
        return c

    out = tmp_path / "run"
    BaseTrainer(cfg(out, steps=6)).run()
    with pytest.raises(ValueError, match="already at step 6"):
        BaseTrainer(cfg(out, steps=4, resume=True))
    further = BaseTrainer(cfg(out, steps=12, resume=True))
    assert further.step == 6
    # From its first update on, the rate is the 12-step schedule's at step 6, not the 6-step one's 0.
    sched = BaseTrainer(cfg(tmp_path / "fresh", steps=12)).scheduler
    expected = [base * fn(6) for base, fn in zip(sched.base_lrs, sched.lr_lambdas, strict=True)]
    assert expected[0] > 0.4 * sched.base_lrs[0]
    assert [g["lr"] for g in further.optimizer.param_groups] == pytest.approx(expected)
    further.run()
    assert (out / "checkpoints/last").resolve().name == "000012"
    assert json.loads((out / "train_base_config.json").read_text())["steps"] == 12
    legs = json.loads((out / "schedule_legs.json").read_text())
    assert legs == [{"steps": 6, "from_step": 0}, {"steps": 12, "from_step": 6}]
    rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [2, 4, 6, 8, 10, 12]


def test_resume_and_output_dir_errors(dataset_root: Path, tmp_path: Path) -> None:
    from lerobot_korr.scripts.train_base import BaseTrainer

    out = tmp_path / "run"
    BaseTrainer(_cfg(dataset_root, out, steps=2)).run()
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(FileExistsError, match="--resume=true"):
        BaseTrainer(_cfg(dataset_root, out, steps=2))
    with pytest.raises(ValueError, match="differs .* in: batch_size"):
        BaseTrainer(_cfg(dataset_root, out, steps=2, batch_size=4, resume=True))
    with pytest.raises(FileNotFoundError, match="no run"):
        BaseTrainer(_cfg(dataset_root, tmp_path / "empty", resume=True))
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing written was lost


def test_checkpoint_loads_as_a_diffusion_policy_and_korr_base(dataset_root: Path, tmp_path: Path) -> None:
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.scripts.train_base import BaseTrainer

    trainer = BaseTrainer(_cfg(dataset_root, tmp_path / "run", steps=2))
    path = trainer.run() / "pretrained_model"
    loaded = DiffusionPolicy.from_pretrained(path)
    ema = trainer.ema.model.state_dict()
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, ema[key])
    korr = KORRPolicy(KORRConfig(base_policy_path=str(path)))
    obs = {
        "observation.state": torch.randn(2, 16),
        "observation.environment_state": torch.randn(2, 42),
    }
    action = korr.select_action(obs)
    assert action.shape == (2, 10) and torch.isfinite(action).all()


def test_policy_flags_keep_lerobots_other_defaults() -> None:
    """`--policy.*` flags change only the fields they name; the rest are LeRobot's diffusion defaults,
    as with `lerobot-train --policy.type=diffusion` (what the README says the base was trained with)."""
    import draccus
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    from lerobot_korr.scripts.train_base import TrainBaseConfig

    args = ["--dataset.repo_id=local/x", "--policy.down_dims=[32,64,128]", "--policy.optimizer_lr=2e-4"]
    parsed = draccus.parse(config_class=TrainBaseConfig, args=args).policy
    stock = DiffusionConfig(down_dims=(32, 64, 128), optimizer_lr=2e-4)
    assert draccus.encode(parsed) == draccus.encode(stock)
    assert (parsed.horizon, parsed.n_action_steps, parsed.noise_scheduler_type) == (64, 32, "DDPM")
    unflagged = draccus.parse(config_class=TrainBaseConfig, args=args[:1]).policy
    assert draccus.encode(unflagged) == draccus.encode(DiffusionConfig())


@pytest.mark.slow
def test_checkpoint_is_what_lerobot_train_writes(dataset_root: Path, tmp_path: Path) -> None:
    """Stock lerobot-train on the same data and settings writes the same files, config and processors."""
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionPolicy

    from lerobot_korr.scripts.train_base import BaseTrainer

    ours = BaseTrainer(_cfg(dataset_root, tmp_path / "ours", steps=2)).run() / "pretrained_model"
    stock_out = tmp_path / "stock"
    cmd = [
        str(Path(sys.executable).with_name("lerobot-train")),
        "--policy.type=diffusion",
        "--policy.device=cpu",
        "--policy.push_to_hub=false",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset_root}",
        *TINY_UNET_FLAGS,
        "--policy.n_obs_steps=2",
        "--policy.horizon=16",
        "--policy.n_action_steps=8",
        "--policy.noise_scheduler_type=DDIM",
        "--policy.num_inference_steps=2",
        "--batch_size=8",
        "--steps=2",
        "--save_freq=2",
        "--env_eval_freq=0",
        "--num_workers=0",
        "--wandb.enable=false",
        "--seed=3",
        f"--output_dir={stock_out}",
    ]
    subprocess.run(cmd, check=True, capture_output=True, timeout=600)
    stock = stock_out / "checkpoints/last/pretrained_model"
    assert sorted(p.name for p in ours.iterdir()) == sorted(p.name for p in stock.iterdir())
    ours_cfg = json.loads((ours / "config.json").read_text())
    stock_cfg = json.loads((stock / "config.json").read_text())
    assert ours_cfg == stock_cfg
    for name in (p.name for p in stock.iterdir() if p.suffix == ".safetensors" and "processor" in p.name):
        a, b = load_file(ours / name), load_file(stock / name)
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(a[key], b[key])
    ours_policy, stock_policy = DiffusionPolicy.from_pretrained(ours), DiffusionPolicy.from_pretrained(stock)
    assert {k: v.shape for k, v in ours_policy.state_dict().items()} == {
        k: v.shape for k, v in stock_policy.state_dict().items()
    }
    train_cfg = json.loads((ours / "train_config.json").read_text())
    assert train_cfg["dataset"]["repo_id"] == REPO_ID and train_cfg["steps"] == 2


def test_sigterm_saves_a_checkpoint_that_resumes(dataset_root: Path, tmp_path: Path, spawn) -> None:
    """A run ended by SIGTERM (or a background run's ignored-SIGINT Ctrl-C) saves where it stopped; a
    second trainer on its directory meanwhile is refused."""
    import signal
    import time

    out = tmp_path / "run"
    cmd = [
        str(Path(sys.executable).with_name("lerobot-korr-train-base")),
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset_root}",
        *TINY_UNET_FLAGS,
        "--steps=100000",
        "--batch_size=4",
        "--save_freq=100000",
        "--log_freq=1",
        f"--output_dir={out}",
    ]
    log = tmp_path / "stderr.log"  # a file, not a pipe: an unread pipe fills and stalls the run
    with log.open("w") as stderr:
        proc = spawn(cmd, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
    metrics = out / "metrics.jsonl"
    deadline = time.monotonic() + 300
    while not (metrics.exists() and metrics.read_text().count("\n") >= 3):
        assert proc.poll() is None, log.read_text()[-2000:]
        assert time.monotonic() < deadline, "training never started"
        time.sleep(0.5)
    # A resume started while the run still trains is refused by the run lock, before it touches anything.
    second = subprocess.run([*cmd, "--resume=true"], capture_output=True, text=True, timeout=300)
    assert second.returncode == 1, second.stderr[-2000:]
    assert f"in use by another trainer (pid {proc.pid}" in second.stderr, second.stderr[-2000:]
    assert proc.poll() is None, log.read_text()[-2000:]  # the first run trains on
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=120)
    last = out / "checkpoints/last"
    assert last.is_symlink()
    saved_step = json.loads((last / "training_state/training_step.json").read_text())["step"]
    assert saved_step >= 3
    assert not list((out / "checkpoints").glob(".*tmp"))  # no half-written checkpoint left behind


def test_min_max_floor_widens_only_narrow_dimensions() -> None:
    import numpy as np
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature

    from lerobot_korr.imitation.stats import floor_min_max_range

    stats = {
        "observation.environment_state": {
            "min": np.array([0.30, 0.0500, 1.0]),
            "max": np.array([0.33, 0.0501, 1.0]),
        },
        "action": {"min": np.array([0.0]), "max": np.array([0.005])},
    }
    features = {
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (3,)),
        "action": PolicyFeature(FeatureType.ACTION, (1,)),
    }
    norm = {"ENV": NormalizationMode.MIN_MAX, "ACTION": NormalizationMode.IDENTITY}
    out = floor_min_max_range(stats, features, norm, 0.02)
    env = out["observation.environment_state"]
    np.testing.assert_allclose(env["min"], [0.30, 0.04005, 0.99])  # a 3 cm range stays; the others get 2 cm
    np.testing.assert_allclose(env["max"], [0.33, 0.06005, 1.01])
    np.testing.assert_array_equal(out["action"]["max"], [0.005])  # not MIN_MAX: untouched
    np.testing.assert_array_equal(stats["observation.environment_state"]["max"], [0.33, 0.0501, 1.0])
    assert floor_min_max_range(stats, features, norm, 0.0)["observation.environment_state"]["min"][1] == 0.05
    with pytest.raises(ValueError, match="floor"):
        floor_min_max_range(stats, features, norm, -1.0)
    with pytest.raises(KeyError, match="action"):
        floor_min_max_range({}, features, {"ACTION": NormalizationMode.MIN_MAX}, 0.02)


def test_trainer_saves_floored_stats_for_a_normalized_env_state(dataset_root: Path, tmp_path: Path) -> None:
    """With ENV in the normalization mapping and a floor, the saved preprocessor normalizes
    `observation.environment_state` with stats whose every range is at least the floor."""
    from lerobot.configs.types import NormalizationMode

    from lerobot_korr.scripts.train_base import BaseTrainer

    cfg = _cfg(dataset_root, tmp_path / "run", steps=2, min_max_range_floor=100.0)
    cfg.policy.normalization_mapping = {**cfg.policy.normalization_mapping, "ENV": NormalizationMode.MIN_MAX}
    path = BaseTrainer(cfg).run() / "pretrained_model"
    saved = load_file(next(path.glob("policy_preprocessor_step_*_normalizer_processor.safetensors")))
    span = saved["observation.environment_state.max"] - saved["observation.environment_state.min"]
    assert torch.all(span >= 100.0 - 1e-3)  # far wider than the synthetic data spans
    assert json.loads((path / "config.json").read_text())["normalization_mapping"]["ENV"] == "MIN_MAX"
