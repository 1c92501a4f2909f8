"""`lerobot-korr-train` over two processes (gloo on 127.0.0.1): the PPO update is the single-process one,
a killed rank ends the job with an error naming it and the run resumes to match an uninterrupted one, a
hung rank is named after the timeout, and bad launches are refused on every rank.

Ranks are started the way a launcher does it (RANK, WORLD_SIZE, MASTER_ADDR, ... in the environment):
by torchrun and accelerate launch for whole runs, by hand where each rank needs other arguments.
"""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from rl_fixtures import free_port, make_tiny_base, metric_rows, tiny_policy_args, wait_for_checkpoint
from safetensors.torch import load_file

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory) -> Path:
    return make_tiny_base(tmp_path_factory.mktemp("dist_base") / "diffusion")


def _env(**extra: str) -> dict[str, str]:
    env = {**os.environ, "PYTHONPATH": str(REPO), "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled"}
    for key in ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT"):
        env.pop(key, None)
    return {**env, "OMP_NUM_THREADS": "1", **extra}


def _rank_env(rank: int, port: int, world_size: int = 2) -> dict[str, str]:
    return _env(
        RANK=str(rank),
        LOCAL_RANK=str(rank),
        WORLD_SIZE=str(world_size),
        LOCAL_WORLD_SIZE=str(world_size),
        MASTER_ADDR="127.0.0.1",
        MASTER_PORT=str(port),
    )


def _train_args(base_dir: Path, output_dir: Path, *extra: str) -> list[str]:
    return [
        *tiny_policy_args(base_dir),
        "--env.type=furniture",
        "--env.task=reach",
        "--env.randomness=low",
        "--env.episode_length=10",
        "--num_envs=2",
        "--num_workers=0",
        "--steps_per_iteration=8",
        "--ppo.update_epochs=2",
        "--ppo.num_minibatches=2",
        "--eval.n_episodes=3",
        "--eval.freq=2",
        "--seed=3",
        "--save_freq=1",
        "--distributed_timeout_s=20",
        f"--output_dir={output_dir}",
        *extra,
    ]


def _torchrun(port: int) -> list[str]:
    return [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--nproc_per_node=2",
        "--master_addr=127.0.0.1",
        f"--master_port={port}",
        "-m",
        "lerobot_korr.scripts.train_ppo",
    ]


def _accelerate_launch(port: int) -> list[str]:
    # On a machine without GPUs, --multi_gpu is what makes accelerate start the processes (through
    # torch.distributed.run); the trainer then picks gloo because --policy.device=cpu.
    return [
        sys.executable,
        "-m",
        "accelerate.commands.launch",
        "--multi_gpu",
        "--num_processes=2",
        "--num_machines=1",
        "--mixed_precision=no",
        "--dynamo_backend=no",
        "--main_process_ip=127.0.0.1",
        f"--main_process_port={port}",
        "-m",
        "lerobot_korr.scripts.train_ppo",
    ]


def _weights(run: Path) -> dict[str, torch.Tensor]:
    return load_file(run / "checkpoints" / "last" / "pretrained_model" / "model.safetensors")


def _rank_pid(launcher: subprocess.Popen, rank: int) -> int | None:
    """The pid of the launcher's child process that runs `rank` (read from its environment)."""
    for child in Path(f"/proc/{launcher.pid}/task/{launcher.pid}/children").read_text().split():
        with open(f"/proc/{child}/environ", "rb") as f:
            if f"RANK={rank}".encode() in f.read().split(b"\0"):
                return int(child)
    return None


def test_update_over_two_ranks_is_the_single_process_update(tmp_path, base_dir, spawn):
    worker = [sys.executable, str(REPO / "tests" / "distributed_worker.py"), str(base_dir)]
    port = free_port()
    ranks = [
        spawn([*worker, str(tmp_path / "two")], env=_rank_env(r, port), stderr=subprocess.PIPE)
        for r in (0, 1)
    ]
    single = subprocess.run([*worker, str(tmp_path / "one")], env=_env(), capture_output=True, timeout=240)
    errors = [p.communicate(timeout=240)[1].decode() for p in ranks]
    assert single.returncode == 0, single.stderr.decode()[-3000:]
    assert [p.returncode for p in ranks] == [0, 0], errors[0][-2000:] + errors[1][-2000:]

    one = json.loads((tmp_path / "one" / "report_rank0.json").read_text())
    two = [json.loads((tmp_path / "two" / f"report_rank{r}.json").read_text()) for r in (0, 1)]
    assert one["world_size"] == 1 and two[0]["world_size"] == 2
    # The 8-row minibatches fall unevenly on the two ranks' envs, and each rank holds its own rows only.
    shares = [two[0]["minibatch_shares"], two[1]["minibatch_shares"]]
    assert [a + b for a, b in zip(*shares, strict=True)] == one["minibatch_shares"] == [8, 8, 8, 8]
    assert shares[0] != [4, 4, 4, 4]
    # The KL stop ended the update after the same epoch on every rank, before the last epoch.
    assert one["stats"]["ppo/epochs"] == two[0]["stats"]["ppo/epochs"] == two[1]["stats"]["ppo/epochs"] == 4
    for key, value in one["stats"].items():
        assert two[0]["stats"][key] == pytest.approx(value, rel=1e-5, abs=1e-6), key
    assert two[0]["comm_calls"] > 0 and one["comm_calls"] == 0

    reference = load_file(tmp_path / "one" / "params_rank0.safetensors")
    rank0 = load_file(tmp_path / "two" / "params_rank0.safetensors")
    rank1 = load_file(tmp_path / "two" / "params_rank1.safetensors")
    assert all(torch.equal(rank0[k], rank1[k]) for k in reference), "the ranks' parameters diverged"
    assert reference.keys() == rank0.keys()
    for key in reference:
        assert torch.allclose(rank0[key], reference[key], rtol=1e-4, atol=1e-5), key
    assert one["largest_parameter_change"] > 1e-2  # far above the tolerance: the update did move them

    # Reward normalization uses every env's returns on each rank; evaluation episodes gather in seed order.
    scaled_one, scaled_two = torch.tensor(one["scaled_rewards"]), torch.tensor(two[0]["scaled_rewards"])
    assert scaled_one.shape == (8, 4) and scaled_one.abs().sum() > 0
    assert torch.allclose(scaled_two, scaled_one, rtol=1e-6)
    assert two[0]["episodes"] == one["episodes"] == [0.0, 1.0, 2.0, 3.0, 4.0]


def test_killed_rank_ends_the_job_and_the_run_resumes_as_if_uninterrupted(tmp_path, base_dir, spawn):
    full, killed = tmp_path / "full", tmp_path / "killed"
    done = subprocess.run(
        [*_torchrun(free_port()), *_train_args(base_dir, full, "--num_iterations=5")],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert [r["iteration"] for r in metric_rows(full)] == [0, 1, 2, 3, 4, 5]
    assert (
        json.loads((full / "checkpoints" / "last" / "training_state" / "training_state.json").read_text())[
            "world_size"
        ]
        == 2
    )

    # SIGKILL rank 1 once the first checkpoint exists, i.e. during iteration 2.
    launcher = spawn(
        [*_accelerate_launch(free_port()), *_train_args(base_dir, killed, "--num_iterations=5")],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # a failed test's teardown then kills the ranks with their launcher
    )
    wait_for_checkpoint(killed, [launcher])
    victim = _rank_pid(launcher, 1)
    assert victim is not None
    os.kill(victim, signal.SIGKILL)
    t_kill = time.time()
    _, stderr = launcher.communicate(timeout=120)
    assert launcher.returncode != 0
    assert time.time() - t_kill < 60, "the job outlived its killed rank by a minute"
    # The launcher names the killed rank as the root cause; the surviving rank says it lost contact.
    assert "rank      : 1 (local_rank: 1)" in stderr and "Signal 9 (SIGKILL)" in stderr, stderr[-4000:]
    assert "[rank 0] RankFailure" in stderr and "Rank 1 stopped responding" in stderr, stderr[-4000:]
    stopped_at = int(os.readlink(killed / "checkpoints" / "last"))
    assert 1 <= stopped_at < 5

    resumed = subprocess.run(
        [*_torchrun(free_port()), *_train_args(base_dir, killed, "--num_iterations=5", "--resume=true")],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert metric_rows(killed) == metric_rows(full)
    w_full, w_resumed = _weights(full), _weights(killed)
    assert w_full.keys() == w_resumed.keys() and all(torch.equal(w_full[k], w_resumed[k]) for k in w_full)

    # One process may continue a two-process run: same envs and update, fresh random streams, said so.
    single = subprocess.run(
        [sys.executable, "-m", "lerobot_korr.scripts.train_ppo"]
        + _train_args(base_dir, full, "--num_iterations=6", "--resume=true"),
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert single.returncode == 0, single.stderr[-4000:]
    assert "written by 2 processes, this run has 1" in single.stderr
    assert [r["iteration"] for r in metric_rows(full)] == [0, 1, 2, 3, 4, 5, 6]


def _launch_by_hand(
    spawn, args_of_rank: list[list[str]], timeout: float = 180
) -> list[subprocess.CompletedProcess]:
    port = free_port()
    command = [sys.executable, "-m", "lerobot_korr.scripts.train_ppo"]
    procs = [
        spawn([*command, *args], env=_rank_env(rank, port), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for rank, args in enumerate(args_of_rank)
    ]
    out = []
    for p in procs:
        _, err = p.communicate(timeout=timeout)
        out.append(subprocess.CompletedProcess(p.args, p.returncode, "", err.decode()))
    return out


def test_num_envs_not_divisible_by_the_processes_is_refused_on_every_rank(tmp_path, base_dir, spawn):
    args = _train_args(base_dir, tmp_path / "run", "--num_envs=3", "--num_iterations=1")
    for result in _launch_by_hand(spawn, [args, args]):
        assert result.returncode == 1
        assert "num_envs=3 is not divisible by the number of processes (2)" in result.stderr
        assert "Traceback" not in result.stderr
    assert not (tmp_path / "run").exists()


def test_ranks_started_with_different_configs_are_refused_naming_the_field(tmp_path, base_dir, spawn):
    run = tmp_path / "run"
    results = _launch_by_hand(
        spawn,
        [_train_args(base_dir, run, "--num_iterations=2"), _train_args(base_dir, run, "--num_iterations=3")],
    )
    for result in results:
        assert result.returncode == 1
        assert "started with different configs" in result.stderr
        assert "rank 1: num_iterations (rank 0: 2, rank 1: 3)" in result.stderr, result.stderr[-3000:]
    assert not run.exists()


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks a machine without a GPU")
def test_a_process_group_for_an_absent_gpu_is_refused_instead_of_training_alone(spawn):
    # (The CLI never gets here: LeRobot's policy config falls back to the CPU when CUDA is absent.)
    code = "from lerobot_korr.rl.distributed import Distributed; Distributed.from_environment('cuda', 20)"
    port = free_port()
    procs = [
        spawn([sys.executable, "-c", code], env=_rank_env(r, port), stderr=subprocess.PIPE, text=True)
        for r in (0, 1)
    ]
    for p in procs:
        _, stderr = p.communicate(timeout=120)
        assert p.returncode != 0
        assert "The launcher started 2 processes but accelerate set up 1" in stderr, stderr[-3000:]


@pytest.mark.slow
def test_a_hung_rank_is_named_after_the_timeout(tmp_path, base_dir, spawn):
    run = tmp_path / "run"
    args = _train_args(base_dir, run, "--num_iterations=50", "--distributed_timeout_s=5")
    port = free_port()
    command = [sys.executable, "-m", "lerobot_korr.scripts.train_ppo"]
    procs = [
        spawn([*command, *args], env=_rank_env(r, port), stderr=subprocess.PIPE, text=True) for r in (0, 1)
    ]
    wait_for_checkpoint(run, procs)
    procs[1].send_signal(signal.SIGSTOP)  # rank 1 hangs (as in a stuck env step); teardown kills it
    t_stop = time.time()
    _, stderr = procs[0].communicate(timeout=120)
    assert procs[0].returncode == 1
    # Bounded by the timeout (5 s) plus the time to report; rank 0 names the rank that fell behind.
    assert time.time() - t_stop < 40
    assert "Rank 1 stopped responding" in stderr and "Last sync point of each rank" in stderr, stderr[-3000:]
    assert last_checkpoint_is_loadable(run)


def last_checkpoint_is_loadable(run: Path) -> bool:
    from lerobot_korr.rl.checkpoint import last_checkpoint, load_training_state

    state, meta = load_training_state(last_checkpoint(run) / "training_state")
    return meta["world_size"] == 2 and len(state["rank_rng"]) == 1


@pytest.mark.slow
def test_ctrl_c_stops_every_rank_at_the_same_step_and_the_run_resumes(tmp_path, base_dir, spawn):
    run = tmp_path / "run"
    # Its own process group, like a terminal's foreground job: Ctrl-C reaches the launcher and every rank
    # (which then also get the launcher's forwarded SIGINT).
    launcher = spawn(
        [*_accelerate_launch(free_port()), *_train_args(base_dir, run, "--num_iterations=40")],
        env=_env(),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    wait_for_checkpoint(run, [launcher])
    os.killpg(launcher.pid, signal.SIGINT)
    _, stderr = launcher.communicate(timeout=120)
    assert launcher.returncode == 130, stderr[-4000:]
    assert "RankFailure" not in stderr and "Traceback" not in stderr, stderr[-4000:]
    stopped_at = int(os.readlink(run / "checkpoints" / "last"))
    assert 1 <= stopped_at < 40
    assert [r["iteration"] for r in metric_rows(run)][-1] >= stopped_at

    resumed = subprocess.run(
        [
            *_torchrun(free_port()),
            *_train_args(base_dir, run, f"--num_iterations={stopped_at + 1}", "--resume=true"),
        ],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stderr[-4000:]
    assert [r["iteration"] for r in metric_rows(run)] == list(range(stopped_at + 2))
