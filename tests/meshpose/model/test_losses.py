"""Contrastive vertex loss, background loss, clutter sampling and the clutter FIFO."""

import math

import pytest
import torch
import torch.nn.functional as F

from meshpose.model.losses import ClutterBank, background_loss, contrastive_vertex_loss, sample_clutter_features

KAPPA = 1 / 0.07


def toy():
    """One view of a 3-vertex mesh, d = 2 (plain python numbers for the reference)."""
    f = [[1.0, 0.0], [0.6, 0.8], [0.0, 1.0]]
    theta = [[0.8, 0.6], [0.0, 1.0], [-0.6, 0.8]]
    return f, theta


def dot(a, b):
    return sum(x * y for x, y in zip(a, b, strict=True))


def reference(f, theta, visible, excluded=(), clutter=(), weight=1.0, twins=None, twin_weight=0.0):
    """Mean over visible k of −log(e^{κ f_k·θ_k} / (Σ_{l ∉ N_k} e^{κ f_k·θ_l} + w Σ_c e^{κ f_k·c}
    + w_t e^{κ f_k·θ_twin(k)}))."""
    losses = []
    for k, fk in enumerate(f):
        if not visible[k]:
            continue
        denom = sum(math.exp(KAPPA * dot(fk, th)) for l, th in enumerate(theta) if (k, l) not in excluded)
        denom += weight * sum(math.exp(KAPPA * dot(fk, c)) for c in clutter)
        if twins is not None:
            denom += twin_weight * math.exp(KAPPA * dot(fk, theta[twins[k]]))
        losses.append(-(KAPPA * dot(fk, theta[k]) - math.log(denom)))
    return sum(losses) / len(losses)


def as_tensors(f, theta):
    return torch.tensor([f], dtype=torch.float64), torch.tensor([theta], dtype=torch.float64)


def test_matches_hand_computed_reference():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    loss = contrastive_vertex_loss(ft, tt, torch.ones(1, 3, dtype=torch.bool))
    assert loss.item() == pytest.approx(reference(f, theta, [1, 1, 1]), rel=1e-10)
    # The same as torch's cross-entropy on the κ-scaled similarity matrix.
    ce = F.cross_entropy(KAPPA * (ft[0] @ tt[0].T), torch.arange(3))
    assert loss.item() == pytest.approx(ce.item(), rel=1e-10)


def test_neighbours_are_excluded():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    nb = torch.zeros(3, 3, dtype=torch.bool)
    nb[0, 1] = nb[1, 0] = True
    visible = torch.tensor([[True, False, True]])
    loss = contrastive_vertex_loss(ft, tt, visible, nb)
    assert loss.item() == pytest.approx(reference(f, theta, [1, 0, 1], excluded={(0, 1), (1, 0)}), rel=1e-10)
    # Moving θ_1 (a neighbour of anchor 0) changes nothing for anchor 0, but it does without the exclusion.
    only0 = torch.tensor([[True, False, False]])
    moved = tt.clone()
    moved[0, 1] = torch.tensor([1.0, 0.0], dtype=torch.float64)
    assert contrastive_vertex_loss(ft, moved, only0, nb).item() == pytest.approx(
        contrastive_vertex_loss(ft, tt, only0, nb).item(), rel=1e-12)
    assert contrastive_vertex_loss(ft, moved, only0).item() != pytest.approx(
        contrastive_vertex_loss(ft, tt, only0).item(), rel=1e-3)


def test_twin_negative_counts_one_plus_w_times():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    twins = [2, 1, 0]  # vertex 1 is its own twin (on the up axis); 0 and 2 swap
    visible = torch.ones(1, 3, dtype=torch.bool)
    loss = contrastive_vertex_loss(ft, tt, visible, twins=torch.tensor(twins), twin_weight=5.0)
    assert loss.item() == pytest.approx(reference(f, theta, [1, 1, 1], twins=twins, twin_weight=5.0), rel=1e-10)
    assert loss.item() > contrastive_vertex_loss(ft, tt, visible).item()
    # weight 0 is NeMo's loss exactly
    assert contrastive_vertex_loss(ft, tt, visible, twins=torch.tensor(twins), twin_weight=0.0).item() == \
        contrastive_vertex_loss(ft, tt, visible).item()


def test_clutter_negatives_with_log_weight_offset():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    visible = torch.ones(1, 3, dtype=torch.bool)
    clutter = [[0.6, 0.8], [-1.0, 0.0]]
    loss = contrastive_vertex_loss(ft, tt, visible, clutter=torch.tensor(clutter, dtype=torch.float64),
                                   clutter_weight=0.005)
    assert loss.item() == pytest.approx(reference(f, theta, [1, 1, 1], clutter=clutter, weight=0.005), rel=1e-10)
    base = contrastive_vertex_loss(ft, tt, visible).item()
    assert loss.item() > base
    # Clutter aligned with f_k costs more than clutter pointing away from it.
    fk = ft[0, 1:2]
    only1 = torch.tensor([[False, True, False]])
    aligned = contrastive_vertex_loss(ft, tt, only1, clutter=fk.repeat(4, 1))
    opposite = contrastive_vertex_loss(ft, tt, only1, clutter=-fk.repeat(4, 1))
    assert aligned.item() > opposite.item() + 0.02  # 4 · 0.005 · e^κ against ~e^{0.96κ} + e^{0.8κ}
    assert opposite.item() == pytest.approx(contrastive_vertex_loss(ft, tt, only1).item(), abs=1e-6)


def test_invisible_vertices_are_ignored():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    visible = torch.tensor([[True, False, True]])
    loss = contrastive_vertex_loss(ft, tt, visible)
    changed = ft.clone()
    changed[0, 1] = torch.tensor([-1.0, 0.0], dtype=torch.float64)
    assert contrastive_vertex_loss(changed, tt, visible).item() == pytest.approx(loss.item(), rel=1e-12)
    assert loss.item() == pytest.approx(reference(f, theta, [1, 0, 1]), rel=1e-10)
    ft.requires_grad_(True)
    contrastive_vertex_loss(ft, tt, visible).backward()
    assert torch.all(ft.grad[0, 1] == 0) and ft.grad[0, 0].abs().sum() > 0
    nothing = contrastive_vertex_loss(ft, tt, torch.zeros(1, 3, dtype=torch.bool))
    assert nothing.item() == 0.0 and nothing.requires_grad


def test_batched_views_average_over_all_visible_anchors():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    f2 = torch.cat([ft, ft.flip(1)])
    t2 = torch.cat([tt, tt])
    vis = torch.tensor([[True, True, False], [False, True, True]])
    loss = contrastive_vertex_loss(f2, t2, vis)
    per_row = [reference(f, theta, [1, 0, 0]), reference(f, theta, [0, 1, 0]),
               reference(f[::-1], theta, [0, 1, 0]), reference(f[::-1], theta, [0, 0, 1])]
    assert loss.item() == pytest.approx(sum(per_row) / 4, rel=1e-10)


def test_view_weights_weigh_each_views_anchors():
    f, theta = toy()
    ft, tt = as_tensors(f, theta)
    f2, t2 = torch.cat([ft, ft.flip(1)]), torch.cat([tt, tt])
    vis = torch.tensor([[True, True, False], [False, True, True]])
    plain = contrastive_vertex_loss(f2, t2, vis).item()
    same = contrastive_vertex_loss(f2, t2, vis, view_weights=torch.tensor([2.0, 2.0])).item()
    assert same == pytest.approx(plain, rel=1e-12)  # equal weights: NeMo's mean
    first = (reference(f, theta, [1, 0, 0]) + reference(f, theta, [0, 1, 0])) / 2
    second = (reference(f[::-1], theta, [0, 1, 0]) + reference(f[::-1], theta, [0, 0, 1])) / 2
    only_first = contrastive_vertex_loss(f2, t2, vis, view_weights=torch.tensor([1.0, 0.0])).item()
    assert only_first == pytest.approx(first, rel=1e-10)
    mixed = contrastive_vertex_loss(f2, t2, vis, view_weights=torch.tensor([3.0, 1.0])).item()
    assert mixed == pytest.approx((3 * 2 * first + 2 * second) / 8, rel=1e-10)
    assert contrastive_vertex_loss(f2, t2, vis, view_weights=torch.zeros(2)).item() == 0.0


def test_background_loss_hand_computed():
    clutter = torch.tensor([[[1.0, 0.0], [0.0, 1.0]]])
    theta = torch.tensor([[[1.0, 0.0], [0.6, 0.8], [0.0, -1.0]]])
    # c·θ: (1, .6, 0) and (0, .8, −1) → mean 1.4/6
    assert background_loss(clutter, theta, weight=0.1).item() == pytest.approx(0.1 * 1.4 / 6)
    valid = torch.tensor([[True, False]])
    assert background_loss(clutter, theta, valid, weight=1.0).item() == pytest.approx(1.6 / 3)


def test_clutter_sampled_only_from_background_cells():
    fmap = torch.arange(2 * 3 * 16, dtype=torch.float32).view(2, 3, 4, 4)
    bg = torch.zeros(2, 4, 4, dtype=torch.bool)
    bg[0, 0, :] = True  # 4 background cells in image 0
    bg[1, 3, 3] = True  # 1 in image 1
    feats, valid = sample_clutter_features(fmap, bg, 3, torch.Generator().manual_seed(0))
    assert feats.shape == (2, 3, 3) and valid.tolist() == [[True] * 3, [True, False, False]]
    allowed0 = {tuple(fmap[0, :, 0, j].tolist()) for j in range(4)}
    assert all(tuple(x.tolist()) in allowed0 for x in feats[0])
    assert feats[1, 0].tolist() == fmap[1, :, 3, 3].tolist()
    assert len({tuple(x.tolist()) for x in feats[0]}) == 3  # distinct cells


def test_clutter_bank_fifo():
    bank = ClutterBank(size=4, d=1)
    assert bank.features.shape == (0, 1)
    bank.push(torch.tensor([[1.0], [2.0], [3.0]]))
    assert bank.features[:, 0].tolist() == [1.0, 2.0, 3.0]
    bank.push(torch.tensor([[4.0], [5.0]]))  # 5 overwrites the oldest (1)
    assert sorted(bank.features[:, 0].tolist()) == [2.0, 3.0, 4.0, 5.0]
    bank.push(torch.arange(10.0, 16.0)[:, None])  # more than the size: only the newest 4 stay
    assert sorted(bank.features[:, 0].tolist()) == [12.0, 13.0, 14.0, 15.0]
