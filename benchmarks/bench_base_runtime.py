"""Runtimes for the frozen base's U-Net forward pass on a CPU: eager PyTorch against `torch.compile`
(inductor, optionally with its weight-freezing pass) and a TorchScript graph (trace, freeze, optimize for
inference), each checked against eager's output, in one run.

    python benchmarks/bench_base_runtime.py                  # the committed base, 1 torch thread
    python benchmarks/bench_base_runtime.py --compile-freezing
    python benchmarks/bench_base_runtime.py --onnxruntime    # also ONNX Runtime (pip install onnxruntime)

One denoising pass (`policy.diffusion.unet`) at batch 16 and 8, medians over `--repeats` calls with the
runtimes interleaved, so load drift hits all alike. The compile time of each is printed as measured
(inductor compiles for each new batch size). "TorchScript trace+freeze" is what
`--policy.base_runtime=torchscript` runs (`lerobot_korr/policy/base_runtime.py`).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]


def median_ms(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    times.sort()
    return 1000 * times[len(times) // 2]


def onnxruntime_runner(unet: torch.nn.Module, example: tuple, threads: int):
    """The U-Net exported to ONNX (batch dimension free) and run by ONNX Runtime's CPU provider."""
    import tempfile

    try:
        import onnxruntime
    except ImportError as e:
        raise SystemExit(f"--onnxruntime needs `pip install onnxruntime onnx`: {e}") from e
    path = Path(tempfile.mkdtemp()) / "unet.onnx"
    names = ["sample", "timestep", "global_cond"]
    torch.onnx.export(
        unet,
        example,
        str(path),
        input_names=names,
        dynamic_axes={name: {0: "batch"} for name in names},
        dynamo=False,
        opset_version=17,
    )
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

    def run(s: torch.Tensor, t: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        feed = dict(zip(names, (s.numpy(), t.numpy(), c.numpy()), strict=True))
        return torch.from_numpy(session.run(None, feed)[0])

    return run


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--base-path", type=Path, default=REPO / "policies" / "dp_one_leg_low")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--compile-freezing", action="store_true", help="inductor's freezing pass as well")
    parser.add_argument(
        "--onnxruntime", action="store_true", help="ONNX Runtime's CPU provider on an ONNX export as well"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    import lerobot_korr  # noqa: F401
    from lerobot_korr.policy.base import FrozenBase
    from lerobot_korr.policy.base_runtime import trace_frozen
    from lerobot_korr.rl.evaluation import git_revision, machine_description

    base = FrozenBase(args.base_path, "cpu")
    unet = base.policy.diffusion.unet.eval()
    horizon, action_dim = int(base.config.horizon), base.action_dim

    def inputs(rows: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        g = torch.Generator().manual_seed(rows)
        sample = torch.randn(rows, horizon, action_dim, generator=g)
        timestep = torch.full((rows,), 5, dtype=torch.long)
        # global_cond: the flattened observation history (the diffusion-step embedding is the U-Net's own).
        global_dim = base.n_obs_steps * sum(
            int(base.config.input_features[k].shape[0]) for k in base.input_keys
        )
        return sample, timestep, torch.randn(rows, global_dim, generator=g)

    runtimes = {"eager": lambda s, t, c: unet(s, t, global_cond=c)}
    compile_s = {}
    with torch.no_grad():
        t0 = time.perf_counter()
        traced = trace_frozen(unet, inputs(16))
        compile_s["TorchScript trace+freeze"] = time.perf_counter() - t0
        runtimes["TorchScript trace+freeze"] = lambda s, t, c: traced(s, t, c)
        if args.onnxruntime:
            t0 = time.perf_counter()
            runtimes["ONNX Runtime (CPU provider)"] = onnxruntime_runner(unet, inputs(16), args.threads)
            compile_s["ONNX Runtime (CPU provider)"] = time.perf_counter() - t0
        variants = [("torch.compile (inductor)", False)]
        if args.compile_freezing:
            variants.append(("torch.compile + freezing", True))
        for name, freezing in variants:
            import torch._inductor.config as inductor_config

            inductor_config.freezing = freezing
            compiled = torch.compile(unet)
            t0 = time.perf_counter()
            for rows in (16, 8):
                s, t, c = inputs(rows)
                compiled(s, t, global_cond=c)
            compile_s[name] = time.perf_counter() - t0
            runtimes[name] = lambda s, t, c, compiled=compiled: compiled(s, t, global_cond=c)

        rows_out = {}
        for rows in (16, 8):
            s, t, c = inputs(rows)
            reference = unet(s, t, global_cond=c)
            errors = {name: float((fn(s, t, c) - reference).abs().max()) for name, fn in runtimes.items()}
            times: dict[str, list[float]] = {name: [] for name in runtimes}
            for _ in range(3):  # interleaved rounds
                for name, fn in runtimes.items():
                    times[name].append(
                        median_ms(lambda fn=fn, a=(s, t, c): fn(*a), max(1, args.repeats // 3))
                    )
            rows_out[rows] = {name: (sorted(v)[1], errors[name]) for name, v in times.items()}

    print(f"# git revision: {git_revision(REPO)}")
    print(f"# machine: {machine_description()}; torch {torch.__version__}, {args.threads} thread(s)")
    print(f"# base: {args.base_path}; one U-Net pass, median ms (middle of 3 interleaved rounds)")
    print(
        f"{'runtime':<28} {'ms B=16':>8} {'x eager':>8} {'ms B=8':>8} {'x eager':>8} "
        f"{'max |err|':>10} {'build s':>8}"
    )
    for name in runtimes:
        t16, e16 = rows_out[16][name]
        t8, e8 = rows_out[8][name]
        eager16, eager8 = rows_out[16]["eager"][0], rows_out[8]["eager"][0]
        build = f"{compile_s[name]:.1f}" if name in compile_s else "-"
        print(
            f"{name:<28} {t16:8.2f} {eager16 / t16:7.2f}x {t8:8.2f} {eager8 / t8:7.2f}x "
            f"{max(e16, e8):10.1e} {build:>8}"
        )


if __name__ == "__main__":
    main()
