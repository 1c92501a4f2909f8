"""The frozen base's TorchScript runtime (issue 28): the same chunks as eager within the stated tolerance,
at any batch size and from several threads, the policy's save untouched, and refused where it cannot run."""

from __future__ import annotations

import pytest
import torch
from policy_fixtures import chunks_from_threads, make_act_base, make_diffusion_base, random_observation

from lerobot_korr.policy.base import FrozenBase
from lerobot_korr.policy.base_runtime import GRAPH_TOLERANCE, GraphForward
from lerobot_korr.policy.configuration_korr import KORRConfig
from lerobot_korr.policy.modeling_korr import KORRPolicy
from lerobot_korr.scripts.evaluate import load_policy


@pytest.fixture(scope="module")
def base_dir(tmp_path_factory):
    return make_diffusion_base(tmp_path_factory.mktemp("runtime_dp"), n_obs_steps=2)


def _chunks(base: FrozenBase, batches: tuple[int, ...]) -> list[torch.Tensor]:
    with torch.no_grad():
        return [base.chunk(base.normalize(random_observation(b, seed=b))) for b in batches]


def test_graph_chunks_match_eager_at_every_batch_size(base_dir):
    eager = FrozenBase(base_dir, "cpu", 4, "DDIM", initial_noise="zero")
    graph = FrozenBase(base_dir, "cpu", 4, "DDIM", initial_noise="zero", runtime="torchscript")
    unet = graph.policy.diffusion.unet
    assert isinstance(unet.forward, GraphForward)
    batches = (4, 1, 7)  # traced at 4; the batch dimension stays free
    for a, b in zip(_chunks(eager, batches), _chunks(graph, batches), strict=True):
        assert not torch.equal(a, torch.zeros_like(a))
        torch.testing.assert_close(b, a, atol=GRAPH_TOLERANCE, rtol=0)
    assert len(unet.forward._graphs) == 1
    # The weights are the module's own under both runtimes, and "eager" restores its forward.
    eager_state = eager.policy.state_dict()
    for name, value in graph.policy.state_dict().items():
        assert torch.equal(value, eager_state[name]), name
    graph.use_runtime("eager")
    assert "forward" not in unet.__dict__ and graph.runtime == "eager"
    assert torch.equal(_chunks(graph, (4,))[0], _chunks(eager, (4,))[0])


def test_graph_is_traced_once_for_threads_that_sample_together(base_dir):
    base = FrozenBase(base_dir, "cpu", 4, "DPMSolver++", initial_noise="fixed", runtime="torchscript")
    normalized = base.normalize(random_observation(4, seed=3))
    inputs = {k: normalized[k].unsqueeze(1).expand(-1, 2, -1) for k in base.input_keys}
    outputs = chunks_from_threads(base, inputs)
    assert len(base.policy.diffusion.unet.forward._graphs) == 1
    alone = base.predict_chunk(inputs)
    for chunks in outputs:
        for chunk in chunks:
            assert torch.equal(chunk, alone)


def test_korr_policy_saves_and_loads_its_base_runtime(base_dir, tmp_path):
    small = dict(obs_lift_dim=16, lift_hidden_dims=(32,), actor_hidden_size=32, critic_hidden_size=32)
    policy = KORRPolicy(
        KORRConfig(device="cpu", base_policy_path=str(base_dir), base_runtime="torchscript", **small)
    )
    eager = KORRPolicy(KORRConfig(device="cpu", base_policy_path=str(base_dir), **small))
    assert set(policy._own_state_dict()) == set(eager._own_state_dict())
    policy.save_pretrained(tmp_path / "save")
    loaded = KORRPolicy.from_pretrained(tmp_path / "save")
    assert loaded.config.base_runtime == "torchscript" and loaded.frozen_base.runtime == "torchscript"
    # The eval CLI's override applies to a korr save too (another rounding, the same weights).
    switched = load_policy(str(tmp_path / "save"), base_runtime="eager")
    assert switched.frozen_base.runtime == "eager" and switched.config.base_runtime == "eager"


def test_refused_runtimes_name_themselves(base_dir, tmp_path):
    with pytest.raises(ValueError, match="base_runtime must be one of"):
        KORRConfig(base_policy_path=str(base_dir), base_runtime="onnx")
    with pytest.raises(ValueError, match="base_runtime must be one of"):
        FrozenBase(base_dir, "cpu", runtime="onnx")
    act_dir = make_act_base(tmp_path / "act")
    with pytest.raises(ValueError, match="base_runtime='torchscript' needs a diffusion base"):
        FrozenBase(act_dir, "cpu", runtime="torchscript")
    FrozenBase(act_dir, "cpu", runtime="eager")
    graph = FrozenBase(base_dir, "cpu", runtime="torchscript").policy.diffusion.unet
    with pytest.raises(TypeError, match="on tensors only"):
        graph(torch.zeros(1, 16, 4), 5, global_cond=torch.zeros(1, 8))
