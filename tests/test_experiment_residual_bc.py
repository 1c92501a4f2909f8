"""experiments/residual_bc.py: a fresh residual fitted to the demo gaps, saved as a loadable korr policy."""

import json

import numpy as np
import pytest
import torch
from experiment_modules import load_experiment, policy_folder
from rl_fixtures import make_tiny_base, write_point_demos


def test_held_out_episodes_are_whole_episodes():
    split = load_experiment("residual_bc").split_episodes
    episode = np.repeat(np.arange(10), 5)
    held = split(episode, 0.2, seed=3)
    assert held.sum() == 10  # two episodes of five frames
    for e in range(10):
        assert len(set(held[episode == e].tolist())) == 1
    assert (split(episode, 0.2, seed=3) == held).all()  # seeded


def test_fit_closes_the_gap_and_the_save_acts_as_fitted(tmp_path):
    from lerobot_korr.policy.configuration_korr import KORRConfig
    from lerobot_korr.policy.modeling_korr import KORRPolicy
    from lerobot_korr.scripts.evaluate import load_policy

    bc = load_experiment("residual_bc")
    base = make_tiny_base(tmp_path / "base")
    start = KORRPolicy(
        KORRConfig(
            device="cpu",
            base_policy_path=str(base),
            base_noise_scheduler="DDIM",
            base_initial_noise="zero",
            dynamics="none",
            residual_squash="tanh",
            action_scale=0.5,
            actor_hidden_size=32,
            critic_hidden_size=32,
        )
    )
    bc.save(start, tmp_path / "start")
    demos = write_point_demos(tmp_path / "demos", episodes=4, failed=0)
    out = tmp_path / "bc" / "pretrained_model"
    bc.main(
        [
            "fit",
            f"--policy={tmp_path / 'start'}",
            f"--demos={demos}",
            "--epochs=60",
            "--lr=3e-3",
            "--batch_size=16",
            "--held_out=0.25",
            f"--output={out}",
        ]
    )
    record = json.loads((tmp_path / "bc" / "fit.json").read_text())
    assert record["episodes"] == 4 and record["held_out_frames"] > 0
    assert record["zero_residual_gap_mse"]["train"] > 0
    assert record["gap_closed"]["train"] > 0.5
    assert record["command"].startswith("python experiments/residual_bc.py fit")
    # On the first episodes only: fewer frames, the same episodes' gaps.
    _, first_two = bc.fit(str(tmp_path / "start"), str(demos), None, 0, 1, 1e-3, 16, 0.5, episodes=2)
    assert first_two["episodes"] == 2 and 0 < first_two["frames"] < record["frames"]
    with pytest.raises(ValueError, match=r"--episodes=5, but .* holds 4"):
        bc.fit(str(tmp_path / "start"), str(demos), None, 0, 1, 1e-3, 16, 0.5, episodes=5)

    fitted = load_policy(str(out))
    assert fitted.config.action_scale == 0.5 and fitted.config.residual_squash == "tanh"
    x = torch.randn(3, fitted.state_dim)
    a_base = torch.randn(3, fitted.action_dim)
    assert fitted.residual_mean(x, a_base).abs().sum() > 0  # not the zero-initialized head
    assert load_policy(str(tmp_path / "start")).residual_mean(x, a_base).abs().sum() == 0

    # The fitted save's residual closes the gap on the demo frames; the zero residual closes none of it.
    scores = {}
    for name, policy in (("fitted", out), ("start", tmp_path / "start")):
        scores[name] = tmp_path / f"{name}_score.json"
        bc.main(["score", f"--policy={policy}", f"--demos={demos}", f"--output={scores[name]}"])
    fitted_score = json.loads(scores["fitted"].read_text())
    start_score = json.loads(scores["start"].read_text())
    assert fitted_score["gap_closed"] > 0.4 and fitted_score["mean_cosine"] > 0.5
    assert start_score["gap_closed"] == pytest.approx(0.0) and start_score["mean_abs_residual"] == 0.0
    assert start_score["mean_abs_gap"] == pytest.approx(fitted_score["mean_abs_gap"])

    # Exported elsewhere (policies/refined/...) it names the same base, relative to the new place, and acts
    # the same; an existing folder is refused, untouched.
    exported = tmp_path / "elsewhere" / "refined" / "bc"
    bc.main(["export", f"--policy={out}", f"--output={exported}"])
    config = json.loads((exported / "config.json").read_text())
    assert config["base_policy_path"] == "../../../base"
    assert torch.equal(load_policy(str(exported)).residual_mean(x, a_base), fitted.residual_mean(x, a_base))
    before = (exported / "model.safetensors").read_bytes()
    with pytest.raises(SystemExit):
        bc.main(["export", f"--policy={out}", f"--output={exported}"])
    assert (exported / "model.safetensors").read_bytes() == before


def test_bad_fit_arguments_are_refused(tmp_path):
    main = load_experiment("residual_bc").main
    with pytest.raises(SystemExit):
        main(["fit", "--policy=x", "--demos=y", "--epochs=0", f"--output={tmp_path / 'o'}"])
    with pytest.raises(SystemExit):
        main(["fit", "--policy=x", "--demos=y", "--held_out=1.5", f"--output={tmp_path / 'o'}"])
    with pytest.raises(SystemExit):
        main(["fit", "--policy=x", "--demos=y", "--episodes=0", f"--output={tmp_path / 'o'}"])


def test_chunk_ranges_are_read_from_the_base_records_commands():
    ranges = load_experiment("residual_bc").chunk_ranges
    base = {
        "commands": [
            "lerobot-korr-eval --policy.path=p --seed=500040 --n_episodes=40 --output=b.json",
            "lerobot-korr-eval --policy.path=p --seed=500000 --n_episodes=40 --output=a.json",
        ]
    }
    assert ranges(base) == [(500000, 40), (500040, 40)]


def test_chunk_command_reruns_a_records_command_on_other_seeds():
    bc = load_experiment("residual_bc")
    template = (
        "lerobot-korr-eval --policy.path=base --policy.base_noise_scheduler=DDIM --env.task=one_leg "
        "--seed=500000 --n_episodes=40 --torch_num_threads=1 --output=chunks/base_500000.json"
    )
    same = bc.chunk_command(template, 500200, 16, "chunks/base_500200.json")
    assert same[0] == str(bc.BIN / "lerobot-korr-eval")
    assert same[1:] == [
        "--policy.path=base",
        "--policy.base_noise_scheduler=DDIM",
        "--env.task=one_leg",
        "--seed=500200",
        "--n_episodes=16",
        "--torch_num_threads=1",
        "--output=chunks/base_500200.json",
    ]
    # Another policy brings its own sampling: the base's sampling flags are dropped, nothing else.
    other = bc.chunk_command(template, 500000, 40, "mine.json", policy="refined")
    assert other[1:] == [
        "--policy.path=refined",
        "--env.task=one_leg",
        "--seed=500000",
        "--n_episodes=40",
        "--torch_num_threads=1",
        "--output=mine.json",
    ]


def _chunk(policy: str, seed: int, outcomes: list[bool], output) -> dict:
    n = len(outcomes)
    return {
        "policy": policy,
        "task": "one_leg",
        "randomness": "low",
        "disturbance": False,
        "successes": sum(outcomes),
        "episodes": n,
        "seeds": [seed, seed + n - 1],
        "env_steps": 10 * n,
        "wall_s": 1.0,
        "command": f"lerobot-korr-eval --policy.path={policy} --seed={seed} --n_episodes={n} "
        f"--output={output}",
        "git_revision": "rev",
        "machine": {"cpu": "x"},
        "episode_success": outcomes,
        "episode_length": [10] * n,
        "episode_return": [float(o) for o in outcomes],
    }


def test_a_short_base_record_is_extended_by_its_own_command(tmp_path, monkeypatch):
    from lerobot_korr.rl.evaluation import policy_fingerprint, pooled_record

    bc = load_experiment("residual_bc")
    policy = policy_folder(tmp_path / "base", b"weights")
    chunks = tmp_path / "chunks"
    chunks.mkdir()
    records = []
    for seed, outcomes in ((10, [True, False]), (12, [False, False])):
        out = chunks / f"base_low_wo_{seed}.json"
        records.append(_chunk(str(policy), seed, outcomes, out))
        out.write_text(json.dumps(records[-1]))
    record = tmp_path / "base_low_wo.json"
    record.write_text(json.dumps({**pooled_record(records), "policy_sha256": policy_fingerprint(policy)}))

    ran = []

    def run(command, check):
        flags = dict(w.split("=", 1) for w in command[1:])
        seed, n = int(flags["--seed"]), int(flags["--n_episodes"])
        ran.append((seed, n, flags["--output"]))
        out = chunks / f"base_low_wo_{seed}.json"
        out.write_text(json.dumps(_chunk(str(policy), seed, [True] * n, out)))

    monkeypatch.setattr(bc.subprocess, "run", run)
    output = tmp_path / "comparison"
    extended, path = bc.extended_base(record, 7, output)
    # A chunk of the record's size after its own, then a short one up to the seventh episode.
    assert ran == [(14, 2, str(chunks / "base_low_wo_14.json")), (16, 1, str(chunks / "base_low_wo_16.json"))]
    assert path == output / "base_low_wo.json" and json.loads(path.read_text())["episodes"] == 7
    assert extended["episode_success"] == [True, False, False, False, True, True, True]
    assert extended["seeds"] == [10, 16]
    # Enough episodes already: the record itself, nothing run.
    assert bc.extended_base(record, 4, output) == (json.loads(record.read_text()), record)
    assert len(ran) == 2
    # A changed base cannot lengthen a record of the old one.
    (policy / "model.safetensors").write_bytes(b"other weights")
    with pytest.raises(ValueError, match="has changed since"):
        bc.extended_base(record, 8, output)
