"""The off-policy learner's replay: transitions of a vector env in per-env columns, sampled with n-step
returns, in LeRobot's batch layout.

Layout. Row t of a `TransitionReplay` holds every env's transition of vector-env step t (so env e's
consecutive steps are consecutive rows of column e); the rows form a ring of `capacity_rows`, the oldest
overwritten first. A transition stores the base's normalized state x, the base's action a_base, the
executed action a_exe, the reward, the next state x_next and the base's action there a_base_next (the
n-step target reads both at its bootstrap row), whether the transition is `terminal` (no bootstrap: the
task ended it, or a truncation counted as done), whether the episode `ended` there (terminal, truncated,
or cut because the envs were reset) and the `dynamics_mask` (1 where x_next is the state that followed).

Why not LeRobot's `lerobot.rl.buffer.ReplayBuffer` as the storage: it adds one transition at a time (a lock
and a copy per key and transition, where a vector env hands over `num_envs` per step); it keeps one flat
ring in which the envs of a vector env interleave, so an env's next step is not the next row and no n-step
return can be read off it; it has no n-step returns; and it samples with the global RNG. From `lerobot.rl`
this module uses the batch layout (`BatchTransition`: `state` and `next_state` dicts, `action`, `reward`,
`done`, `truncated`, `complementary_info`), so that LeRobot's `OnlineOfflineMixer` mixes the online replay
with the demonstrations' (`concatenate_batch_transitions`).
"""

from __future__ import annotations

from typing import Any

import torch
from lerobot.rl.buffer import BatchTransition
from torch import Tensor

# Stored per transition: name -> (trailing shape kind, dtype). "S" is the state width, "A" the action's.
_FIELDS = {
    "x": ("S", torch.float32),
    "a_base": ("A", torch.float32),
    "a_exe": ("A", torch.float32),
    "reward": ("", torch.float32),
    "x_next": ("S", torch.float32),
    "a_base_next": ("A", torch.float32),
    "terminal": ("", torch.bool),
    "ended": ("", torch.bool),
    "dynamics_mask": ("", torch.float32),
}


def nstep_returns(
    rewards: Tensor, terminal: Tensor, ended: Tensor, valid: Tensor, gamma: float
) -> tuple[Tensor, Tensor, Tensor]:
    """n-step targets' parts for windows of up to n consecutive transitions of one env, (B, n) each:
    `rewards` r_t..r_{t+n-1}, `terminal` and `ended` flags, `valid` (the row exists yet).

    A window takes steps while they exist and no earlier step of it ended an episode. Returns the
    discounted reward sum sum_k gamma^k r_{t+k} over the taken steps, the bootstrap discount
    gamma^m * (1 - terminal at the last taken step), m the number of taken steps, and the index of that
    last step (whose x_next / a_base_next the target's Q is evaluated at). Step 0 is always taken."""
    n = rewards.shape[1]
    taken = valid.clone()
    taken[:, 0] = True
    for k in range(1, n):
        taken[:, k] = taken[:, k - 1] & valid[:, k] & ~ended[:, k - 1]
    powers = gamma ** torch.arange(n, dtype=torch.float64, device=rewards.device)
    returns = (rewards.double() * taken * powers).sum(dim=1)
    steps = taken.sum(dim=1)
    last = steps - 1
    last_terminal = terminal.gather(1, last[:, None]).squeeze(1)
    discount = (gamma ** steps.double()) * (~last_terminal)
    return returns.float(), discount.float(), last


class TransitionReplay:
    """A ring of `capacity_rows` rows of `num_envs` transitions each (see the module docstring), stored on
    `storage_device` and sampled to `device` with `generator` (checkpointed by the trainer)."""

    def __init__(
        self,
        capacity_rows: int,
        num_envs: int,
        state_dim: int,
        action_dim: int,
        n_step: int,
        gamma: float,
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
        storage_device: torch.device | str = "cpu",
        demo: bool = False,
    ) -> None:
        if capacity_rows < 1 or num_envs < 1 or n_step < 1:
            raise ValueError(
                f"capacity_rows, num_envs and n_step must be >= 1, got {capacity_rows}, {num_envs}, {n_step}"
            )
        self.capacity_rows, self.num_envs = int(capacity_rows), int(num_envs)
        self.state_dim, self.action_dim = int(state_dim), int(action_dim)
        self.n_step, self.gamma = int(n_step), float(gamma)
        self.generator = generator
        self.device, self.storage_device = torch.device(device), torch.device(storage_device)
        # Every sampled row carries this flag (complementary_info["demo"]), so that a loss on the demo rows
        # of a mixed batch finds them whatever order the mixer concatenated its sources in.
        self.demo = bool(demo)
        self.storage: dict[str, Tensor] = {
            name: torch.zeros(self.capacity_rows, self.num_envs, *self._trailing(kind), dtype=dtype).to(
                self.storage_device
            )
            for name, (kind, dtype) in _FIELDS.items()
        }
        # Rows ever added; row L (logical) lives at L % capacity_rows while L >= total - capacity_rows.
        self.total = 0

    def _trailing(self, kind: str) -> tuple[int, ...]:
        return {"S": (self.state_dim,), "A": (self.action_dim,), "": ()}[kind]

    @property
    def rows(self) -> int:
        """Rows held now (each of `num_envs` transitions)."""
        return min(self.total, self.capacity_rows)

    def __len__(self) -> int:
        return self.rows * self.num_envs

    # -- writing ------------------------------------------------------------------------------------------

    def add(self, **row: Tensor) -> None:
        """One row: every env's transition of one vector-env step, each field (num_envs, ...) as in
        `_FIELDS` (`dynamics_mask` defaults to 1). A batched insert: one copy per field per step."""
        self.add_rows(**{k: v.unsqueeze(0) for k, v in row.items()})

    def add_rows(self, **rows: Tensor) -> None:
        """T consecutive rows at once, each field (T, num_envs, ...)."""
        missing = set(_FIELDS) - set(rows) - {"dynamics_mask"}
        unknown = set(rows) - set(_FIELDS)
        if missing or unknown:
            raise KeyError(f"transition fields missing {sorted(missing)}, unknown {sorted(unknown)}")
        count = next(iter(rows.values())).shape[0]
        if "dynamics_mask" not in rows:
            rows["dynamics_mask"] = torch.ones(count, self.num_envs)
        if count > self.capacity_rows:  # only the newest fit
            rows = {k: v[-self.capacity_rows :] for k, v in rows.items()}
            self.total += count - self.capacity_rows
            count = self.capacity_rows
        slots = (self.total + torch.arange(count)) % self.capacity_rows
        for name, (kind, dtype) in _FIELDS.items():
            value = rows[name].detach().to(self.storage_device, dtype)
            expected = (count, self.num_envs, *self._trailing(kind))
            if tuple(value.shape) != expected:
                raise ValueError(
                    f"transition field {name!r} has shape {tuple(value.shape)}, expected {expected}"
                )
            self.storage[name][slots.to(self.storage_device)] = value
        self.total += count

    def mark_cut(self) -> None:
        """End every env's episode at the newest row (the envs are about to be reset, so the next row starts
        new episodes): n-step windows stop there and bootstrap from its x_next."""
        if self.total:
            self.storage["ended"][(self.total - 1) % self.capacity_rows] = True

    # -- sampling -----------------------------------------------------------------------------------------

    def _gather(self, name: str, logical: Tensor, env: Tensor) -> Tensor:
        flat = self.storage[name].reshape(self.capacity_rows * self.num_envs, *self.storage[name].shape[2:])
        index = (logical % self.capacity_rows) * self.num_envs + env
        return flat[index.to(self.storage_device)]

    def sample_at(self, logical: Tensor, env: Tensor) -> BatchTransition:
        """The n-step transitions starting at rows `logical` (indices as added, within the held rows) of
        columns `env`, in LeRobot's batch layout:

        state/next_state: {"x", "a_base"} at the start and at the bootstrap row; action: a_exe; reward: the
        n-step discounted reward sum; done: the window ended in a terminal step; truncated: it ended in a
        truncation or cut; complementary_info: discount (gamma^m, 0 after a terminal step), x_next (the
        one-step next state, for the dynamics loss), dynamics_mask, steps (m), demo (1.0 in a demo replay)."""
        k = torch.arange(self.n_step)
        window = logical[:, None] + k[None, :]
        valid = window < self.total
        window = torch.where(valid, window, logical[:, None])
        envs = env[:, None].expand_as(window)
        rewards = self._gather("reward", window, envs)
        terminal = self._gather("terminal", window, envs)
        ended = self._gather("ended", window, envs)
        returns, discount, last = nstep_returns(
            rewards, terminal, ended, valid.to(rewards.device), self.gamma
        )
        boot = window.to(last.device).gather(1, last[:, None]).squeeze(1)
        last_terminal = terminal.gather(1, last[:, None]).squeeze(1)
        last_ended = ended.gather(1, last[:, None]).squeeze(1)

        def at(name: str, rows: Tensor) -> Tensor:
            return self._gather(name, rows, env).to(self.device)

        return BatchTransition(
            state={"x": at("x", logical), "a_base": at("a_base", logical)},
            action=at("a_exe", logical),
            reward=returns.to(self.device),
            next_state={"x": at("x_next", boot), "a_base": at("a_base_next", boot)},
            done=last_terminal.float().to(self.device),
            truncated=(last_ended & ~last_terminal).float().to(self.device),
            complementary_info={
                "discount": discount.to(self.device),
                "x_next": at("x_next", logical),
                "dynamics_mask": at("dynamics_mask", logical),
                "steps": (last + 1).float().to(self.device),
                "demo": torch.full((logical.shape[0],), float(self.demo), device=self.device),
            },
        )

    def sample(self, batch_size: int) -> BatchTransition:
        """`batch_size` n-step transitions drawn uniformly (with replacement) from the held ones."""
        if self.total == 0:
            raise RuntimeError("cannot sample from an empty replay")
        held = self.rows * self.num_envs
        draw = torch.randint(0, held, (int(batch_size),), generator=self.generator)
        logical = self.total - self.rows + draw // self.num_envs
        return self.sample_at(logical, draw % self.num_envs)

    def newest(self, count: int) -> dict[str, Tensor]:
        """The one-step fields of the newest `count` rows (or fewer), flattened over rows and envs."""
        count = min(int(count), self.rows)
        logical = torch.arange(self.total - count, self.total)
        slots = (logical % self.capacity_rows).to(self.storage_device)
        return {
            name: self.storage[name][slots]
            .reshape(count * self.num_envs, *self.storage[name].shape[2:])
            .to(self.device)
            for name in _FIELDS
        }

    # -- checkpoints and the rollback of an interrupted iteration -----------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """The held rows in the order they were added (tensors and ints: a `weights_only` load reads it)."""
        logical = torch.arange(self.total - self.rows, self.total)
        slots = (logical % self.capacity_rows).to(self.storage_device)
        return {
            "total": self.total,
            "capacity_rows": self.capacity_rows,
            "num_envs": self.num_envs,
            "rows": {name: self.storage[name][slots].cpu().clone() for name in _FIELDS},
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if int(state["capacity_rows"]) != self.capacity_rows or int(state["num_envs"]) != self.num_envs:
            raise ValueError(
                f"the replay state holds {state['capacity_rows']} rows of {state['num_envs']} envs, this "
                f"replay {self.capacity_rows} of {self.num_envs}"
            )
        for name in _FIELDS:
            self.storage[name].zero_()
        rows = state["rows"]
        held = int(rows["x"].shape[0])
        # Back to the slots they came from: logical row L lives at L % capacity_rows.
        self.total = int(state["total"]) - held
        if held:
            self.add_rows(**rows)
        if self.total != int(state["total"]):
            raise ValueError(f"the replay state is inconsistent: {held} rows for a total of {state['total']}")

    def mark(self, rows_ahead: int) -> dict[str, Any]:
        """What `rollback` needs to undo the next `rows_ahead` rows and a `mark_cut`: the counter, the slots
        those rows will overwrite and the newest row's `ended` flags."""
        count = min(int(rows_ahead), self.capacity_rows)
        slots = ((self.total + torch.arange(count)) % self.capacity_rows).to(self.storage_device)
        newest = (self.total - 1) % self.capacity_rows if self.total else None
        return {
            "total": self.total,
            "slots": slots,
            "saved": {name: self.storage[name][slots].clone() for name in _FIELDS},
            "newest_ended": None if newest is None else self.storage["ended"][newest].clone(),
        }

    def rollback(self, mark: dict[str, Any]) -> None:
        if self.total - mark["total"] > len(mark["slots"]):
            raise RuntimeError("more rows were added since the mark than it saved")
        for name in _FIELDS:
            self.storage[name][mark["slots"]] = mark["saved"][name]
        self.total = mark["total"]
        if mark["newest_ended"] is not None:
            self.storage["ended"][(self.total - 1) % self.capacity_rows] = mark["newest_ended"]
