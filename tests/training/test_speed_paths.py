"""The CPU speed-ups change no results: in-place ReLUs are bit-identical, fused AdamW matches."""

from __future__ import annotations

import copy

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import build_place_model  # noqa: E402
from pnpgap.training.config import load_config  # noqa: E402
from pnpgap.training.trainer import build_optimizer  # noqa: E402


def _step(model: torch.nn.Module, points: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
    for p in model.parameters():
        p.grad = None
    descriptors, log_probs = model(points)
    (descriptors[:, :7].sum() + log_probs[:, 0].sum()).backward()
    return descriptors.detach(), [p.grad.clone() for p in model.parameters()]


def test_in_place_relu_is_bit_identical() -> None:
    torch.manual_seed(0)
    fast = build_place_model("pgap", {}, 3, slc=True).train()
    slow = copy.deepcopy(fast)
    relus = [m for m in slow.modules() if isinstance(m, torch.nn.ReLU)]
    assert any(m.inplace for m in relus)
    for module in relus:
        module.inplace = False
    points = torch.randn(4, 256, 3) * 10
    out_fast, grads_fast = _step(fast, points)
    out_slow, grads_slow = _step(slow, points)
    assert torch.equal(out_fast, out_slow)
    assert all(torch.equal(a, b) for a, b in zip(grads_fast, grads_slow, strict=True))
    for a, b in zip(fast.state_dict().values(), slow.state_dict().values(), strict=True):
        assert torch.equal(a, b)  # BatchNorm running statistics too


def test_fused_adamw_follows_the_default_kernel() -> None:
    torch.manual_seed(1)
    base = build_place_model("pgap", {}, 3, slc=True).train()
    runs = {}
    for impl in ("default", "fused"):
        model = copy.deepcopy(base)
        config = load_config(overrides=[f"train.optimizer_impl={impl}", "train.lr=1e-3"])
        optimizer = build_optimizer(model, config)
        assert bool(optimizer.defaults.get("fused")) == (impl == "fused")
        generator = torch.Generator().manual_seed(2)
        for _ in range(5):
            _step(model, torch.randn(4, 128, 3, generator=generator))
            optimizer.step()
        runs[impl] = {n: p.detach().clone() for n, p in model.named_parameters()}
    start = dict(base.named_parameters())
    moved = max((p - start[n]).abs().max().item() for n, p in runs["default"].items())
    assert moved > 1e-3  # the steps did something
    # A Linear bias right before BatchNorm has a zero gradient up to rounding noise, which Adam
    # scales to full steps of either sign; those biases cancel in the output and are skipped.
    pre_bn = {
        f"descriptor.backbone.layers.{i}.bias"
        for i, layer in enumerate(base.descriptor.backbone.layers)
        if isinstance(layer, torch.nn.Linear)
    }
    compared = [n for n in runs["default"] if n not in pre_bn]
    assert len(compared) == len(runs["default"]) - 5
    for name in compared:
        torch.testing.assert_close(runs["fused"][name], runs["default"][name], rtol=1e-4, atol=1e-5)
