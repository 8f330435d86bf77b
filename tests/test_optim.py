"""KernelAdam: the compiled step equals torch's Adam; float64 master weights keep tiny steps."""

import numpy as np
import pytest
import torch

from sb3_mapprop import MAPProp
from sb3_mapprop.common.optim import KernelAdam


def test_kernel_adam_equals_torch_adam():
    torch.manual_seed(0)
    shapes = [(4, 8), (8,), (8, 2), (2,)]
    params_a = [torch.nn.Parameter(torch.randn(*s)) for s in shapes]
    params_b = [torch.nn.Parameter(p.detach().clone()) for p in params_a]
    groups = lambda ps: [{"params": ps[:2], "lr": 1e-2}, {"params": ps[2:], "lr": 1e-4}]  # noqa: E731
    opt_a, opt_b = KernelAdam(groups(params_a), eps=1e-8), torch.optim.Adam(groups(params_b), eps=1e-8)
    for pa, pb in zip(params_a, params_b, strict=True):
        pa.grad, pb.grad = torch.zeros_like(pa), torch.zeros_like(pb)
    for _ in range(5):
        for pa, pb in zip(params_a, params_b, strict=True):
            g = torch.randn_like(pa)
            pa.grad.copy_(g)
            pb.grad.copy_(g)
        opt_a.step()
        opt_b.step()
    for pa, pb in zip(params_a, params_b, strict=True):
        assert torch.allclose(pa, pb, atol=1e-6)
    state_b = opt_b.state_dict()["state"]
    for key, state in opt_a.state_dict()["state"].items():
        assert torch.allclose(state["exp_avg_sq"], state_b[key]["exp_avg_sq"], atol=1e-7)
        assert float(state["step"]) == float(state_b[key]["step"]) == 5.0


def _one_param(value: float, master_weights: bool, lr: float = 1e-8) -> tuple[torch.nn.Parameter, KernelAdam]:
    p = torch.nn.Parameter(torch.full((64,), value))
    p.grad = torch.full_like(p, -1.0)  # constant gradient: Adam moves each weight by lr every step
    return p, KernelAdam([p], lr=lr, eps=1e-9, master_weights=master_weights)


@pytest.mark.parametrize("path", ["kernel", "torch"])
def test_master_weights_keep_steps_below_float32_resolution(path):
    """lr 1e-8 on weights of 0.3 (ulp 3e-8): in place every step rounds away, with masters none do."""
    plain, plain_opt = _one_param(0.3, master_weights=False)
    kept, kept_opt = _one_param(0.3, master_weights=True)
    for _ in range(1000):
        plain_opt.step()
        kept_opt.step() if path == "kernel" else kept_opt._master_step_torch()
    assert torch.equal(plain, torch.full_like(plain, 0.3))  # 1000 steps of 1e-8, all lost
    master = kept_opt.state[kept]["master"]
    assert master.dtype == torch.float64
    np.testing.assert_allclose(master.numpy(), float(np.float32(0.3)) + 1000 * 1e-8, rtol=0, atol=1e-10)
    assert torch.equal(kept, master.float())


def test_master_torch_path_equals_kernel_path():
    torch.manual_seed(0)
    shapes = [(4, 8), (8,), (8, 2), (2,)]
    params_a = [torch.nn.Parameter(torch.randn(*s)) for s in shapes]
    params_b = [torch.nn.Parameter(p.detach().clone()) for p in params_a]
    groups = lambda ps: [{"params": ps[:2], "lr": 1e-2}, {"params": ps[2:], "lr": 1e-7}]  # noqa: E731
    opt_a, opt_b = (KernelAdam(groups(ps), eps=1e-9, master_weights=True) for ps in (params_a, params_b))
    for _ in range(20):
        for pa, pb in zip(params_a, params_b, strict=True):
            pa.grad = torch.randn_like(pa)
            pb.grad = pa.grad.clone()
        opt_a.step()
        opt_b._master_step_torch()
    for pa, pb in zip(params_a, params_b, strict=True):
        # equal up to float32 rounding of Adam's moments (about 1e-7 of a step)
        torch.testing.assert_close(opt_a.state[pa]["master"], opt_b.state[pb]["master"], rtol=0, atol=2e-8)
        torch.testing.assert_close(pa, pb, rtol=0, atol=2e-7)


def test_master_weights_survive_a_state_dict_round_trip_and_follow_outside_changes():
    p, opt = _one_param(0.3, master_weights=True)
    for _ in range(10):
        opt.step()
    saved = opt.state_dict()
    q, restored = _one_param(0.3, master_weights=True)
    with torch.no_grad():
        q.copy_(p)
    restored.load_state_dict(saved)
    assert restored.state[q]["master"].dtype == torch.float64
    assert torch.equal(restored.state[q]["master"], opt.state[p]["master"])  # not squeezed through float32
    with torch.no_grad():
        q.fill_(0.5)  # changed from outside: the master follows before the next step
    restored.step()
    np.testing.assert_allclose(restored.state[q]["master"].numpy(), 0.5 + 1e-8, rtol=0, atol=1e-12)


def test_master_weights_refuse_unsupported_options():
    p = torch.nn.Parameter(torch.zeros(3))
    with pytest.raises(ValueError, match="master_weights supports Adam without weight_decay"):
        KernelAdam([p], master_weights=True, weight_decay=0.1)


def test_mapprop_with_master_weights_saves_and_loads_them(tmp_path):
    kwargs = dict(policy_kwargs=dict(optimizer_kwargs=dict(eps=1e-9, master_weights=True)))
    model = MAPProp("MlpPolicy", "CartPole-v1", seed=0, **kwargs).learn(50)
    assert model.policy.optimizer.master_weights
    assert not MAPProp("MlpPolicy", "CartPole-v1").policy.optimizer.master_weights  # opt-in
    model.save(tmp_path / "model")
    loaded = MAPProp.load(tmp_path / "model", env=model.get_env())
    for p, q in zip(model.policy.parameters(), loaded.policy.parameters(), strict=True):
        master = loaded.policy.optimizer.state[q]["master"]
        assert master.dtype == torch.float64 and torch.equal(model.policy.optimizer.state[p]["master"], master)
        assert torch.equal(p, q)
    loaded.learn(20)  # and training goes on from them
