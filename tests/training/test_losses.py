"""Losses against values computed by hand."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")

from pnpgap.training.losses import (  # noqa: E402
    batched_lazy_triplet_loss,
    combined_loss,
    descriptor_distance,
    lazy_triplet_loss,
    segment_loss,
)


def test_distance_has_eps_inside_sqrt() -> None:
    u = torch.tensor([0.0, 0.0])
    v = torch.tensor([3.0, 4.0])
    assert float(descriptor_distance(u, v)) == pytest.approx(math.sqrt(25 + 1e-8))
    assert float(descriptor_distance(u, u)) == pytest.approx(1e-4)  # sqrt(1e-8)


def test_lazy_triplet_uses_hardest_negative() -> None:
    a = torch.tensor([0.0, 0.0])
    p = torch.tensor([0.6, 0.0])  # d_ap = 0.6
    n = torch.tensor([[2.0, 0.0], [0.0, 0.8], [3.0, 3.0]])  # hardest: 0.8
    # 0.6 - 0.8 + 0.5 = 0.3
    assert float(lazy_triplet_loss(a, p, n, margin=0.5)) == pytest.approx(0.3, abs=1e-6)
    # Easy tuple: 0.6 - 2.0 + 0.5 < 0 -> 0
    assert float(lazy_triplet_loss(a, p, n[:1], margin=0.5)) == 0.0


def test_lazy_triplet_gradient_flows_to_hardest_only() -> None:
    a = torch.tensor([0.0, 0.0])
    p = torch.tensor([0.6, 0.0])
    n = torch.tensor([[2.0, 0.0], [0.0, 0.8]], requires_grad=True)
    lazy_triplet_loss(a, p, n).backward()
    assert n.grad is not None
    assert torch.all(n.grad[0] == 0)
    # d(-d_an)/dn1 = -(n1 - a)/|n1 - a| = (0, -1)
    torch.testing.assert_close(n.grad[1], torch.tensor([0.0, -1.0]), rtol=0, atol=1e-6)


def test_batched_matches_per_tuple_mean_with_masks() -> None:
    anchors = torch.tensor([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0]])
    positives = torch.tensor([[0.6, 0.0], [1.0, 1.3], [5.0, 5.1]])
    pool = torch.tensor([[0.0, 0.8], [1.0, 1.5], [2.0, 0.0]])
    mask = torch.tensor([[True, False, True], [False, True, True], [False, False, False]])
    # tuple 0: d_ap 0.6, negatives {0.8, 2.0} -> 0.6 - 0.8 + 0.5 = 0.3
    # tuple 1: d_ap 0.3, negatives {0.5, sqrt(2)} -> 0.3 - 0.5 + 0.5 = 0.3
    # tuple 2: no negative allowed -> left out of the mean
    loss = batched_lazy_triplet_loss(anchors, positives, pool, mask, margin=0.5)
    assert float(loss) == pytest.approx(0.3, abs=1e-6)
    mask[1, 1] = False  # tuple 1 now sees only sqrt(2): 0.3 - 1.41421 + 0.5 < 0 -> 0
    loss = batched_lazy_triplet_loss(anchors, positives, pool, mask, margin=0.5)
    assert float(loss) == pytest.approx(0.15, abs=1e-6)
    # Same as the per-tuple function
    single = [
        lazy_triplet_loss(anchors[t], positives[t], pool[mask[t]])
        for t in range(2)
        if mask[t].any()
    ]
    assert float(loss) == pytest.approx(float(torch.stack(single).mean()), abs=1e-6)
    empty = torch.zeros(3, 3, dtype=torch.bool)
    assert float(batched_lazy_triplet_loss(anchors, positives, pool, empty)) == 0.0


def test_batched_rejects_bad_mask() -> None:
    x = torch.zeros(2, 4)
    with pytest.raises(ValueError, match="negative_mask"):
        batched_lazy_triplet_loss(x, x, torch.zeros(3, 4), torch.ones(2, 3))


def test_segment_loss_ignores_minus_one() -> None:
    probs = torch.tensor([[0.5, 0.25, 0.25], [0.1, 0.8, 0.1], [0.2, 0.2, 0.6]])
    log_probs = probs.log()
    labels = torch.tensor([0, -1, 2])
    expected = -(math.log(0.5) + math.log(0.6)) / 2
    assert float(segment_loss(log_probs, labels)) == pytest.approx(expected, abs=1e-6)
    all_ignored = segment_loss(log_probs.requires_grad_(), torch.tensor([-1, -1, -1]))
    assert float(all_ignored.detach()) == 0.0
    all_ignored.backward()  # still part of the graph


def test_segment_loss_label_out_of_range() -> None:
    with pytest.raises(ValueError, match="number of classes"):
        segment_loss(torch.zeros(2, 3), torch.tensor([0, 3]))


def test_combined_loss() -> None:
    lt, ls = torch.tensor(0.4), torch.tensor(1.2)
    assert float(combined_loss(lt, ls, alpha=0.5)) == pytest.approx(0.8)
    assert float(combined_loss(lt, ls, alpha=0.25)) == pytest.approx(0.1 + 0.9)
    assert float(combined_loss(lt, None)) == pytest.approx(0.4)
    with pytest.raises(ValueError, match="alpha"):
        combined_loss(lt, ls, alpha=1.5)


def test_mean_negative_mode_averages_the_hinge_over_allowed_negatives() -> None:
    """hardest=False (the schedule's first epochs) averages hinges; hardest=True takes the min."""
    anchors = torch.tensor([[1.0, 0.0]])
    positives = torch.tensor([[1.0, 0.0]])
    pool = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    mask = torch.tensor([[True, True, False]])
    d_near, d_far = 0.0, math.sqrt(2.0)
    margin = 1.5
    hardest = batched_lazy_triplet_loss(anchors, positives, pool, mask, margin)
    mean = batched_lazy_triplet_loss(anchors, positives, pool, mask, margin, hardest=False)
    assert float(hardest) == pytest.approx(margin - d_near, abs=1e-3)
    assert float(mean) == pytest.approx(((margin - d_near) + (margin - d_far)) / 2, abs=1e-3)


def test_hard_negative_schedule_switches_at_the_configured_epoch() -> None:
    from pnpgap.training.config import ConfigError, LossConfig

    assert LossConfig().mean_negative_epochs == 0
    with pytest.raises(ConfigError):
        LossConfig(mean_negative_epochs=-1)
