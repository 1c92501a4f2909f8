"""experiments/resip_vs_korr.py end to end on a tiny base: two variants trained, an interrupted
budget extended by resuming, every policy evaluated in the four settings, the table, the JSON summary,
both plots and portable exported policies that load from a moved folder."""

import json
import shutil
import sys
from pathlib import Path

import pytest
from experiment_modules import load_experiment, policy_folder
from rl_fixtures import make_tiny_base

REPO = Path(__file__).resolve().parents[1]


def _run_in_process(command: list[str]) -> None:
    """The experiment's commands, run by their entry points in this process: a new interpreter per command
    (17 of them) would spend most of the test importing LeRobot."""
    from lerobot_korr.scripts import evaluate, prediction_error, train_ppo

    mains = {
        "lerobot-korr-train": train_ppo.main,
        "lerobot-korr-eval": evaluate.main,
        "lerobot-korr-prediction-error": prediction_error.main,
    }
    name = Path(command[0]).name
    if command[0] == sys.executable:  # an experiment script
        script = Path(command[1])
        assert load_experiment(script.stem).main(command[2:]) == 0, command
        return
    saved = sys.argv
    sys.argv = [name, *command[1:]]
    try:
        assert mains[name]() == 0, command
    finally:
        sys.argv = saved


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_train_evaluate_report_on_a_tiny_base(tmp_path, monkeypatch):
    exp_mod = load_experiment("resip_vs_korr")
    monkeypatch.setattr(exp_mod, "_run", _run_in_process)
    monkeypatch.chdir(REPO)  # the commands name the config relative to the repository, as recorded
    base = make_tiny_base(tmp_path / "base")
    common = [
        f"--base={base}",
        f"--runs={tmp_path / 'runs'}",
        f"--results={tmp_path / 'results'}",
        f"--policies={tmp_path / 'policies'}",
        "--variants=resip,korr",
        "--num_envs=2",
        "--steps_per_iteration=10",
        "--n_episodes=2",
        "--chunk=1",
        "--prediction_episodes=2",
        "--horizon=3",
        "--env_flags=--env.episode_length=12 --num_workers=0",
        "--train_flags=--eval.freq=1 --eval.n_episodes=2 --ppo.update_epochs=2 --save_freq=1",
    ]
    exp_mod.main(["train", "--env_steps=20", *common])  # 1 iteration each
    runs = tmp_path / "runs"
    assert [exp_mod.trained_iterations(exp_mod.Experiment(runs=runs), v) for v in ("resip", "korr")] == [1, 1]
    exp_mod.main(["all", "--env_steps=40", *common])  # resumed to 2 iterations, then evaluated and reported
    exp = exp_mod.Experiment(runs=runs, results=tmp_path / "results")
    assert [exp_mod.trained_iterations(exp, v) for v in ("resip", "korr")] == [2, 2]

    results = tmp_path / "results"
    for level in ("low", "med"):
        for dist in ("wo", "w"):
            record = json.loads((results / "eval" / f"base_{level}_{dist}.json").read_text())
            assert record["episodes"] == 2 and record["seeds"] == [500000, 500001]
            assert record["disturbance"] == (dist == "w") and record["randomness"] == level
    # The tiny base never succeeds, so each best is iteration 0: a zero residual, the base's episodes,
    # not evaluated again but shown with the base's numbers.
    for name in ("resip", "korr"):
        assert exp_mod.residual_is_zero(runs / name / "best" / "pretrained_model")
        assert not list((results / "eval").glob(f"{name}_low_*.json"))
    # Each variant's last checkpoint (iteration 2) too, at Table 1's settings only.
    for name in ("resip_final", "korr_final"):
        assert json.loads((results / "eval" / f"{name}_low_w.json").read_text())["episodes"] == 2
        assert not (results / "eval" / f"{name}_med_wo.json").exists()
    table = (results / "tables.md").read_text()
    assert "| KORR (free A), last (iteration 2) | 40 |" in table and "98.14" in table
    base_row = next(line for line in table.splitlines() if line.startswith("| DP (base)"))
    best_row = next(
        line for line in table.splitlines() if line.startswith("| ResiP, best (iteration 0, zero")
    )
    assert best_row.split("|")[3] == base_row.split("|")[3]  # low w/o: the base's cell
    summary = json.loads((results / "summary.json").read_text())
    assert len(summary["evaluations"]) == 4 + 2 * 2 and summary["training"]["resip"]["best_is_base"]
    # Each last checkpoint against the base (Table 1's two settings), and the lasts against each other.
    pairs = {
        (c["policy"], c["against"], c["randomness"], c["disturbance"]) for c in summary["paired_comparisons"]
    }
    assert pairs == {
        *((name, "base", "low", d) for name in ("resip_final", "korr_final") for d in (False, True)),
        ("korr_final", "resip_final", "low", False),
        ("korr_final", "resip_final", "low", True),
    }
    assert all(c["episodes"] == 2 and 0 < c["mcnemar_exact_p"] <= 1 for c in summary["paired_comparisons"])
    assert "## Paired on the same seeds" in table
    assert summary["training"]["korr"]["iterations"] == 2 and summary["training"]["korr"]["wall_s"] > 0
    assert summary["training"]["korr"]["rss_mb_first_last"] is not None
    peak_trainer, peak_workers = summary["training"]["korr"]["rss_mb_peak"]
    assert peak_trainer >= summary["training"]["korr"]["rss_mb_first_last"][-1][0] > 0
    assert [m["dynamics"] for m in summary["prediction_error"]["models"]] == ["koopman"]
    size = summary["training"]["korr"]["residual_size_last"]
    assert size["steps"] == 2 * 12 and set(size["mean_over_std"]) == {"pos", "rot", "grip"}
    for png in ("success_vs_env_steps.png", "prediction_error.png"):
        assert (results / png).read_bytes()[:4] == b"\x89PNG"

    # --reuse_rollout_records reads those two records instead of running their rollouts again.
    def no_rollouts(command):
        assert not any("prediction-error" in c or "residual_size" in c for c in command), command
        _run_in_process(command)

    monkeypatch.setattr(exp_mod, "_run", no_rollouts)
    exp_mod.main(["report", "--env_steps=40", "--reuse_rollout_records", *common])
    again = json.loads((results / "summary.json").read_text())
    assert again["prediction_error"] == summary["prediction_error"]
    assert again["training"]["korr"]["residual_size_last"] == size

    # Exported again (a report run twice), equal saves keep their bytes: safetensors orders its metadata
    # anew on each save, and the committed files would otherwise change with every report.
    exported = {p: p.read_bytes() for p in (tmp_path / "policies").rglob("*") if p.is_file()}
    exp_mod.export_policy(exp_mod.Experiment(runs=runs, policies=tmp_path / "policies"), "korr")
    assert {p: p.read_bytes() for p in (tmp_path / "policies").rglob("*") if p.is_file()} == exported
    assert not exp_mod.same_save(tmp_path / "policies" / "korr", tmp_path / "policies" / "korr_final")

    # The exported policies are portable: moved with their base, they still load.
    from lerobot_korr.policy.modeling_korr import KORRPolicy

    moved = tmp_path / "elsewhere"
    shutil.copytree(tmp_path / "policies", moved / "policies")
    shutil.copytree(base, moved / "base")
    shutil.rmtree(base)
    loaded = KORRPolicy.from_pretrained(moved / "policies" / "korr")
    assert loaded.config.dynamics == "koopman"
    # The last checkpoint too: the residual the whole budget trained (the best here is iteration 0's).
    last = KORRPolicy.from_pretrained(moved / "policies" / "korr_final")
    assert not exp_mod.residual_is_zero(moved / "policies" / "korr_final")
    assert last.config.dynamics == "koopman" and set(summary["exported_policies"]) >= {"korr", "korr_final"}
    assert summary["prediction_error"]["models"][0]["policy"].endswith("checkpoints/000002/pretrained_model")


def _korr_weights(last_layer: float) -> bytes:
    """A korr save's residual weights whose actor's last layer is `last_layer` everywhere."""
    import torch
    from safetensors.torch import save

    return save(
        {
            "actor_mean.0.weight": torch.ones(4, 3),
            "actor_mean.2.weight": torch.full((2, 4), last_layer),
            "actor_log_std": torch.zeros(2),
        }
    )


def test_a_zero_last_actor_layer_is_a_zero_residual(tmp_path):
    exp_mod = load_experiment("resip_vs_korr")
    assert exp_mod.residual_is_zero(policy_folder(tmp_path / "zero", _korr_weights(0.0)))
    assert not exp_mod.residual_is_zero(policy_folder(tmp_path / "moved", _korr_weights(1e-6)))
    with pytest.raises(ValueError, match="not a korr save"):
        exp_mod.residual_is_zero(policy_folder(tmp_path / "other", _empty()))


def _empty() -> bytes:
    import torch
    from safetensors.torch import save

    return save({"weight": torch.zeros(1)})


def _flag(command: list[str], name: str) -> str:
    return next(arg.split("=", 1)[1] for arg in command if arg.startswith(name + "="))


def _fake_eval(commands: list[list[str]]):
    """Stands in for `lerobot-korr-eval`: records the command and writes a chunk record (success on even
    seeds) where it was asked to."""

    def run(command: list[str]) -> None:
        commands.append(command)
        flags = dict(arg[2:].split("=", 1) for arg in command[1:])
        seed, n = int(flags["seed"]), int(flags["n_episodes"])
        success = [s % 2 == 0 for s in range(seed, seed + n)]
        record = {
            "policy": flags["policy.path"],
            "task": "one_leg",
            "randomness": flags["env.randomness"],
            "disturbance": flags["env.disturbance"] == "true",
            "successes": sum(success),
            "episodes": n,
            "seeds": [seed, seed + n - 1],
            "env_steps": 7 * n,
            "wall_s": 1.0,
            "command": " ".join(command),
            "git_revision": "abc",
            "machine": {"cpu": "test"},
            "episode_success": success,
            "episode_length": [7] * n,
            "episode_return": [float(s) for s in success],
        }
        Path(flags["output"]).parent.mkdir(parents=True, exist_ok=True)
        Path(flags["output"]).write_text(json.dumps(record))

    return run


def test_evaluate_in_chunks_pools_them_and_refuses_a_changed_policy(tmp_path, monkeypatch):
    """`evaluate --variants=base` (run beside training) evaluates the base alone; a variant is evaluated once
    its training is done. Each setting runs in chunks that an interrupted evaluation keeps, pooled into one
    record; chunks of a policy that changed meanwhile are refused. An unknown variant is refused by name."""
    exp_mod = load_experiment("resip_vs_korr")
    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", _fake_eval(commands))
    runs, results = tmp_path / "runs", tmp_path / "results"
    base = policy_folder(tmp_path / "base")
    best = policy_folder(runs / "resip" / "best" / "pretrained_model", _korr_weights(0.5))
    (runs / "resip" / "checkpoints" / "000089").mkdir(parents=True)
    (runs / "resip" / "checkpoints" / "last").symlink_to("000089")
    common = [f"--runs={runs}", f"--results={results}", f"--base={base}", "--n_episodes=10", "--chunk=4"]

    exp_mod.main(["evaluate", "--variants=base", *common])
    assert len(commands) == 4 * 3  # 4 settings x chunks of 4, 4 and 2 episodes
    assert all(f"--policy.path={base}" in c for c in commands)
    record = json.loads((results / "eval" / "base_med_w.json").read_text())
    assert (record["episodes"], record["successes"], record["seeds"]) == (10, 5, [500000, 500009])
    assert record["episode_success"] == [s % 2 == 0 for s in range(500000, 500010)]
    assert len(record["commands"]) == 3 and record["disturbance"] is True

    commands.clear()
    exp_mod.main(["evaluate", "--variants=resip", *common])
    assert commands == []  # 89 of 90 iterations: not evaluated yet
    (runs / "resip" / "checkpoints" / "last").unlink()
    final = policy_folder(runs / "resip" / "checkpoints" / "000090" / "pretrained_model")
    (runs / "resip" / "checkpoints" / "last").symlink_to("000090")
    # Interrupted after the first chunk (its last checkpoint's, low w/o): rerun, the best policy catches up
    # on that chunk, then the two take turns chunk by chunk, setting by setting (the last has no med ones).
    original = exp_mod._run

    def stop_after_first(command):
        original(command)
        raise KeyboardInterrupt

    monkeypatch.setattr(exp_mod, "_run", stop_after_first)
    with pytest.raises(KeyboardInterrupt):
        exp_mod.main(["evaluate", "--variants=resip", *common])
    monkeypatch.setattr(exp_mod, "_run", original)
    commands.clear()
    exp_mod.main(["evaluate", "--variants=resip", *common])
    assert len(commands) == 2 * 3 - 1 + 4 * 3
    who = [("final" if f"--policy.path={final}" in c else "best", _flag(c, "--seed")) for c in commands]
    assert who[:5] == [
        ("best", "500000"),
        ("final", "500004"),
        ("best", "500004"),
        ("final", "500008"),
        ("best", "500008"),
    ]
    assert [w for w, _ in who].count("final") == 2 * 3 - 1
    assert not (results / "eval" / "resip_final_med_wo.json").exists()

    # A retrained best with a chunk left to do is refused: its chunks would pool with the old one's.
    (results / "eval" / "resip_low_wo.json").unlink()
    (results / "eval" / "chunks" / "resip_low_wo_500008.json").unlink()
    policy_folder(best, weights=_korr_weights(0.25))
    with pytest.raises(SystemExit, match="not the policy whose chunks"):
        exp_mod.main(["evaluate", "--variants=resip", *common])
    with pytest.raises(SystemExit):
        exp_mod.main(["evaluate", "--variants=resip,kor", *common])

    # A best with a zero residual (iteration 0) is the base: only the last checkpoint is evaluated.
    shutil.rmtree(results)
    policy_folder(best, weights=_korr_weights(0.0))
    commands.clear()
    exp_mod.main(["evaluate", "--variants=resip", *common])
    assert len(commands) == 4 * 3 + 2 * 3 and not any(f"--policy.path={best}" in c for c in commands)


def test_evaluate_runs_only_the_named_settings(tmp_path, monkeypatch):
    exp_mod = load_experiment("resip_vs_korr")
    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", _fake_eval(commands))
    results = tmp_path / "results"
    base = policy_folder(tmp_path / "base")
    common = [f"--runs={tmp_path / 'runs'}", f"--results={results}", f"--base={base}", "--n_episodes=4"]
    exp_mod.main(["evaluate", "--variants=base", "--settings=low_wo,med_w", *common])
    written = sorted(p.name for p in (results / "eval").glob("*.json"))
    assert written == ["base_low_wo.json", "base_med_w.json"]
    assert len(commands) == 2
    with pytest.raises(SystemExit):
        exp_mod.main(["evaluate", "--variants=base", "--settings=low_without", *common])


def test_deterministic_variants_are_measured_against_their_own_base(tmp_path, monkeypatch):
    """The issue-29 variants refine the base sampled with DDIM from zero noise: that base is evaluated with
    its sampling flags, each of their policies is paired with it and with the committed base, and it with
    the committed base (what the sampler alone changes)."""
    exp_mod = load_experiment("resip_vs_korr")
    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", _fake_eval(commands))
    runs, results = tmp_path / "runs", tmp_path / "results"
    base = policy_folder(tmp_path / "base")
    common = [f"--runs={runs}", f"--results={results}", f"--base={base}", "--n_episodes=4", "--chunk=4"]
    exp_mod.main(["evaluate", "--variants=resip_det", *common])
    det = [c for c in commands if "--policy.base_initial_noise=zero" in c]
    assert len(commands) == 8 and len(det) == 4
    assert all("--policy.base_noise_scheduler=DDIM" in c and f"--policy.path={base}" in c for c in det)
    assert (results / "eval" / "base_det_low_wo.json").exists()

    records = {
        (name, "low", False): json.loads((results / "eval" / f"{src}_low_wo.json").read_text())
        for name, src in [("base", "base"), ("base_det", "base_det"), ("resip_det_final", "base_det")]
    }
    names = ["base", "base_det", "resip_det", "resip_det_final"]
    pairs = {(c["policy"], c["against"]) for c in exp_mod.paired_comparisons(names, records)}
    assert pairs == {("base_det", "base"), ("resip_det_final", "base"), ("resip_det_final", "base_det")}


def test_every_variant_is_a_valid_training_config_and_td3_collects_its_demos_first(tmp_path, monkeypatch):
    """Each variant's flags parse into the trainer's config on the experiment's config file (a misspelt or
    refused field fails here, not hours into a session), and a TD3 variant's run is preceded by the
    collection of the demonstrations its replay reads."""
    import sys

    import draccus
    from lerobot.configs import parser

    from lerobot_korr.rl.config import KORRTrainConfig
    from lerobot_korr.scripts.collect_demos import CollectConfig

    exp_mod = load_experiment("resip_vs_korr")
    exp = exp_mod.Experiment()
    for variant in exp_mod.VARIANTS:
        args = [a for a in exp_mod.train_command(exp, variant, resume=False)[1:] if "--config_path=" not in a]
        # As the CLI parses them: a `--policy.path` variant's policy is its save's config, the flags over it.
        kept = parser.filter_path_args(KORRTrainConfig.__get_path_fields__(), args)
        cfg = draccus.parse(config_class=KORRTrainConfig, config_path=str(exp_mod.CONFIG), args=kept)
        monkeypatch.setattr(sys, "argv", ["lerobot-korr-train", *args])
        cfg.validate()
        assert cfg.algorithm == ("td3" if "_td3" in variant else "ppo"), variant
        if cfg.algorithm == "td3":
            demos = exp_mod.demo_dataset_of(variant)
            assert cfg.policy.residual_squash == "tanh" and cfg.td3.demo_datasets == [demos], variant
            # Its demos are collected with the rewards its env gives (a replay refuses others).
            collect = draccus.parse(
                config_class=CollectConfig, args=exp_mod.DEMO_COMMANDS[demos][1:], config_path=None
            )
            assert collect.reward_shaping == cfg.env.reward_shaping, variant

    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", commands.append)
    monkeypatch.setattr(exp_mod, "REPO", tmp_path)  # no demos collected there
    exp = exp_mod.Experiment(runs=tmp_path / "runs")  # no run has started there
    exp_mod.train(exp, ["resip_td3"])
    assert (
        Path(commands[0][0]).name == "lerobot-korr-collect"
        and Path(commands[1][0]).name == "lerobot-korr-train"
    )
    commands.clear()
    exp_mod.train(exp, ["resip"])  # a PPO variant reads no demos
    assert [Path(c[0]).name for c in commands] == ["lerobot-korr-train"]
    commands.clear()
    exp_mod.train(exp, ["resip_td3_from_bc_w5_shaped"])  # its own, shaped, demos
    assert "--reward_shaping=1.0" in commands[0] and Path(commands[1][0]).name == "lerobot-korr-train"


def test_a_mid_run_checkpoint_is_kept_and_evaluated_beside_its_base(tmp_path, monkeypatch):
    """`evaluate --checkpoint=N` evaluates each variant's checkpoint N (a short A/B while the run goes on)
    from a copy the run's checkpoint rotation cannot remove, paired with the variant's own base; a missing
    checkpoint is refused by name."""
    exp_mod = load_experiment("resip_vs_korr")
    commands: list[list[str]] = []
    monkeypatch.setattr(exp_mod, "_run", _fake_eval(commands))
    runs, results = tmp_path / "runs", tmp_path / "results"
    base = policy_folder(tmp_path / "base")
    checkpoint = runs / "resip_det" / "checkpoints" / "000028" / "pretrained_model"
    source = policy_folder(checkpoint, _korr_weights(1))
    common = [f"--runs={runs}", f"--results={results}", f"--base={base}", "--n_episodes=4", "--chunk=4"]
    exp_mod.main(["evaluate", "--variants=resip_det", "--checkpoint=28", "--settings=low_wo", *common])
    kept = runs / "resip_det" / "evaluated" / "000028" / "pretrained_model"
    assert (kept / "model.safetensors").read_bytes() == (source / "model.safetensors").read_bytes()
    assert [_flag(c, "--policy.path") for c in commands] == [str(base), str(kept)]
    assert "--policy.base_initial_noise=zero" in commands[0]  # its base: the deterministic one
    assert sorted(p.name for p in (results / "eval").glob("*.json")) == [
        "base_det_low_wo.json",
        "resip_det_it28_low_wo.json",
    ]

    # The run goes on and rotates checkpoint 28 away: the kept copy is evaluated again, not refused.
    shutil.rmtree(runs / "resip_det" / "checkpoints" / "000028")
    (results / "eval" / "resip_det_it28_low_wo.json").unlink()
    commands.clear()
    exp_mod.main(["evaluate", "--variants=resip_det", "--checkpoint=28", "--settings=low_wo", *common])
    assert commands == []  # its chunk was kept: only pooled again
    assert (results / "eval" / "resip_det_it28_low_wo.json").exists()
    assert exp_mod.variant_of("resip_det_it28") == "resip_det"
    assert exp_mod.base_of("resip_det_it28") == "base_det"
    exp = exp_mod.Experiment(results=results)
    assert exp_mod.evaluated_checkpoints(exp, "resip_det") == ["resip_det_it28"]
    assert exp_mod.evaluated_checkpoints(exp, "resip") == []
    with pytest.raises(SystemExit, match="--checkpoint=30: .*000030.* does not exist"):
        exp_mod.main(["evaluate", "--variants=resip_det", "--checkpoint=30", *common])
