"""Train the frozen base: LeRobot's diffusion policy on a furniture dataset, fed from memory.

    lerobot-korr-train-base --dataset.repo_id=local/one_leg_low200 \\
        --dataset.root=outputs/datasets/one_leg_low200 --output_dir=outputs/base/one_leg_low \\
        --policy.down_dims='[64,128,256]' --steps=60000 --batch_size=128
    # the same command with --resume=true continues a killed run; with a larger --steps as well it
    # trains a finished run further (the cosine schedule is rebuilt for the new total)

It writes what `lerobot-train` writes, in the same layout: `checkpoints/<step>/pretrained_model`
(the policy's `config.json`, `model.safetensors`, saved pre/post-processors and `train_config.json`)
and `checkpoints/<step>/training_state` (optimizer, scheduler, RNG, step), with `checkpoints/last`
pointing at the newest. The policy is LeRobot's own `DiffusionPolicy`, built with LeRobot's
factories (`make_policy`, `make_pre_post_processors`, `make_optimizer_and_scheduler`), and each
step is `lerobot-train`'s update: forward, backward, gradient clipping, optimizer and scheduler.

What differs: the dataset is read into memory once and normalized once (`imitation/frames.py`),
so a step is model compute only; and with `--ema.enable=true` (the default) the saved
`model.safetensors` holds the exponential moving average of the weights, as Chi et al.'s
diffusion policy is evaluated; the online weights go to `training_state/`. A checkpoint loads
with `DiffusionPolicy.from_pretrained` or `--policy.base_policy_path=<pretrained_model>` like any
other.
"""

import contextlib
import json
import logging
import os
import shutil
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import torch
from lerobot.configs.default import DatasetConfig
from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig
from safetensors.torch import load_file, save_file
from tqdm import tqdm

from lerobot_korr.imitation.ema import EMA
from lerobot_korr.imitation.frames import EpochSampler, InMemoryFrames
from lerobot_korr.imitation.stats import floor_min_max_range
from lerobot_korr.rl.checkpoint import RUN_LOCK_NAME, CheckpointError, lock_run_dir

CHECKPOINTS = "checkpoints"
PRETRAINED = "pretrained_model"
TRAINING_STATE = "training_state"
RUN_CONFIG = "train_base_config.json"
ONLINE_WEIGHTS = "online_model.safetensors"
LOOP_STATE = "loop_state.json"
STEPS_RECORD = "schedule_legs.json"


@dataclass
class EMAConfig:
    # Save the exponential moving average of the weights as the policy (the online weights stay in
    # training_state/ for resuming).
    enable: bool = True
    # Decay warm-up `1 - (1 + step) ** -power`, capped at max_decay (Chi et al.'s values).
    power: float = 0.75
    max_decay: float = 0.9999


@dataclass
class TrainBaseConfig:
    dataset: DatasetConfig
    # LeRobot's diffusion config with LeRobot's defaults (horizon 64, 32 actions a chunk, DDPM with
    # 100 steps, U-Net 512/1024/2048): `--policy.down_dims`, `--policy.horizon`, ... override them, as
    # with `lerobot-train --policy.type=diffusion`. (draccus builds a nested config afresh from its
    # class defaults once any `--policy.*` flag is given, so other defaults here would silently
    # vanish.) Its optimizer and scheduler presets are used, as lerobot-train does by default.
    policy: DiffusionConfig = field(default_factory=DiffusionConfig)
    output_dir: Path = Path("outputs/base/one_leg_low")
    steps: int = 60_000
    batch_size: int = 128
    seed: int = 1000
    save_freq: int = 5_000
    log_freq: int = 200
    # Continue from output_dir/checkpoints/last with the same configuration. `steps` alone may differ:
    # a larger value trains a finished run further. LeRobot's cosine schedule is a function of the
    # total, so the learning rate continues from where the new schedule stands at the resumed step
    # (a warm restart: half the peak when the total doubles).
    resume: bool = False
    ema: EMAConfig = field(default_factory=EMAConfig)
    # Threads for torch; 0 keeps torch's default (one per core). Use 1 when other work shares the
    # machine: OpenMP threads that spin for a busy core slow each step several times over.
    torch_num_threads: int = 0
    # Widen every MIN_MAX-normalized dimension's [min, max] to at least this range (in the feature's
    # units) before it is saved with the processors; 0 keeps the dataset's stats, as lerobot-train does.
    # Matters once `--policy.normalization_mapping` normalizes ENV (LeRobot's diffusion default leaves
    # `observation.environment_state` raw): see lerobot_korr/imitation/stats.py.
    min_max_range_floor: float = 0.0


def _config_record(cfg: TrainBaseConfig) -> dict:
    """What must match between a run and its resume (not the bookkeeping flags)."""
    record = json.loads(json.dumps(draccus.encode(cfg), default=str))
    for key in ("resume", "save_freq", "log_freq", "torch_num_threads", "output_dir"):
        record.pop(key, None)
    # LeRobot picks the video decoder from what is installed; a low-dimensional run never decodes video.
    record.get("dataset", {}).pop("video_backend", None)
    return record


def _pipeline_config(cfg: TrainBaseConfig):
    """lerobot-train's own config for this run, so the checkpoint carries a standard train_config.json."""
    from lerobot.configs.train import TrainPipelineConfig

    train_cfg = TrainPipelineConfig(
        dataset=cfg.dataset,
        policy=cfg.policy,
        output_dir=cfg.output_dir,
        steps=cfg.steps,
        batch_size=cfg.batch_size,
        seed=cfg.seed,
        num_workers=0,
        save_freq=cfg.save_freq,
        log_freq=cfg.log_freq,
        env_eval_freq=0,
    )
    train_cfg.optimizer = cfg.policy.get_optimizer_preset()
    train_cfg.scheduler = cfg.policy.get_scheduler_preset()
    return train_cfg


def _write_atomically(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


@contextlib.contextmanager
def _signals_held():
    """A second Ctrl-C or SIGTERM while the checkpoint is written must not leave it half-written."""
    previous = {sig: signal.signal(sig, signal.SIG_IGN) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


class BaseTrainer:
    """One run: the dataset in memory, the policy, its optimizer, checkpoints in lerobot-train's layout."""

    def __init__(self, cfg: TrainBaseConfig) -> None:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
        from lerobot.optim.factory import make_optimizer_and_scheduler
        from lerobot.policies.factory import make_policy, make_pre_post_processors
        from lerobot.utils.random_utils import set_seed

        self.cfg = cfg
        if cfg.steps < 1 or cfg.batch_size < 1:
            raise ValueError(f"steps and batch_size must be positive, got {cfg.steps} and {cfg.batch_size}")
        if cfg.policy.image_features:
            raise ValueError(
                "lerobot-korr-train-base trains low-dimensional policies; use lerobot-train for images"
            )
        if cfg.torch_num_threads > 0:
            torch.set_num_threads(cfg.torch_num_threads)
        self.checkpoints = Path(cfg.output_dir) / CHECKPOINTS
        self._check_output_dir()
        set_seed(cfg.seed)

        dataset = LeRobotDataset(cfg.dataset.repo_id, root=cfg.dataset.root, episodes=cfg.dataset.episodes)
        self.policy = make_policy(cfg.policy, ds_meta=dataset.meta)
        stats = floor_min_max_range(
            dataset.meta.stats,
            {**cfg.policy.input_features, **cfg.policy.output_features},
            cfg.policy.normalization_mapping,
            cfg.min_max_range_floor,
        )
        self.preprocessor, self.postprocessor = make_pre_post_processors(cfg.policy, dataset_stats=stats)
        self.frames = InMemoryFrames.for_policy(dataset, cfg.policy, self.preprocessor)
        self.num_episodes = dataset.meta.total_episodes
        self.train_cfg = _pipeline_config(cfg)
        self.optimizer, self.scheduler = make_optimizer_and_scheduler(self.train_cfg, self.policy)
        self.sampler = EpochSampler(self.frames.sample_indices, cfg.batch_size, cfg.seed)
        self.ema = EMA(self.policy, cfg.ema.power, cfg.ema.max_decay) if cfg.ema.enable else None
        self.step = 0
        if cfg.resume and (self.checkpoints / "last").exists():
            self._load(self.checkpoints / "last")

    def _check_output_dir(self) -> None:
        out = Path(self.cfg.output_dir)
        record = out / RUN_CONFIG
        if self.cfg.resume:
            if not record.exists():
                raise FileNotFoundError(
                    f"--resume=true but {out} holds no run of lerobot-korr-train-base ({RUN_CONFIG} missing)"
                )
            saved = json.loads(record.read_text())
            now = _config_record(self.cfg)
            diff = sorted(k for k in set(saved) | set(now) if k != "steps" and saved.get(k) != now.get(k))
            if diff:
                raise ValueError(
                    f"--resume=true with a configuration that differs from the run in {out} in: "
                    f"{', '.join(diff)}. Resume with the original flags, or start a new --output_dir."
                )
            done = self._saved_step()
            if self.cfg.steps < done:
                raise ValueError(
                    f"--steps={self.cfg.steps} but the run in {out} is already at step {done}: "
                    f"pass --steps of at least {done} to resume it"
                )
            if saved.get("steps") != self.cfg.steps:
                _write_atomically(record, json.dumps(now, indent=2))
            self._record_legs(out, first_total=saved.get("steps"), resumed_at=done)
        elif out.exists() and any(p.name != RUN_LOCK_NAME for p in out.iterdir()):
            raise FileExistsError(
                f"{out} already holds files; pass --resume=true to continue that run, "
                "or choose a new --output_dir"
            )
        else:
            out.mkdir(parents=True, exist_ok=True)
            _write_atomically(record, json.dumps(_config_record(self.cfg), indent=2))
            self._record_legs(out, first_total=self.cfg.steps, resumed_at=0)

    def _record_legs(self, out: Path, first_total: int, resumed_at: int) -> None:
        """Each total the run was trained towards and the step it took over at: how its schedule went."""
        path = out / STEPS_RECORD
        if path.exists():
            legs = json.loads(path.read_text())
        else:  # a run from before this record: its first leg is the total it was started with
            legs = [{"steps": first_total, "from_step": 0}]
        if legs[-1]["steps"] != self.cfg.steps:
            legs.append({"steps": self.cfg.steps, "from_step": resumed_at})
        _write_atomically(path, json.dumps(legs, indent=2))

    def _saved_step(self) -> int:
        from lerobot.common.train_utils import load_training_step

        last = self.checkpoints / "last"
        return load_training_step(last / TRAINING_STATE) if last.exists() else 0

    # --- the update: lerobot-train's update_policy, on an in-memory batch --------------------
    def train_step(self) -> dict[str, float]:
        batch = self.frames.batch(self.sampler.next_batch())
        self.policy.train()
        loss, _ = self.policy.forward(batch)
        loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(
            self.policy.parameters(), self.train_cfg.optimizer.grad_clip_norm, error_if_nonfinite=False
        )
        self.optimizer.step()
        self.optimizer.zero_grad()
        if self.scheduler is not None:
            self.scheduler.step()
        if self.ema is not None:
            self.ema.update(self.policy)
        self.step += 1
        return {
            "loss": loss.item(),
            "grad_norm": grad_norm.item(),
            "lr": self.optimizer.param_groups[0]["lr"],
        }

    # --- checkpoints -------------------------------------------------------------------------------
    def save(self) -> Path:
        """Write checkpoints/<step> beside a temporary name, then move it and `last` into place."""
        from lerobot.common.train_utils import get_step_identifier, save_training_state

        name = get_step_identifier(self.step, self.cfg.steps)
        final = self.checkpoints / name
        tmp = self.checkpoints / f".{name}.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        pretrained = tmp / PRETRAINED
        evaluated = self.ema.model if self.ema is not None else self.policy
        evaluated.save_pretrained(pretrained)
        self.train_cfg.save_pretrained(pretrained)
        self.preprocessor.save_pretrained(pretrained)
        self.postprocessor.save_pretrained(pretrained)
        save_training_state(tmp, self.step, self.optimizer, self.scheduler)
        state_dir = tmp / TRAINING_STATE
        save_file(
            {k: v.contiguous() for k, v in self.policy.state_dict().items()}, state_dir / ONLINE_WEIGHTS
        )
        loop = {
            "step": self.step,
            "sampler": self.sampler.state_dict(),
            "ema_step": self.ema.step if self.ema else 0,
        }
        (state_dir / LOOP_STATE).write_text(json.dumps(loop))
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        link_tmp = self.checkpoints / ".last.tmp"
        if link_tmp.is_symlink() or link_tmp.exists():
            link_tmp.unlink()
        link_tmp.symlink_to(name)
        os.replace(link_tmp, self.checkpoints / "last")
        return final

    def _load(self, checkpoint: Path) -> None:
        from lerobot.common.train_utils import load_training_state

        checkpoint = checkpoint.resolve()
        state_dir = checkpoint / TRAINING_STATE
        self.policy.load_state_dict(load_file(state_dir / ONLINE_WEIGHTS))
        step, self.optimizer, self.scheduler = load_training_state(checkpoint, self.optimizer, self.scheduler)
        if hasattr(self.scheduler, "lr_lambdas"):
            # The saved rate belongs to the saved total; a run trained further takes the new schedule's
            # rate at this step from its first update on (the same value when the total is unchanged).
            rates = [
                base * fn(self.scheduler.last_epoch)
                for base, fn in zip(self.scheduler.base_lrs, self.scheduler.lr_lambdas, strict=True)
            ]
            for group, rate in zip(self.optimizer.param_groups, rates, strict=True):
                group["lr"] = rate
            self.scheduler._last_lr = rates
        loop = json.loads((state_dir / LOOP_STATE).read_text())
        self.sampler.load_state_dict(loop["sampler"])
        if self.ema is not None:
            from safetensors.torch import load_model

            load_model(self.ema.model, checkpoint / PRETRAINED / "model.safetensors")
            self.ema.step = int(loop["ema_step"])
        self.step = step
        logging.info("Resumed from %s at step %d", checkpoint, step)

    # --- the run -------------------------------------------------------------------------------
    def run(self) -> Path | None:
        cfg = self.cfg
        metrics_path = Path(cfg.output_dir) / "metrics.jsonl"
        last_saved = None
        n_params = sum(p.numel() for p in self.policy.parameters())
        logging.info(
            "%d episodes, %d training windows, %.2fM parameters; steps %d..%d, batch %d",
            self.num_episodes,
            len(self.frames),
            n_params / 1e6,
            self.step,
            cfg.steps,
            cfg.batch_size,
        )
        start, window = time.perf_counter(), []
        bar = tqdm(total=cfg.steps, initial=self.step, desc="train base", unit="step", dynamic_ncols=True)
        try:
            while self.step < cfg.steps:
                metrics = self.train_step()
                window.append(metrics["loss"])
                bar.update(1)
                if self.step % cfg.log_freq == 0 or self.step == cfg.steps:
                    record = {
                        "step": self.step,
                        "epoch": self.step * cfg.batch_size / len(self.frames),
                        "loss": sum(window) / len(window),
                        "grad_norm": metrics["grad_norm"],
                        "lr": metrics["lr"],
                        "wall_s": time.perf_counter() - start,
                    }
                    window = []
                    with metrics_path.open("a") as f:
                        f.write(json.dumps(record) + "\n")
                    bar.set_postfix(loss=f"{record['loss']:.4f}", epoch=f"{record['epoch']:.1f}")
                if self.step % cfg.save_freq == 0 or self.step == cfg.steps:
                    last_saved = self.save()
        except KeyboardInterrupt:
            logging.warning("Interrupted at step %d: saving a checkpoint to resume from", self.step)
            with _signals_held():
                last_saved = self.save()
        finally:
            bar.close()
        return last_saved


def _interrupt(signum: int, frame) -> None:
    raise KeyboardInterrupt(signal.Signals(signum).name)


def train(cfg: TrainBaseConfig) -> Path | None:
    """Build the trainer and run it while holding `output_dir`'s run lock: a second trainer on the same
    directory (a `--resume=true` started while the run still trains) is refused before it reads or writes
    anything, instead of interleaving its checkpoints and metrics with the first one's."""
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    lock = lock_run_dir(out)
    try:
        return BaseTrainer(cfg).run()
    finally:
        lock.close()


def main() -> None:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    # A run started in the background ignores SIGINT, and session ends send SIGTERM: both save and stop.
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)
    import lerobot_korr  # noqa: F401 - registers the furniture env and korr policy with LeRobot

    cfg = draccus.parse(config_class=TrainBaseConfig)
    try:
        path = train(cfg)
    except (CheckpointError, FileExistsError) as e:  # a busy or occupied output_dir: the message says why
        logging.error("%s: %s", type(e).__name__, e)
        raise SystemExit(1) from None
    if path is not None:
        print(f"checkpoint: {path / PRETRAINED}")


if __name__ == "__main__":
    main()
