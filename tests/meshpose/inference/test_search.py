import numpy as np
import pytest
import torch
import trimesh
from rotation_helpers import deg, rot

from benchmarks.dense_search import estimate_pose_dense, refine_poses
from benchmarks.synthetic_maps import synthetic_feature_map
from meshpose.geometry.pose import pascal_pose_to_rotmat
from meshpose.inference.grid import PoseGrid, project_vertices
from meshpose.inference.refine import exp_so3, gradient_refine
from meshpose.inference.scoring import (
    GatherScorer,
    clutter_similarity_map,
    padded_similarity,
    score_poses,
    score_rotations,
    similarity_maps,
)
from meshpose.inference.search import estimate_pose, select_distinct_poses
from meshpose.model.camera import VirtualCamera

AZ, EL, TH = np.arange(0.0, 360.0, 10.0), np.arange(-20.0, 61.0, 10.0), np.arange(-20.0, 21.0, 10.0)


@pytest.fixture(scope="module")
def mesh():
    V = torch.tensor(trimesh.creation.icosphere(subdivisions=3, radius=0.55).vertices, dtype=torch.float32)
    gen = torch.Generator().manual_seed(0)
    features = torch.nn.functional.normalize(torch.randn(len(V), 32, generator=gen), dim=-1)
    return V, features


@pytest.fixture(scope="module")
def camera():
    return VirtualCamera(image_size=128)          # stride 4 → 32×32 feature maps


@pytest.fixture(scope="module")
def grid(mesh, camera):
    return PoseGrid.build(mesh[0], camera, AZ, EL, TH)


def test_projection_matches_the_virtual_camera(mesh, camera):
    V, _ = mesh
    R = torch.tensor(np.stack([rot(30, 10, 5), rot(200, -15, -10)]), dtype=torch.float32)
    g, vis = project_vertices(V, R, camera.image_size, camera.focal_px, camera.distance)
    uv, depth = camera.project(V, R)
    torch.testing.assert_close(g, camera.uv_to_grid(uv), atol=1e-5, rtol=0)
    # visible = front-facing: the nearer half of the convex sphere, never a vertex behind the centre plane
    assert 0.4 < vis.float().mean() < 0.55
    assert bool((depth[vis] < camera.distance).all())


def test_grid_shapes_and_cache_roundtrip(mesh, camera, grid, tmp_path):
    V, _ = mesh
    P = len(AZ) * len(EL) * len(TH)
    assert grid.grid.shape == (P, len(V), 2) and grid.visible.shape == (P, len(V))
    assert grid.angles.shape == (P, 3) and grid.rotations.shape == (P, 3, 3)
    grid.save(tmp_path / "grid.npz")
    again = PoseGrid.load(tmp_path / "grid.npz")
    torch.testing.assert_close(again.grid_kp, grid.grid_kp)
    assert again.focal_px == pytest.approx(camera.focal_px) and again.image_size == camera.image_size


def test_similarity_maps(mesh, camera):
    V, features = mesh
    fm = synthetic_feature_map(V, features, camera, rot(40, 10, 0))
    assert fm.shape == (32, 32, 32)
    np.testing.assert_allclose(torch.linalg.vector_norm(fm, dim=0).numpy(), 1.0, atol=1e-5)
    S = similarity_maps(fm, features)
    assert S.shape == (len(V), 32, 32)
    torch.testing.assert_close(S[:, 3, 5], features @ fm[:, 3, 5])


@pytest.mark.parametrize("pose", [(37.3, 12.7, 3.1), (201.4, -7.2, -12.5), (123.0, 44.4, 8.8)])
def test_off_grid_pose_is_recovered(mesh, camera, grid, pose):
    V, features = mesh
    R_true = rot(*pose)
    fm = synthetic_feature_map(V, features, camera, R_true)
    hyps = estimate_pose(fm, V, features, camera, grid, top_k=3)
    assert deg(hyps[0].rotation, R_true) < 2.0
    np.testing.assert_allclose(pascal_pose_to_rotmat(hyps[0].azimuth, hyps[0].elevation, hyps[0].theta),
                               hyps[0].rotation, atol=1e-9)


def test_top_k_hypotheses_are_distinct_and_sorted(mesh, camera, grid):
    V, features = mesh
    fm = synthetic_feature_map(V, features, camera, rot(80, 20, -5))
    hyps = estimate_pose(fm, V, features, camera, grid, top_k=3, nms_deg=20.0)
    assert len(hyps) == 3
    assert [h.score for h in hyps] == sorted((h.score for h in hyps), reverse=True)
    for a in range(3):
        for b in range(a + 1, 3):
            assert deg(hyps[a].rotation, hyps[b].rotation) >= 10.0


def test_true_pose_scores_higher_than_a_pose_30_degrees_away(mesh, camera):
    V, features = mesh
    a, e, t = 130.0, 15.0, 0.0
    fm = synthetic_feature_map(V, features, camera, rot(a, e, t))
    S = similarity_maps(fm, features)
    near = PoseGrid.build(V, camera, [a, a + 30.0], [e], [t])
    scores = score_poses(S, near)
    assert float(scores[0]) > float(scores[1]) + 0.2
    tilted = PoseGrid.build(V, camera, [a], [e, e + 30.0], [t])
    s2 = score_poses(S, tilted)
    assert float(s2[0]) > float(s2[1]) + 0.2


def test_refinement_climbs_and_background_term(mesh, camera):
    V, features = mesh
    R_true = rot(60, 5, 2)
    clutter = torch.nn.functional.normalize(torch.randn(4, 32, generator=torch.Generator().manual_seed(3)), dim=-1)
    fm = synthetic_feature_map(V, features, camera, R_true, background_features=clutter)
    init = np.radians([[66.0, 10.0, -2.0]])
    angles, scores = refine_poses(fm, V, camera, init, steps=40, lr=0.02, features=features)
    R = pascal_pose_to_rotmat(angles[0, 0], angles[0, 1], angles[0, 2])
    assert deg(R, R_true) < 2.0 and angles.shape == (1, 3) and scores.shape == (1,)
    hyps = estimate_pose(fm, V, features, camera, PoseGrid.build(V, camera, AZ, EL, TH), top_k=1,
                         clutter_features=clutter)
    assert deg(hyps[0].rotation, R_true) < 2.0


def test_coarser_feature_map_still_accurate(mesh):
    V, features = mesh
    cam = VirtualCamera(image_size=128, feature_stride=8)             # 16×16 feature map
    grid = PoseGrid.build(V, cam, AZ, EL, TH)
    R_true = rot(250.5, 22.2, -4.4)
    fm = synthetic_feature_map(V, features, cam, R_true)
    assert fm.shape[1:] == (16, 16)
    hyps = estimate_pose(fm, V, features, cam, grid, top_k=1)
    assert deg(hyps[0].rotation, R_true) < 3.0


def test_select_distinct_poses():
    R = np.stack([rot(0, 0, 0), rot(5, 0, 0), rot(90, 0, 0), rot(95, 0, 0)])
    assert select_distinct_poses(R, [1.0, 0.9, 0.8, 0.95], top_k=3, min_separation_deg=20.0) == [0, 3]


# ------------------------------------------------------------------------------------------------ gather scoring
@pytest.mark.parametrize("focal_scale", [1.0, 1.6])      # 1.6: the sphere overflows the image (inside test used)
def test_gather_scoring_equals_grid_sample_scoring(mesh, focal_scale):
    V, features = mesh
    size = 128
    cam = (size, VirtualCamera(image_size=size).focal_px * focal_scale, 5.0)
    gen = torch.Generator().manual_seed(5)
    fm = torch.nn.functional.normalize(torch.randn(32, 32, 32, generator=gen), dim=0)     # random unit map
    clutter = torch.nn.functional.normalize(torch.randn(3, 32, generator=gen), dim=-1)
    grid = PoseGrid.build(V, cam, np.arange(0.0, 360.0, 40.0), [-20.0, 15.0, 50.0], [-10.0, 20.0])
    flat = padded_similarity(fm, features)
    assert GatherScorer(flat, (32, 32), V, cam).always_inside == (focal_scale == 1.0)
    S = similarity_maps(fm, features)
    bg = clutter_similarity_map(fm, clutter)
    for background in (None, bg):
        ref = score_poses(S, grid, background_map=background, method="grid_sample")
        got = score_poses(S, grid, background_map=background, method="gather")
        torch.testing.assert_close(got, ref, atol=1e-5, rtol=0)
    direct = score_rotations(flat, (32, 32), V, torch.as_tensor(grid.rotations, dtype=torch.float32), cam)
    torch.testing.assert_close(direct, score_poses(S, grid, method="grid_sample"), atol=1e-5, rtol=0)
    flat_bg = padded_similarity(fm, features, clutter, background_weight=0.5)
    torch.testing.assert_close(score_rotations(flat_bg, (32, 32), V, torch.as_tensor(grid.rotations), cam),
                               score_poses(S, grid, background_map=bg, background_weight=0.5, method="grid_sample"),
                               atol=1e-5, rtol=0)


def test_gather_score_gradient_matches_finite_differences(mesh, camera):
    V, features = mesh
    fm = synthetic_feature_map(V, features, camera, rot(40, 10, 5), sigma_cells=1.5)
    flat = padded_similarity(fm, features).double()
    scorer = GatherScorer(flat, (32, 32), V.double(), camera)
    R = rot(44, 13, 3)[None]
    _, g = scorer(R, grad=True)
    eps = 1e-5
    numeric = []
    for i in range(3):
        w = np.zeros(3)
        w[i] = eps
        numeric.append(float(scorer(exp_so3(w) @ R) - scorer(exp_so3(-w) @ R)) / (2 * eps))
    np.testing.assert_allclose(g[0].numpy(), numeric, rtol=1e-4, atol=1e-6)


def test_gradient_refine_climbs_to_the_true_pose_and_merges_starts(mesh, camera):
    V, features = mesh
    R_true = rot(100, 20, -5)
    fm = synthetic_feature_map(V, features, camera, R_true)
    scorer = GatherScorer(padded_similarity(fm, features), (32, 32), V, camera)
    starts = np.stack([rot(106, 26, -1), rot(95, 14, -9), rot(280, 20, 0)])
    R, scores, iterations, kept = gradient_refine(scorer, starts, np.radians(7.5), 40, np.radians(0.2),
                                                  merge_rad=np.radians(10))
    assert deg(R[0], R_true) < 1.5 and iterations < 40
    assert list(kept) == [True, False, True] or list(kept) == [False, True, True]   # one of the two merged
    assert scores[0] >= float(scorer(starts[:1])[0])


def test_evaluate_grid_uses_a_coarse_subgrid_and_recovers_off_grid_poses(mesh, camera):
    V, features = mesh
    grid = PoseGrid.build(V, camera, np.arange(0.0, 360.0, 7.5), np.arange(-60.0, 75.1, 7.5),
                          np.arange(-45.0, 45.1, 7.5))
    tables = grid.search_tables(V, (32, 32))
    assert list(tables.stride) == [2, 2, 2] and tables.coarse_shape == (24, 10, 7) and tables.azimuth_wraps
    assert len(tables.coarse_vertex_index) == 162
    assert grid.search_tables(V, (32, 32)) is tables                                 # cached
    for pose in [(33.3, 11.1, 4.4), (318.0, 37.0, -13.0)]:
        R_true = rot(*pose)
        fm = synthetic_feature_map(V, features, camera, R_true)
        hyps = estimate_pose(fm, V, features, camera, grid, top_k=3, refine_steps=30)
        assert deg(hyps[0].rotation, R_true) < 2.0
        assert [h.score for h in hyps] == sorted((h.score for h in hyps), reverse=True)
        dense = estimate_pose_dense(fm, V, features, camera, grid, top_k=1, refine_steps=30)
        assert deg(hyps[0].rotation, dense[0].rotation) < 2.0


def test_coarse_scores_are_nearest_cell_means(mesh, camera):
    V, features = mesh
    grid = PoseGrid.build(V, camera, np.arange(0.0, 360.0, 7.5), [0.0, 7.5, 15.0], [0.0, 7.5])
    tables = grid.search_tables(V, (32, 32), coarse_vertices=100)
    fm = synthetic_feature_map(V, features, camera, rot(70, 5, 0))
    S = similarity_maps(fm, features)
    got = tables.coarse_scores(padded_similarity(fm, features))
    sub = tables.coarse_vertex_index
    g = grid.grid_kp[sub][:, tables.coarse_index]                                     # (Kc, Pc, 2)
    vis = grid.visible_kp[sub][:, tables.coarse_index]
    col = torch.round((g[..., 0] + 1) * 16 - 0.5).long().clamp(0, 31)
    row = torch.round((g[..., 1] + 1) * 16 - 0.5).long().clamp(0, 31)
    values = S[sub[:, None], row, col]
    expected = (values * vis).sum(0) / vis.sum(0).clamp_min(1)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=0)


def test_grid_poses_only_and_axes_survive_the_cache(mesh, camera, tmp_path):
    V, features = mesh
    grid = PoseGrid.build(V, camera, np.arange(0.0, 360.0, 7.5), [0.0, 7.5, 15.0, 22.5], [-7.5, 0.0, 7.5])
    grid.save(tmp_path / "g.npz")
    again = PoseGrid.load(tmp_path / "g.npz")
    assert again.shape == grid.shape == (48, 4, 3)
    fm = synthetic_feature_map(V, features, camera, rot(52.5, 15.0, 0.0))
    hyps = estimate_pose(fm, V, features, camera, again, top_k=2, refine_steps=0)
    assert deg(hyps[0].rotation, rot(52.5, 15.0, 0.0)) < 1e-6                      # a grid pose, off the sub-grid


@pytest.mark.parametrize("with_clutter", [False, True])
def test_the_search_on_numpy_arrays_is_the_search_on_torch_tensors(mesh, camera, grid, with_clutter):
    """The exported estimator searches numpy feature maps (no torch): the same hypotheses, to float rounding,
    as on torch tensors — coarse scores, local maxima, refinement and fill-up alike."""
    V, features = mesh
    clutter = torch.nn.functional.normalize(torch.randn(4, 32, generator=torch.Generator().manual_seed(5)), dim=-1)
    for pose in ((37.3, 12.7, 3.1), (201.4, -7.2, -12.5)):
        fm = synthetic_feature_map(V, features, camera, rot(*pose),
                                   background_features=clutter if with_clutter else None)
        kwargs = {"top_k": 3, "clutter_features": clutter if with_clutter else None, "background_weight": 0.5}
        on_torch = estimate_pose(fm, V, features, camera, grid, **kwargs)
        kwargs["clutter_features"] = None if not with_clutter else clutter.numpy()
        on_numpy = estimate_pose(fm.numpy(), V.numpy(), features.numpy(), camera, grid, **kwargs)
        assert len(on_numpy) == len(on_torch) == 3
        for a, b in zip(on_torch, on_numpy, strict=True):
            assert deg(a.rotation, b.rotation) < 1e-3 and a.score == pytest.approx(b.score, abs=1e-6)
    numpy_tables = grid.search_tables(V, (32, 32), "numpy")
    assert isinstance(numpy_tables.coarse_cells, np.ndarray) and isinstance(numpy_tables.vertices, np.ndarray)
