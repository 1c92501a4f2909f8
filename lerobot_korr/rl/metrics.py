"""Per-iteration metrics: JSONL and CSV files in the run directory, optional Weights & Biases, and the final
PNG of success rate and return against env steps."""

from __future__ import annotations

import csv
import json
import logging
import math
import os
from pathlib import Path
from typing import Any

METRICS_JSONL = "metrics.jsonl"
METRICS_CSV = "metrics.csv"
CURVE_PNG = "training_curve.png"

# The CSV has a fixed header so that rows with and without evaluation line up; JSONL holds every key.
CSV_COLUMNS = (
    "iteration",
    "env_steps",
    "time_s",
    "rollout_sps",
    "update_s",
    "train/episodes",
    "train/success_rate",
    "train/return",
    "train/episode_length",
    "loss/policy",
    "loss/value",
    "loss/entropy",
    "loss/dynamics",
    "dynamics/spectral_radius_a",
    "dynamics/relative_error",
    "ppo/approx_kl",
    "ppo/clip_fraction",
    "ppo/explained_variance",
    "ppo/epochs",
    "lr/actor",
    "lr/critic",
    "eval/success_rate",
    "eval/return",
    "eval_disturbed/success_rate",
    "eval_disturbed/return",
    "memory/trainer_rss_mb",
    "memory/workers_rss_mb",
)


def _clean(value: Any) -> Any:
    # JSON has no NaN; null marks "not measured" (e.g. no episode finished this iteration).
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class MetricsWriter:
    """Appends one row per iteration to `metrics.jsonl` and `metrics.csv`.

    On resume, rows past the checkpoint's iteration (written after the checkpoint by the interrupted run)
    are dropped first, so the files read as one uninterrupted run.
    """

    def __init__(self, output_dir: Path, resume_from_iteration: int | None = None) -> None:
        self.jsonl_path = Path(output_dir) / METRICS_JSONL
        self.csv_path = Path(output_dir) / METRICS_CSV
        self.rows: list[dict[str, Any]] = []
        if resume_from_iteration is not None and self.jsonl_path.exists():
            with open(self.jsonl_path) as f:
                for line in f:
                    if line.strip():
                        row = json.loads(line)
                        if row["iteration"] <= resume_from_iteration:
                            self.rows.append(row)
        self._rewrite()

    def _rewrite(self) -> None:
        tmp_jsonl, tmp_csv = self.jsonl_path.with_suffix(".jsonl.tmp"), self.csv_path.with_suffix(".csv.tmp")
        with open(tmp_jsonl, "w") as f:
            for row in self.rows:
                f.write(json.dumps(row) + "\n")
        with open(tmp_csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            writer.writeheader()
            for row in self.rows:
                writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in CSV_COLUMNS})
        os.replace(tmp_jsonl, self.jsonl_path)
        os.replace(tmp_csv, self.csv_path)

    def write(self, row: dict[str, Any]) -> None:
        row = {k: _clean(v) for k, v in row.items()}
        self.rows.append(row)
        with open(self.jsonl_path, "a") as f:
            f.write(json.dumps(row) + "\n")
        with open(self.csv_path, "a", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=CSV_COLUMNS, extrasaction="ignore")
            writer.writerow({k: ("" if row.get(k) is None else row.get(k)) for k in CSV_COLUMNS})


class WandBRun:
    """Weights & Biases the way lerobot-train enables it: `--wandb.enable=true --wandb.project=...`."""

    def __init__(self, cfg: Any) -> None:
        os.environ.setdefault("WANDB_SILENT", "True")
        import wandb

        run_id_file = Path(cfg.output_dir) / "wandb_run_id.txt"
        run_id = cfg.wandb.run_id
        if run_id is None and cfg.resume and run_id_file.exists():
            run_id = run_id_file.read_text().strip()
        tags = ["policy:korr", f"dynamics:{cfg.policy.dynamics}", f"env:{cfg.env.type}", f"seed:{cfg.seed}"]
        self._run = wandb.init(
            id=run_id,
            project=cfg.wandb.project,
            entity=cfg.wandb.entity,
            name=cfg.job_name,
            notes=cfg.wandb.notes,
            tags=tags if cfg.wandb.add_tags else None,
            dir=str(cfg.output_dir),
            config=cfg.to_dict(),
            job_type="train_eval",
            resume="allow" if cfg.resume else None,
            mode=cfg.wandb.mode if cfg.wandb.mode in ("online", "offline", "disabled") else "online",
        )
        if self._run is not None and getattr(self._run, "id", None):
            cfg.wandb.run_id = self._run.id
            run_id_file.write_text(str(self._run.id))
        logging.info("Logging to Weights & Biases")

    def log(self, row: dict[str, Any], step: int) -> None:
        values = {k: v for k, v in row.items() if isinstance(v, int | float) and v is not None}
        self._run.log(values, step=step)

    def finish(self) -> None:
        self._run.finish()


def plot_training_curve(rows: list[dict[str, Any]], path: Path, title: str = "") -> Path:
    """Success rate (training episodes and evaluations) and return against env steps, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def series(key: str) -> tuple[list[float], list[float]]:
        pts = [(r["env_steps"], r[key]) for r in rows if r.get(key) is not None]
        return [p[0] for p in pts], [p[1] for p in pts]

    fig, (ax_success, ax_return) = plt.subplots(1, 2, figsize=(11, 4))
    for key, label, style in (
        ("train/success_rate", "train (stochastic)", "-"),
        ("eval/success_rate", "eval (deterministic)", "o-"),
        ("eval_disturbed/success_rate", "eval w/ disturbance", "s--"),
    ):
        xs, ys = series(key)
        if xs:
            ax_success.plot(xs, ys, style, label=label)
    ax_success.set_xlabel("env steps")
    ax_success.set_ylabel("success rate")
    ax_success.set_ylim(-0.02, 1.02)
    if ax_success.lines:
        ax_success.legend(loc="lower right")
    ax_success.grid(alpha=0.3)
    for key, label, style in (("train/return", "train", "-"), ("eval/return", "eval", "o-")):
        xs, ys = series(key)
        if xs:
            ax_return.plot(xs, ys, style, label=label)
    ax_return.set_xlabel("env steps")
    ax_return.set_ylabel("episode return")
    if ax_return.lines:
        ax_return.legend(loc="lower right")
    ax_return.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(f".tmp-{path.name}")
    fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    os.replace(tmp, path)
    return path
