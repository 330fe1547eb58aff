"""PGAPNet (eval mode): invariant to point order; batch of 1 equals the same scan inside a batch."""

from __future__ import annotations

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.checkpoint import build_place_model  # noqa: E402
from pnpgap.training.models.pgap_net import PGAPNet  # noqa: E402


def _trained_bn_model() -> PGAPNet:
    torch.manual_seed(0)
    model = PGAPNet()
    model.train()
    with torch.no_grad():  # move the BN statistics away from the identity
        for _ in range(2):
            model(torch.randn(4, 200, 3) * 5)
    return model.eval()


def test_point_order_does_not_matter() -> None:
    model = _trained_bn_model()
    points = torch.randn(2, 500, 3) * 10
    permuted = points[:, torch.randperm(500)]
    with torch.no_grad():
        torch.testing.assert_close(model(permuted), model(points), rtol=0, atol=1e-5)


def test_batch_of_one_equals_in_batch() -> None:
    model = _trained_bn_model()
    points = torch.randn(5, 300, 3) * 10
    with torch.no_grad():
        batch = model(points)
        singles = torch.cat([model(points[i : i + 1]) for i in range(5)])
    torch.testing.assert_close(singles, batch, rtol=0, atol=1e-5)
    torch.testing.assert_close(batch.norm(dim=1), torch.ones(5), rtol=0, atol=1e-5)


def test_place_model_with_and_without_slc() -> None:
    with_slc = build_place_model("pgap", {}, 6, slc=True)
    without = build_place_model("pgap", {}, 6, slc=False)
    points = torch.randn(3, 64, 3)
    descriptors, log_probs = with_slc.eval()(points)
    assert descriptors.shape == (3, 256) and log_probs is not None and log_probs.shape == (3, 6)
    torch.testing.assert_close(log_probs.exp().sum(dim=1), torch.ones(3), rtol=0, atol=1e-5)
    descriptors, log_probs = without.eval()(points)
    assert log_probs is None and descriptors.shape == (3, 256)
    # The SLC head adds exactly its own parameters; the descriptor network is the same size.
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(with_slc.descriptor) == count(without.descriptor) == 89_520
    assert count(with_slc.slc_head) == 256 * 256 + 256 + 256 * 64 + 64 + 64 * 6 + 6
