#!/usr/bin/env python
"""`lerobot-korr-train`: refine a pretrained LeRobot chunking policy online with a `korr` residual, by
PPO (Algorithm 1 of the KORR paper, the default) or by the off-policy TD3 (`--algorithm=td3`, ResFiT's
residual TD3 with demonstrations in its replay), in the style of `lerobot-train`.

Examples::

    lerobot-korr-train --policy.type=korr --policy.base_policy_path=outputs/dp_one_leg/pretrained_model \\
        --env.type=furniture --env.task=one_leg --env.randomness=low --num_envs=16 --num_workers=2

    lerobot-korr-train --config_path=configs/train/korr_one_leg_low.yaml \\
        --policy.base_policy_path=<repo or dir> --policy.dynamics=none        # the ResiP baseline

    lerobot-korr-train --config_path=configs/train/korr_one_leg_low.yaml \\
        --policy.base_policy_path=<repo or dir> --output_dir=outputs/run1 --resume=true

    lerobot-korr-train --policy.path=<korr save: repo or dir> --env.type=furniture --env.task=one_leg \\
        --output_dir=outputs/run2          # a new run from a save's weights and config

The off-policy learner, on the same policy (its actor squashes: a_base + action_scale * tanh(mu)), with
the demos the base was trained on relabelled with the base's own actions in its replay::

    lerobot-korr-train --config_path=configs/train/korr_one_leg_low.yaml --algorithm=td3 \
        --policy.base_policy_path=<repo or dir> --policy.residual_squash=tanh \
        --td3.demo_datasets='[outputs/datasets/furniture_one_leg_low]' --torch_num_threads=1

On several processes (one per GPU, or per group of CPU cores), on one machine or many, the same command
under a torch.distributed launcher (PPO only: td3 refuses a launch of several processes); `--num_envs`
stays the total::

    torchrun --nproc_per_node 2 $(which lerobot-korr-train) --config_path=... --num_envs=32
    accelerate launch --multi_gpu --num_processes 8 --num_machines 2 --machine_rank 0 \
        --main_process_ip 10.0.0.1 $(which lerobot-korr-train) --config_path=... --policy.device=cuda

`--wandb.enable=true` logs to Weights & Biases; `--policy.push_to_hub=true --policy.repo_id=<user/name>`
uploads the best refined policy at the end (load it with `lerobot-eval --policy.path=<user/name>`).
Exit status: 0 when the run finished, 130 when it was stopped by Ctrl-C (after saving a checkpoint),
1 on an error (non-finite loss or observation, mismatched features, unwritable output, a lost process).
"""

import logging
import os
import sys

from lerobot.configs import parser

import lerobot_korr  # noqa: F401  (registers the `korr` policy and the `furniture` env with draccus)
from lerobot_korr.rl.checkpoint import CheckpointError
from lerobot_korr.rl.config import KORRTrainConfig
from lerobot_korr.rl.distributed import RankFailure
from lerobot_korr.rl.features import FeatureMismatchError
from lerobot_korr.rl.rollout import NonFiniteError
from lerobot_korr.rl.trainer import TrainResult, train

EXIT_INTERRUPTED = 130


@parser.wrap()
def train_cli(cfg: KORRTrainConfig) -> TrainResult:  # a real annotation: parser.wrap reads it
    return train(cfg)


def main() -> int:
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot.utils.utils import init_logging

    # Under a launcher only rank 0 logs (RANK is in the environment before the process group forms).
    init_logging(console_level="INFO" if os.environ.get("RANK", "0") == "0" else "WARNING")
    register_third_party_plugins()
    try:
        result = train_cli()
    except (NonFiniteError, FeatureMismatchError, CheckpointError, FileExistsError, RankFailure) as e:
        logging.error("%s: %s", type(e).__name__, e)
        return 1
    except ValueError as e:
        # Config errors (invalid fields, a resume that changes a shape-defining field) read best alone.
        logging.error("%s", e)
        return 1
    if result.interrupted:
        logging.warning(
            "Stopped after iteration %d; checkpoint %s. Continue with the same command and --resume=true.",
            result.iterations,
            result.last_checkpoint,
        )
        return EXIT_INTERRUPTED
    logging.info(
        "Done: %d iterations, %d env steps, best eval success %.3f (%s)",
        result.iterations,
        result.env_steps,
        result.best_success,
        result.best_dir,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
