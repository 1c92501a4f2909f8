"""The rollout buffer: next-state targets and the dynamics mask across resets, GAE wiring, minibatches."""

import pytest
import torch

from lerobot_korr.rl.buffer import RolloutBuffer


def _filled_buffer(done_at: set[tuple[int, int]], steps: int = 3, envs: int = 2) -> RolloutBuffer:
    buf = RolloutBuffer(steps, envs, state_dim=2, action_dim=1)
    for t in range(steps):
        x = torch.tensor([[10.0 * t + e, -(10.0 * t + e)] for e in range(envs)])
        done = torch.tensor([1.0 if (t, e) in done_at else 0.0 for e in range(envs)])
        buf.add(
            x=x,
            a_base=torch.full((envs, 1), float(t)),
            residual=torch.zeros(envs, 1),
            a_exe=torch.full((envs, 1), float(t) + 0.5),
            log_prob=torch.zeros(envs),
            value=torch.zeros(envs),
            reward=torch.ones(envs),
            done=done,
        )
    return buf


def test_next_states_and_mask_across_a_reset():
    buf = _filled_buffer(done_at={(1, 0)})
    x_last = torch.tensor([[30.0, -30.0], [31.0, -31.0]])
    buf.finish(x_last, next_value=torch.zeros(2), gamma=0.9, gae_lambda=0.9)
    # Within an episode the target is the next row; the last row's is the state after the rollout.
    assert torch.equal(buf.x_next[0, 0], buf.x[1, 0])
    assert torch.equal(buf.x_next[1, 1], buf.x[2, 1])
    assert torch.equal(buf.x_next[2], x_last)
    # Env 0's episode ended at t=1: x[2, 0] is a new episode's first observation, so (x_1, a_1, x_2) is not a
    # transition of the dynamics and is masked out; every other row is kept.
    expected_mask = torch.ones(3, 2)
    expected_mask[1, 0] = 0.0
    assert torch.equal(buf.dynamics_mask, expected_mask)


def test_gae_does_not_bootstrap_across_the_reset():
    buf = _filled_buffer(done_at={(1, 0)})
    buf.finish(torch.zeros(2, 2), next_value=torch.tensor([100.0, 100.0]), gamma=1.0, gae_lambda=1.0)
    # Values are 0 and rewards 1: env 0's episode [t0, t1] returns 2, 1; its new episode (t2) bootstraps 100.
    assert buf.returns[:, 0].tolist() == pytest.approx([2.0, 1.0, 101.0])
    assert buf.returns[:, 1].tolist() == pytest.approx([103.0, 102.0, 101.0])


def test_minibatches_cover_every_row_once_per_epoch():
    buf = _filled_buffer(done_at=set(), steps=4, envs=3)
    buf.finish(torch.zeros(3, 2), torch.zeros(3), 0.9, 0.9)
    seen = []
    for mb in buf.minibatches(num_minibatches=4, generator=torch.Generator().manual_seed(0)):
        assert mb.x.shape == (3, 2) and mb.a_exe.shape == (3, 1) and mb.dynamics_mask.shape == (3,)
        # Rows stay aligned: a_exe = t + 0.5 and x = 10 t + e belong to the same transition.
        assert torch.equal(torch.div(mb.x[:, 0], 10, rounding_mode="floor"), mb.a_exe[:, 0] - 0.5)
        seen += mb.x[:, 0].tolist()
    assert sorted(seen) == sorted(buf.x[..., 0].flatten().tolist())


def test_buffer_guards():
    buf = _filled_buffer(done_at=set(), steps=2)
    with pytest.raises(IndexError):
        buf.add(
            *(torch.zeros(2, 2), torch.zeros(2, 1), torch.zeros(2, 1), torch.zeros(2, 1)),
            *(torch.zeros(2),) * 4,
        )
    partial = RolloutBuffer(3, 2, 2, 1)
    with pytest.raises(RuntimeError, match="holds 0 of 3"):
        partial.finish(torch.zeros(2, 2), torch.zeros(2), 0.9, 0.9)
