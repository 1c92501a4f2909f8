"""One run on several processes: rank setup, global statistics and rank-0 I/O for `lerobot-korr-train`.

Launch it as any torch.distributed program (`torchrun --nproc_per_node 2 $(which lerobot-korr-train) ...`
or `accelerate launch --multi_gpu --num_processes 2 ...`); the process group is set up by accelerate's
`PartialState`, as `lerobot-train` does, with gloo on CPU and NCCL on GPU. Each process (a rank) steps
`num_envs / world_size` of the envs and holds that slice of the rollout. Without a launcher (no
`WORLD_SIZE` in the environment) `Distributed()` is the single process: every collective returns its
input and every `on_main` call just runs.

Two process groups. The default one carries the PPO update's tensors (on the policy's device). A gloo
group on the CPU carries control messages: stop requests, failures, the reward-normalization moments and
Python objects. Every control exchange is the same all-reduce of a 5-vector (stop, failed, 3 payload
values), so a rank that fails between two exchanges can tell the others at whichever exchange they have
reached, and they all leave together. In the rendezvous store every rank keeps a heartbeat counter (a
thread bumps it twice a second) and, before each collective, a marker of where it is; when a collective
fails (a peer died) or times out (a peer hangs), the ranks whose heartbeat stopped are named, with where
each rank last synchronized.

The update's gradients are summed with one all-reduce per minibatch over a flat buffer rather than
wrapping the policy in DDP (`accelerator.prepare`): the policy is called through several methods, not one
`forward`; a rank holds however many of a minibatch's rows fall on its envs, so gradients are summed from
weighted shares instead of averaged; and the frozen base must stay out of it.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import random
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

logger = logging.getLogger(__name__)

T = TypeVar("T")

_MARKER = "korr_sync/{rank}"
_HEARTBEAT = "korr_alive/{rank}"
_HEARTBEAT_S = 0.5
# A rank whose heartbeat did not move for this long is reported as not responding.
_SILENCE_S = 2.5
_PAYLOAD = 3


class RankFailure(RuntimeError):
    """Another rank failed, died or stopped responding; the message names it."""


@dataclass
class CommStats:
    """Wall time in collectives, waiting for slower ranks included (for benchmarks): the update's
    all-reduces (default group) and the control exchanges (the per-step stop poll among them)."""

    seconds: float = 0.0
    calls: int = 0
    control_seconds: float = 0.0
    control_calls: int = 0


class Distributed:
    """The ranks of a run. Construct with `from_environment()`; `Distributed()` is the single process."""

    def __init__(
        self,
        rank: int = 0,
        world_size: int = 1,
        device: torch.device | str = "cpu",
        control_group: Any = None,
        store: Any = None,
    ) -> None:
        self.rank, self.world_size = rank, world_size
        self.device = torch.device(device)
        self._control = control_group
        self._store = store
        # Where the run is (e.g. "iteration 3"), for the messages about a lost rank.
        self.context = "start-up"
        self.comm = CommStats()
        self._closed = threading.Event()
        self._heartbeat: threading.Thread | None = None
        if store is not None:
            self._store.set(_HEARTBEAT.format(rank=rank), "0")
            self._heartbeat = threading.Thread(target=self._beat, name="korr-heartbeat", daemon=True)
            self._heartbeat.start()

    @classmethod
    def from_environment(cls, device: str = "cpu", timeout_s: float = 300.0) -> Distributed:
        """Join the process group a launcher describes in the environment (`WORLD_SIZE`, `RANK`,
        `MASTER_ADDR`, ...); the single process when there is none. A collective that waits longer than
        `timeout_s` for another rank fails (and with it the job)."""
        if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
            return cls(device=device)
        if not timeout_s > 0:
            raise ValueError(f"distributed_timeout_s must be > 0, got {timeout_s}")
        import torch.distributed as tdist
        from accelerate import PartialState

        timeout = dt.timedelta(seconds=timeout_s)
        state = PartialState(cpu=torch.device(device).type == "cpu", timeout=timeout)
        expected = int(os.environ["WORLD_SIZE"])
        if state.num_processes != expected:
            # E.g. --policy.device=cuda where no GPU is visible: each process would train alone, all of
            # them in the same run directory.
            raise ValueError(
                f"The launcher started {expected} processes but accelerate set up {state.num_processes} for "
                f"device {device!r} ({state.distributed_type}); is that device available on this machine?"
            )
        control = tdist.new_group(backend="gloo", timeout=timeout)
        try:
            store = tdist.distributed_c10d._get_default_store()
        except (RuntimeError, AttributeError):  # a private API: without it, lost ranks go unnamed
            store = None
        run = cls(
            rank=state.process_index,
            world_size=state.num_processes,
            # accelerate names the CPU "cpu:0", which tensors never report; use the plain name.
            device="cpu" if state.device.type == "cpu" else state.device,
            control_group=control,
            store=store,
        )
        run._configure_logging()
        logger.info(
            "Process group: %d ranks, backend %s, device %s", run.world_size, state.backend, run.device
        )
        return run

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def is_distributed(self) -> bool:
        return self.world_size > 1

    def close(self) -> None:
        self._closed.set()
        if self._heartbeat is not None:
            # Before the store goes away with the process group.
            self._heartbeat.join()
            self._heartbeat = None
        if self.is_distributed:
            import torch.distributed as tdist

            if tdist.is_initialized():
                tdist.destroy_process_group()

    def _configure_logging(self) -> None:
        # Rank 0 logs; the others only warn, and every line says which rank wrote it.
        prefix = f"[rank {self.rank}] "

        class RankPrefix(logging.Filter):
            def filter(self, record: logging.LogRecord) -> bool:
                if not str(record.msg).startswith(prefix):
                    record.msg = prefix + str(record.msg)
                return True

        root = logging.getLogger()
        for handler in root.handlers:
            handler.addFilter(RankPrefix())
        if not self.is_main:
            root.setLevel(logging.WARNING)

    # -- how the work is split --------------------------------------------------------------------------

    def env_slice(self, total: int, name: str = "num_envs") -> tuple[int, int]:
        """(first, count) of this rank's equal share of `total` envs."""
        if total % self.world_size:
            raise ValueError(
                f"{name}={total} is not divisible by the number of processes ({self.world_size}): each "
                f"process steps an equal share of the envs; use a multiple of {self.world_size}"
            )
        count = total // self.world_size
        return self.rank * count, count

    def share(self, total: int) -> tuple[int, int]:
        """(first, count) of this rank's share of `total` items when they need not divide evenly (the first
        `total % world_size` ranks take one more)."""
        base, extra = divmod(total, self.world_size)
        return self.rank * base + min(self.rank, extra), base + (1 if self.rank < extra else 0)

    def seed_rank(self, seed: int) -> None:
        """Give this rank its own random streams (diffusion noise, residual samples). Rank 0 keeps the
        run's seed, so one process behaves as it always did."""
        if self.rank == 0:
            return
        derived = int(np.random.SeedSequence([seed, self.rank]).generate_state(1)[0])
        random.seed(derived)
        np.random.seed(derived)
        torch.manual_seed(derived)

    # -- the update's collectives (default group, the policy's device) ----------------------------------

    def all_sum(self, tensor: Tensor, where: str = "update") -> Tensor:
        """Sum `tensor` over ranks, in place; returns it."""
        if self.is_distributed:
            import torch.distributed as tdist

            t0 = time.perf_counter()
            self._collective(lambda: tdist.all_reduce(tensor), where)
            self.comm.seconds += time.perf_counter() - t0
            self.comm.calls += 1
        return tensor

    def sum_gradients(self, params: Sequence[nn.Parameter], values: Tensor) -> Tensor:
        """Sum the gradients of `params` and the 1-D tensor `values` over ranks in one all-reduce. A
        parameter's gradient stays `None` only where it is `None` on every rank."""
        if not self.is_distributed:
            return values
        device = values.device
        parts = [values.reshape(-1)]
        has_grad = torch.tensor([p.grad is not None for p in params], dtype=values.dtype, device=device)
        parts.append(has_grad)
        for p in params:
            parts.append(p.grad.reshape(-1) if p.grad is not None else torch.zeros(p.numel(), device=device))
        flat = self.all_sum(torch.cat([part.to(values.dtype) for part in parts]), "gradient all-reduce")
        out, flags = flat[: values.numel()], flat[values.numel() : values.numel() + len(params)]
        offset = values.numel() + len(params)
        for p, flag in zip(params, flags.tolist(), strict=True):
            chunk = flat[offset : offset + p.numel()]
            offset += p.numel()
            p.grad = chunk.view_as(p).to(p.dtype).clone() if flag > 0 else None
        return out.reshape(values.shape)

    def broadcast_parameters(self, params: Sequence[Tensor]) -> None:
        """Copy rank 0's values of `params` to every rank (the same start, or the resumed weights)."""
        if not self.is_distributed:
            return
        import torch.distributed as tdist

        with torch.no_grad():
            for p in params:
                self._collective(lambda p=p: tdist.broadcast(p.data, src=0), "parameter broadcast")

    # -- control messages (gloo, CPU) -------------------------------------------------------------------

    def anyone(self, flag: bool, where: str) -> bool:
        """True on every rank when `flag` is true on any (a stop request, seen by all at the same step)."""
        if not self.is_distributed:
            return flag
        return self._exchange(flag, None, None, where)[0]

    def sum_small(self, values: Tensor, where: str) -> Tensor:
        """Sum up to 3 float64 values over ranks on the control channel (e.g. normalization moments)."""
        if not self.is_distributed:
            return values
        return self._exchange(False, values, None, where)[1][: values.numel()].clone()

    @contextlib.contextmanager
    def together(self, where: str) -> Iterator[None]:
        """Run a block that may fail on some ranks only: on leaving it every rank knows whether any failed.
        A rank that failed raises its own error; the others raise the first failing rank's (same type when
        it can be rebuilt from a message, else `RankFailure`), prefixed with that rank."""
        if not self.is_distributed:
            yield
            return
        try:
            yield
        except Exception as e:
            # A peer's error was exchanged already; a lost peer cannot be told.
            if getattr(e, "from_rank", None) is None and not isinstance(e, RankFailure):
                try:
                    self._exchange(False, None, e, where)
                except RankFailure as lost:
                    logger.warning("Could not tell the other ranks about this error: %s", lost)
                    raise e from None
            raise
        else:
            self._exchange(False, None, None, where)

    def gather(self, obj: T, where: str) -> list[T]:
        """Every rank's `obj`, in rank order, on every rank."""
        if not self.is_distributed:
            return [obj]
        import torch.distributed as tdist

        out: list[Any] = [None] * self.world_size
        self._collective(lambda: tdist.all_gather_object(out, obj, group=self._control), where)
        return out

    def broadcast(self, obj: T, where: str) -> T:
        """Rank 0's `obj` on every rank."""
        if not self.is_distributed:
            return obj
        import torch.distributed as tdist

        box = [obj]
        self._collective(lambda: tdist.broadcast_object_list(box, src=0, group=self._control), where)
        return box[0]

    def on_main(self, fn: Callable[[], T], where: str) -> T:
        """Run `fn` on rank 0 only (file I/O) and give its result to every rank; if it raises, every rank
        raises (rank 0 its own error, the others one naming rank 0)."""
        if not self.is_distributed:
            return fn()
        result, error = None, None
        if self.is_main:
            try:
                result = fn()
            except Exception as e:
                error = e
        result, failure = self.broadcast((result, _describe(error)), where)
        if error is not None:
            raise error
        if failure is not None:
            raise _rebuild(0, failure, where)
        return result  # type: ignore[return-value]

    def main_only(self, fn: Callable[[], T]) -> T | None:
        """`fn()` on rank 0, `None` elsewhere; no synchronization (for writers only rank 0 keeps)."""
        return fn() if self.is_main else None

    def check_same_config(self, config: dict[str, Any]) -> None:
        """Refuse, on every rank, a launch whose ranks parsed different configs (different commands on
        different machines), naming the fields that differ."""
        if not self.is_distributed:
            return
        configs = [_flatten(c) for c in self.gather(config, "config check")]
        problems = []
        for rank, other in enumerate(configs[1:], start=1):
            for key in sorted(set(configs[0]) | set(other)):
                mine, theirs = configs[0].get(key), other.get(key)
                if mine != theirs:
                    problems.append(f"rank {rank}: {key} (rank 0: {mine!r}, rank {rank}: {theirs!r})")
        if problems:
            raise ValueError(
                "The processes of this run were started with different configs (every rank must run the "
                "same command): " + "; ".join(problems)
            )

    # -- internals ---------------------------------------------------------------------------------------

    def _exchange(
        self, stop: bool, payload: Tensor | None, failure: BaseException | None, where: str
    ) -> tuple[bool, Tensor]:
        import torch.distributed as tdist

        message = torch.zeros(2 + _PAYLOAD, dtype=torch.float64)
        message[0], message[1] = float(stop), float(failure is not None)
        if payload is not None:
            message[2 : 2 + payload.numel()] = payload.detach().to("cpu", torch.float64).reshape(-1)
        t0 = time.perf_counter()
        self._collective(lambda: tdist.all_reduce(message, group=self._control), where)
        self.comm.control_seconds += time.perf_counter() - t0
        self.comm.control_calls += 1
        if message[1] > 0:
            reports = self.gather(None if failure is None else (self.rank, _describe(failure)), where)
            if failure is not None:
                raise failure
            rank, described = next(r for r in reports if r is not None)
            raise _rebuild(rank, described, where)
        return bool(message[0] > 0), message[2:]

    def _collective(self, fn: Callable[[], Any], where: str) -> None:
        if self._store is not None:
            with contextlib.suppress(Exception):
                self._store.set(_MARKER.format(rank=self.rank), f"{self.context}, {where}")
        try:
            fn()
        except RuntimeError as e:  # torch.distributed.DistBackendError is one
            raise RankFailure(self._lost_rank_message(where, e)) from e

    def _beat(self) -> None:
        beats = 0
        while not self._closed.wait(_HEARTBEAT_S):
            beats += 1
            with contextlib.suppress(Exception):
                self._store.set(_HEARTBEAT.format(rank=self.rank), str(beats))

    def _lost_rank_message(self, where: str, error: Exception) -> str:
        text = f"rank {self.rank}: a collective ({self.context}, {where}) failed: {str(error).strip()[:300]}"
        silent = self._silent_ranks()
        if silent is None:
            return (
                f"{text}. Another rank died, hung past distributed_timeout_s or was stopped; the rendezvous "
                "store cannot be read to say which (a launcher's report names a rank that exited)."
            )
        if silent:
            names = ", ".join(map(str, silent))
            text += f". {'Rank' if len(silent) == 1 else 'Ranks'} {names} stopped responding"
            text += f" (no heartbeat for {_SILENCE_S:.1f} s: died, hung or stopped)"
        else:
            text += ". Every rank still responds: one of them left the collective (see its own error)"
        markers = self._read(_MARKER)
        seen = "; ".join(f"rank {r}: {place or 'none yet'}" for r, place in sorted(markers.items()))
        return f"{text}. Last sync point of each rank: {seen}."

    def _silent_ranks(self) -> list[int] | None:
        """Other ranks whose heartbeat does not move within `_SILENCE_S`; None if the store is gone."""
        if self._store is None:
            return None
        before = self._read(_HEARTBEAT)
        if not before:
            return None
        time.sleep(_SILENCE_S)
        after = self._read(_HEARTBEAT)
        return [r for r in range(self.world_size) if r != self.rank and before.get(r) == after.get(r)]

    def _read(self, pattern: str) -> dict[int, str]:
        out = {}
        with contextlib.suppress(Exception):
            self._store.set_timeout(dt.timedelta(seconds=5))
            for rank in range(self.world_size):
                key = pattern.format(rank=rank)
                out[rank] = self._store.get(key).decode() if self._store.check([key]) else ""
        return out


SINGLE_PROCESS = Distributed()


def _describe(error: BaseException | None) -> tuple[type, str] | None:
    return None if error is None else (type(error), str(error))


def _rebuild(rank: int, described: tuple[type, str], where: str) -> Exception:
    """The error a failing rank reported, for the other ranks to raise: the same type where it takes a
    message (so the trainer handles it the same way on every rank), else `RankFailure`."""
    error_type, message = described
    text = f"rank {rank} failed ({where}): {message}"
    try:
        error = error_type(text) if issubclass(error_type, Exception) else RankFailure(text)
    except Exception:
        error = RankFailure(f"{text} [{error_type.__name__}]")
    error.from_rank = rank  # type: ignore[attr-defined]
    return error


def _flatten(config: Any, prefix: str = "") -> dict[str, Any]:
    if not isinstance(config, dict):
        return {prefix: config}
    out: dict[str, Any] = {}
    for key, value in config.items():
        out.update(_flatten(value, f"{prefix}{key}."))
    return {k.rstrip("."): v for k, v in out.items()}
