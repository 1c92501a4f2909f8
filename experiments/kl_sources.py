"""Where a PPO update's KL comes from: the actor's head, or the input the dynamics model hands it.

KORR's actor reads z' = A g(x) + B a_base, and the same optimizer steps that train the actor also move
g, A and B (by the Koopman loss and, unless `detach_dynamics_from_rl`, by the RL gradient). Any change of
z' changes the residual's mean on the very states the rollout sampled, and with a small fixed std a small
shift of the mean is a large KL, so the `target_kl` stop can end an update after a few epochs although the
actor head itself hardly moved. This script measures that on one real rollout of a checkpoint:

    python experiments/kl_sources.py --checkpoint=runs/resip_vs_korr/korr/checkpoints/000040 \\
        --epochs=10 --output=results/resip_vs_korr/kl_sources_korr.json

It restores the checkpoint as `--resume` would (policy, optimizer moments, RNG, learning rate), collects
the rollout the run's next iteration collects (given the run's train_config.json instead, it builds the
run's fresh policy and collects its first rollout), and then, from the same start, runs `--epochs` PPO epochs
without the KL stop in each mode:

    as_trained            the run's own config
    no_dynamics_loss      dynamics_coef = 0: only the RL gradient moves g, A, B
    detached              detach_dynamics_from_rl (the paper's "w/o bkp"): only the Koopman loss moves them
    frozen_dynamics       both: only the actor head (and the critic) learn, as in ResiP

After every epoch, on the whole rollout: PPO's approx KL against the rollout's log-probs, and the mean
shift of the residual in units of its std, split into the part the head's change makes on the old input
and the part the input's change makes through the old head (and, for Koopman, the input change from the
lift g against that from the operator A, B). Dynamics without parameters (ResiP) run `as_trained` only.
"""

from __future__ import annotations

import argparse
import copy
import tempfile
import time
from pathlib import Path
from typing import Any

MODES = {
    "as_trained": {},
    "no_dynamics_loss": {"dynamics_coef": 0.0},
    "detached": {"detach": True},
    "frozen_dynamics": {"dynamics_coef": 0.0, "detach": True},
}


def restored_trainer(source: Path, workdir: Path, make_env: Any = None) -> Any:
    """A Trainer set up as `--resume` sets it up from the checkpoint folder `source` (policy, optimizer
    moments, RNG), or as a new run starts from the train config file `source`; it writes only into
    `workdir`."""
    from lerobot_korr.rl.checkpoint import CHECKPOINTS_DIR, PRETRAINED_DIR
    from lerobot_korr.rl.config import TRAIN_CONFIG_NAME, KORRTrainConfig
    from lerobot_korr.rl.trainer import Trainer

    fresh = source.is_file()
    if fresh:
        cfg = KORRTrainConfig.load(source)
    else:
        checkpoints = workdir / CHECKPOINTS_DIR
        checkpoints.mkdir(parents=True)
        (checkpoints / source.name).symlink_to(source.resolve())
        (checkpoints / "last").symlink_to(source.name)
        cfg = KORRTrainConfig.load(source / PRETRAINED_DIR / TRAIN_CONFIG_NAME)
    cfg.output_dir = workdir
    cfg.resume = not fresh
    trainer = Trainer(cfg, make_env=make_env)
    trainer.setup()
    return trainer


def collect_rollout(trainer: Any) -> Any:
    from tqdm import tqdm

    cfg = trainer.cfg
    buffer = trainer.new_buffer()
    trainer.collector.reset(seed=trainer.reset_seed(trainer.iteration))
    with tqdm(total=cfg.batch_size, unit="step", desc=f"rollout of iteration {trainer.iteration + 1}") as bar:
        trainer.collector.collect(buffer, on_step=bar.update)
    return buffer


def _drift(old: Any, new: Any, batch: Any) -> dict[str, float]:
    """KL and mean shifts of `new` against `old` on the rollout's (x, a_base, residual)."""
    import torch

    with torch.no_grad():
        std = new.actor_log_std.exp()
        f_old, f_new = old.actor_input(batch.x, batch.a_base), new.actor_input(batch.x, batch.a_base)
        m_old = old.actor_mean(f_old)
        out = new.get_action_and_value(batch.x, batch.a_base, residual=batch.residual)
        log_ratio = out.log_prob - batch.log_prob
        row = {
            "approx_kl": float(((log_ratio.exp() - 1) - log_ratio).mean()),
            "mean_shift_over_std": float(((out.mean - m_old).abs() / std).mean()),
            "from_head": float(((new.actor_mean(f_old) - m_old).abs() / std).mean()),
            "from_input": float(((old.actor_mean(f_new) - m_old).abs() / std).mean()),
            # The scale of what the head reads: one Adam step moves a first-layer pre-activation by up to
            # lr times the sum of its inputs' magnitudes.
            "input_rms": float(f_old.pow(2).mean().sqrt()),
            "input_relative_change": float((f_new - f_old).norm(dim=-1).mean() / f_old.norm(dim=-1).mean()),
            "dynamics_loss": float(
                new.dynamics_loss(batch.x, batch.a_exe, batch.x_next, batch.dynamics_mask)
            ),
        }
        dyn_old, dyn_new = old.dynamics, new.dynamics
        if hasattr(dyn_old, "lift") and hasattr(dyn_old, "operator"):
            z_old, z_new = dyn_old.lift(batch.x), dyn_new.lift(batch.x)
            by_lift = dyn_old.operator(z_new, batch.a_base) - dyn_old.operator(z_old, batch.a_base)
            by_operator = dyn_new.operator(z_old, batch.a_base) - dyn_old.operator(z_old, batch.a_base)
            scale = f_old.norm(dim=-1).mean()
            row["input_change_from_lift"] = float(by_lift.norm(dim=-1).mean() / scale)
            row["input_change_from_operator"] = float(by_operator.norm(dim=-1).mean() / scale)
    return row


def _run_mode(trainer: Any, buffer: Any, batch: Any, mode: dict[str, Any], epochs: int) -> list[dict]:
    import torch

    from lerobot_korr.rl.update import make_optimizers, ppo_update, set_learning_rates

    policy = copy.deepcopy(trainer.policy)
    policy.config.detach_dynamics_from_rl = bool(mode.get("detach", policy.config.detach_dynamics_from_rl))
    cfg = copy.deepcopy(trainer.cfg)
    cfg.ppo.dynamics_coef = mode.get("dynamics_coef", cfg.ppo.dynamics_coef)
    cfg.ppo.update_epochs, cfg.ppo.target_kl = 1, None
    opt = make_optimizers(policy, cfg)
    # The run's Adam moments: a fresh optimizer's first steps are far larger than the run's.
    opt.actor.load_state_dict(trainer.opt.actor.state_dict())
    opt.critic.load_state_dict(trainer.opt.critic.state_dict())
    set_learning_rates(opt, cfg, trainer.iteration)
    generator = torch.Generator().manual_seed(trainer.cfg.seed + trainer.iteration)
    rows = []
    for epoch in range(1, epochs + 1):
        ppo_update(policy, buffer, opt, cfg, generator)
        rows.append({"epoch": epoch, **_drift(trainer.policy, policy, batch)})
    return rows


def kl_sources(checkpoint: Path, epochs: int, make_env: Any = None) -> dict[str, Any]:
    """The record of `main`. `checkpoint` is a checkpoint folder, or a run's train_config.json for its
    first update (a fresh policy, as the run's seed builds it); `make_env` replaces the env factory."""
    import torch

    from lerobot_korr.rl.evaluation import git_revision, machine_description, policy_fingerprint

    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="kl_sources_") as tmp:
        trainer = restored_trainer(checkpoint, Path(tmp), make_env)
        if trainer.iteration >= trainer.cfg.num_iterations:
            trainer.close()
            raise ValueError(
                f"{checkpoint} is the run's last iteration ({trainer.iteration} of "
                f"{trainer.cfg.num_iterations}): no update follows it (its learning rate is 0); pick an "
                "earlier checkpoint"
            )
        try:
            buffer = collect_rollout(trainer)
        finally:
            trainer.close()
        batch = next(buffer.minibatches(1, torch.Generator().manual_seed(0)))
        has_parameters = any(True for _ in trainer.policy.dynamics_parameters())
        modes = MODES if has_parameters else {"as_trained": {}}
        results = {name: _run_mode(trainer, buffer, batch, mode, epochs) for name, mode in modes.items()}
        cfg = trainer.cfg
    return {
        "checkpoint": str(checkpoint),
        # Which weights these are, wherever the folder was copied to.
        "policy_sha256": None
        if checkpoint.is_file()
        else policy_fingerprint(checkpoint / "pretrained_model"),
        "iteration": trainer.iteration,
        "dynamics": cfg.policy.dynamics,
        "koopman_operator": cfg.policy.koopman_operator,
        "target_kl": cfg.ppo.target_kl,
        "lr_actor_schedule_iteration": trainer.iteration,
        "rollout_rows": int(batch.x.shape[0]),
        "std": [float(s) for s in trainer.policy.actor_log_std.exp()],
        "modes": results,
        "wall_s": round(time.perf_counter() - t0, 1),
        "git_revision": git_revision(Path(__file__).resolve().parents[1]),
        "machine": machine_description(),
    }


def table(record: dict[str, Any]) -> str:
    first = next(iter(record["modes"].values()))[0]
    lines = [
        f"`{record['checkpoint']}` (dynamics={record['dynamics']}, iteration {record['iteration']}); "
        f"the run's KL stop is at {record['target_kl']}.",
        f"The actor's input has an RMS of {first['input_rms']:.3g} per entry on the rollout.",
        "",
        "| mode | epoch | approx KL | mean shift / std | from head | from input | input change |",
        "|---|---|---|---|---|---|---|",
    ]
    for mode, rows in record["modes"].items():
        for row in rows:
            if row["epoch"] in (1, 2, 5) or row is rows[-1]:
                lines.append(
                    f"| {mode} | {row['epoch']} | {row['approx_kl']:.3f} | "
                    f"{row['mean_shift_over_std']:.3f} | {row['from_head']:.3f} | {row['from_input']:.3f} | "
                    f"{row['input_relative_change']:.4f} |"
                )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--checkpoint",
        type=Path,
        required=True,
        help="a run's checkpoints/<iteration> folder, or its train_config.json for the run's first update",
    )
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--output", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.epochs < 1:
        parser.error(f"--epochs must be >= 1, got {args.epochs}")
    if not (args.checkpoint.is_file() or (args.checkpoint / "training_state").is_dir()):
        parser.error(
            f"{args.checkpoint} is neither a checkpoint folder (with a training_state/) nor a train "
            "config file"
        )
    record = kl_sources(args.checkpoint, args.epochs)
    from lerobot_korr.rl.evaluation import write_json_record

    write_json_record(args.output, record)
    args.output.with_suffix(".md").write_text(table(record) + "\n")
    print(table(record))
    print(f"wrote {args.output} and {args.output.with_suffix('.md')}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
