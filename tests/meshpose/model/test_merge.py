import numpy as np
import pytest
import torch
import trimesh
from rotation_helpers import deg
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from meshpose.geometry.pose import pascal_pose_to_extrinsics, project_points, rot_z
from meshpose.model.alignment import (
    AlignmentSearcher,
    alignment_feature_distance,
    alignment_scores,
    flip_about_up,
    search_alignment,
)
from meshpose.model.flip_labels import inconsistent_triplets, relative_rotation_cycle_errors, solve_flip_labels
from meshpose.model.merge import (
    category_from_alignments,
    compose_view_rotations,
    merge_faithful,
    merge_meshes,
    merge_robust,
)
from meshpose.model.sphere_features import SphereNeighbourTable, interpolate_mesh_features


def unit(x):
    return torch.nn.functional.normalize(x, dim=-1)


@pytest.fixture(scope="module")
def vertices():
    return torch.tensor(trimesh.creation.icosphere(subdivisions=3, radius=0.55).vertices, dtype=torch.float32)


@pytest.fixture(scope="module")
def searcher(vertices):
    return AlignmentSearcher(vertices, n_coarse=4000)


def random_features(K, d, seed):
    return unit(torch.randn(K, d, generator=torch.Generator().manual_seed(seed)))


def rotated_copy(vertices, features, R_anchor_from_other, noise, seed):
    """Features of a mesh whose frame relates to the anchor's by R: its vertex n sees the anchor at R·V_n."""
    R = torch.tensor(R_anchor_from_other, dtype=torch.float32)
    moved = interpolate_mesh_features(vertices, features, vertices @ R.T)
    g = torch.Generator().manual_seed(seed)
    return unit(moved + noise * torch.randn(moved.shape, generator=g) / np.sqrt(moved.shape[1]))


def test_neighbour_table_matches_kdtree(vertices):
    table = SphereNeighbourTable(vertices)
    pts = unit(torch.randn(4000, 3, generator=torch.Generator().manual_seed(0))) * 0.55
    idx, dist = table.query(pts, 4)
    ref_d, ref_i = cKDTree(vertices.numpy()).query(pts.numpy(), k=4)
    same = np.mean([set(a) == set(b) for a, b in zip(idx.numpy(), ref_i, strict=True)])
    assert same > 0.995
    np.testing.assert_allclose(dist.numpy()[:, 0], ref_d[:, 0], atol=1e-4)
    idx1, _ = table.query(pts, 1)
    assert np.mean(idx1.numpy()[:, 0] == ref_i[:, 0]) > 0.999


def test_interpolation_at_vertices_returns_the_features(vertices):
    F = random_features(len(vertices), 16, 1)
    for mode in ("idw", "nearest"):
        out = interpolate_mesh_features(vertices, F, vertices, mode=mode)
        assert out.shape == F.shape and out.dtype == torch.float32
        np.testing.assert_allclose(out.numpy(), F.numpy(), atol=1e-3)
    j = int(torch.linalg.vector_norm(vertices[1:] - vertices[0], dim=-1).argmin()) + 1   # a neighbour of vertex 0
    mid = 0.5 * (vertices[0] + vertices[j])
    out = interpolate_mesh_features(vertices, F, mid[None])
    np.testing.assert_allclose(torch.linalg.vector_norm(out, dim=-1).numpy(), 1.0, atol=1e-5)
    assert float(out[0] @ F[0]) > 0.3 and float(out[0] @ F[j]) > 0.3


def test_alignment_scores_peak_at_identity(vertices):
    F = random_features(len(vertices), 32, 2)
    R = np.concatenate([np.eye(3)[None], Rotation.random(50, random_state=0).as_matrix()])
    s = alignment_scores(vertices, F, F, R, sample_points="vertices")     # the paper's form: at the vertices
    assert s.shape == (51,)
    assert float(s[0]) == pytest.approx(1.0, abs=1e-4)
    assert float(s[1:].max()) < 0.5
    g = alignment_scores(vertices, F, F, R)                                  # generic points, both interpolated
    assert int(g.argmax()) == 0 and float(g[1:].max()) < 0.5 * float(g[0])
    assert alignment_feature_distance(vertices, F, F, np.eye(3)) == pytest.approx(0.0, abs=1e-3)
    # unrelated random features: unit vectors ~√2 apart
    G = random_features(len(vertices), 32, 3)
    assert 1.2 < alignment_feature_distance(vertices, F, G, np.eye(3)) < 1.6


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_search_recovers_a_known_rotation(vertices, searcher, seed):
    A = random_features(len(vertices), 32, 10 + seed)
    R_true = Rotation.random(random_state=100 + seed).as_matrix()
    B = rotated_copy(vertices, A, R_true, noise=0.5, seed=seed)
    result = searcher.search(A, B)
    assert deg(result.rotation, R_true) < 5.0
    assert result.feature_distance < 0.8
    assert len(result.hypotheses) == 3
    assert result.hypotheses[0].score >= result.hypotheses[1].score
    # the top-k modes are distinct (≥ min_separation/2 after refinement)
    R = [h.rotation for h in result.hypotheses]
    assert min(deg(R[a], R[b]) for a in range(3) for b in range(a + 1, 3)) >= 15.0


def test_search_alignment_function_and_flip(vertices):
    A = random_features(len(vertices), 32, 20)
    flip = rot_z(np.pi)
    np.testing.assert_allclose(flip_about_up(np.eye(3)), flip, atol=1e-12)
    B = rotated_copy(vertices, A, flip, noise=0.3, seed=5)
    result = search_alignment(vertices, A, B, n_coarse=2000)
    assert deg(result.rotation, flip) < 5.0


def test_tau_merge_gates_unrelated_meshes(vertices, searcher):
    K = len(vertices)
    A = random_features(K, 32, 30)
    R1 = Rotation.random(random_state=7).as_matrix()
    features = torch.stack([A, rotated_copy(vertices, A, R1, 0.4, 1), random_features(K, 32, 31)])
    result = merge_faithful(vertices, features, anchor=0, tau_merge=0.8, searcher=searcher)
    assert result.merged.tolist() == [True, True, False]
    assert result.feature_distances[1] < 0.8 < result.feature_distances[2] <= 2.0
    assert deg(result.R_anchor_from_i[1], R1) < 5.0
    np.testing.assert_allclose(result.R_anchor_from_i[0], np.eye(3))
    norms = torch.linalg.vector_norm(result.category_features, dim=-1)
    np.testing.assert_allclose(norms.numpy(), 1.0, atol=1e-5)
    # the merged mesh agrees with the anchor better than the anchor alone would with the noisy copy
    none = merge_faithful(vertices, features, anchor=0, tau_merge=0.0, searcher=searcher)
    assert none.merged.tolist() == [True, False, False]
    torch.testing.assert_close(none.category_features, A)
    mean = merge_faithful(vertices, features, anchor=0, combine="mean", searcher=searcher)
    assert mean.merged.tolist() == [True, True, False]


def test_compose_view_rotations_projects_consistently():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=3).as_matrix()                 # X_anchor = R·X_i
    P, t = pascal_pose_to_extrinsics(rng.uniform(0, 6, 5), rng.uniform(-0.5, 0.8, 5), rng.uniform(-0.3, 0.3, 5), 5.0)
    X_i = rng.uniform(-0.5, 0.5, (7, 3))
    uv_i, depth_i = project_points(X_i[None].repeat(5, 0), P, t, 300.0, np.array([64.0, 64.0]))
    P_anchor = compose_view_rotations(P, R)
    X_anchor = X_i @ R.T
    uv_a, depth_a = project_points(X_anchor[None].repeat(5, 0), P_anchor, t, 300.0, np.array([64.0, 64.0]))
    np.testing.assert_allclose(uv_a, uv_i, atol=1e-9)
    np.testing.assert_allclose(depth_a, depth_i, atol=1e-12)


def test_cycle_consistency_flags_an_inconsistent_triplet():
    Q = [np.eye(3)] + [Rotation.random(random_state=40 + i).as_matrix() for i in range(3)]   # X_anchor = Q_i X_i
    rel = np.stack([np.stack([Q[i].T @ Q[j] for j in range(4)]) for i in range(4)])        # rel[i,j] = R_i_from_j
    triplets, errors = relative_rotation_cycle_errors(rel)
    assert len(triplets) == 12 and np.degrees(errors).max() < 1e-6
    assert inconsistent_triplets(rel) == []
    bad = rel.copy()
    bad[1, 2] = flip_about_up(bad[1, 2])                          # a front/back error on the pair (1, 2)
    bad[2, 1] = bad[1, 2].T
    flagged = inconsistent_triplets(bad, tol_deg=30.0)
    assert flagged and all({1, 2} <= set(t) for t in flagged)
    assert (1, 2, 0) in flagged and (1, 2, 3) in flagged


# ---------------------------------------------------------------------------------------- near-symmetric decoy
def _decoy_meshes(vertices, Y=8, d=32, wf=0.8, noise=0.6, noise_anchor=0.3, seed=0):
    """Meshes of a front/back-symmetric feature field (symmetric under 180° about z) plus one distinguishing region
    at the front (−y), each with its own smooth instance perturbation, in random frames (mesh 0 = anchor)."""
    g = torch.Generator().manual_seed(seed)

    def rand_field(n, sig):
        c, W = unit(torch.randn(n, 3, generator=g)), torch.randn(n, d, generator=g)
        return lambda p: torch.exp(-((unit(p)[:, None] - c[None]) ** 2).sum(-1) / (2 * sig**2)) @ W

    h = rand_field(200, 0.15)
    flip = torch.tensor(rot_z(np.pi), dtype=torch.float32)

    def base(p):
        return h(p) + h(p @ flip.T)

    scale = base(vertices).norm(dim=-1).mean()
    front = torch.tensor([0.0, -1.0, 0.0])
    u = unit(torch.randn(d, generator=g)) * scale
    Qs = [np.eye(3)] + [Rotation.random(random_state=seed * 100 + 10 + i).as_matrix() for i in range(1, Y)]
    feats = []
    for i, Q in enumerate(Qs):
        p = vertices @ torch.tensor(Q.T, dtype=torch.float32)     # row n = Q·V_n, the anchor-frame point
        inst = rand_field(16, 0.5)
        amplitude = (noise_anchor if i == 0 else noise) * scale / inst(vertices).norm(dim=-1).mean()
        cap = torch.exp(-((unit(p) - front) ** 2).sum(-1) / (2 * 0.45**2))[:, None] * u
        feats.append(unit(base(p) + wf * cap + amplitude * inst(p)))
    return torch.stack(feats), Qs


def test_robust_merge_fixes_the_flips_of_the_faithful_merge(vertices):
    features, Qs = _decoy_meshes(vertices)
    searcher = AlignmentSearcher(vertices, n_coarse=2000, refine_samples=32)
    faithful = merge_faithful(vertices, features, searcher=searcher)
    robust = merge_meshes(vertices, features, strategy="robust", searcher=searcher)
    err_faithful = [deg(faithful.R_anchor_from_i[i], Qs[i]) for i in range(len(Qs))]
    err_robust = [deg(robust.R_anchor_from_i[i], Qs[i]) for i in range(len(Qs))]
    assert max(err_faithful) > 150.0                  # the paper's merge takes at least one front/back flip
    assert max(err_robust) < 6.0, err_robust          # the robust merge gets every mesh
    assert robust.strategy == "robust" and robust.merged.all()
    assert len(robust.hypothesis_won) == len(Qs) and robust.hypothesis_won[0] == "anchor"
    assert np.isnan(robust.cycle_consistency[0]) and np.isfinite(robust.cycle_consistency[1:]).all()
    assert robust.order[0] == 0 and sorted(robust.order) == list(range(len(Qs)))


def test_robust_merge_is_deterministic_and_gates(vertices):
    K = len(vertices)
    A = random_features(K, 32, 50)
    R1 = Rotation.random(random_state=51).as_matrix()
    features = torch.stack([A, rotated_copy(vertices, A, R1, 0.4, 2), random_features(K, 32, 52)])
    searcher = AlignmentSearcher(vertices, n_coarse=2000)
    a = merge_robust(vertices, features, searcher=searcher)
    b = merge_robust(vertices, features, searcher=searcher)
    np.testing.assert_array_equal(a.R_anchor_from_i, b.R_anchor_from_i)
    assert a.merged.tolist() == [True, True, False]
    assert deg(a.R_anchor_from_i[1], R1) < 5.0


def test_category_from_alignments_is_the_robust_merges_category(vertices):
    """Recomputed from the merge's own alignments, the category mesh is the one merge_robust grew; with one
    alignment turned by 180° about up it differs (the diagnostic that corrects flips relies on both)."""
    features, Qs = _decoy_meshes(vertices, Y=5)
    robust = merge_robust(vertices, features, searcher=AlignmentSearcher(vertices, n_coarse=2000,
                                                                          refine_samples=32))
    again = category_from_alignments(vertices, features, robust.R_anchor_from_i, robust.merged, robust.anchor)
    assert again.shape == robust.category_features.shape and again.dtype == torch.float32
    np.testing.assert_allclose(again.numpy(), robust.category_features.numpy(), atol=1e-5)
    turned = robust.R_anchor_from_i.copy()
    turned[2] = flip_about_up(turned[2])
    other = category_from_alignments(vertices, features, turned, robust.merged, robust.anchor)
    assert float((other - again).abs().max()) > 0.1
    left_out = robust.merged.copy()
    left_out[3] = False
    fewer = category_from_alignments(vertices, features, robust.R_anchor_from_i, left_out, robust.anchor)
    assert float((fewer - again).abs().max()) > 0.01
    with pytest.raises(ValueError, match="merged flags"):
        category_from_alignments(vertices, features, robust.R_anchor_from_i[:3], robust.merged, robust.anchor)


def test_merge_meshes_rejects_unknown_strategy(vertices):
    with pytest.raises(ValueError):
        merge_meshes(vertices, torch.zeros(2, len(vertices), 4), strategy="magic")
    with pytest.raises(ValueError):
        merge_faithful(vertices, torch.zeros(len(vertices), 4))


def test_joint_flip_labelling_exact_and_spectral_agree():
    rng = np.random.default_rng(0)
    n, dim = 12, 20
    c = rng.normal(size=dim)
    truth = (rng.random(n) < 0.4).astype(int)
    truth[0] = 0                                                    # node 0 = the anchor, fixed
    sig = np.where(truth[:, None] == 1, -1.0, 1.0) * (c + 0.3 * rng.normal(size=(n, dim)))
    states = np.stack([sig, -sig], 1)                               # state 1 = flipped signature
    P = np.einsum("iad,jbd->iajb", states, states)
    np.testing.assert_array_equal(solve_flip_labels(P), truth)
    np.testing.assert_array_equal(solve_flip_labels(P, max_exhaustive=0), truth)


def test_levelling_turns_the_instances_mean_up_onto_z_and_ignores_a_misaligned_one():
    """Instance frames are upright up to a calibration error each, and the anchor's tilts the category frame
    (X_anchor = T·X_true): the levelled frame's up is the merged instances' mean up, so the anchor's 12° falls to
    its share of the mean (1/6 here: the others' errors cancel in pairs); an instance 90° off is left out."""
    from meshpose.model.merge import levelling_rotation

    T = Rotation.from_euler("x", 12.0, degrees=True).as_matrix()       # the anchor's calibration error
    others = [(40.0, 6.0), (40.0, -6.0), (160.0, 4.0), (160.0, -4.0), (250.0, 0.0)]   # (azimuth, own error)
    R = [np.eye(3)] + [T @ rot_z(np.radians(a)) @ Rotation.from_euler("x", e, degrees=True).as_matrix().T
                       for a, e in others]
    misaligned = Rotation.from_euler("x", 90.0, degrees=True).as_matrix()
    R = np.stack(R + [misaligned])
    merged = np.ones(len(R), bool)
    L = levelling_rotation(R, merged)
    kept_ups = (L @ R)[:-1, :, 2]
    np.testing.assert_allclose(kept_ups.mean(0) / np.linalg.norm(kept_ups.mean(0)), [0, 0, 1], atol=1e-12)
    tilt_deg = lambda v: np.degrees(np.arccos(np.clip(v[2] / np.linalg.norm(v), -1, 1)))  # noqa: E731
    true_up = T @ np.array([0.0, 0.0, 1.0])
    assert tilt_deg(true_up) == pytest.approx(12.0)
    assert tilt_deg(L @ true_up) == pytest.approx(2.0, abs=0.3)
    np.testing.assert_allclose(L, levelling_rotation(R[:-1], merged[:-1]), atol=1e-12)   # the 90° one left out
    assert abs(Rotation.from_matrix(L).as_rotvec()[2]) < 1e-12        # a tilt about a horizontal axis
    upright = np.stack([rot_z(np.radians(a)) for a in (0, 70, 200)])
    np.testing.assert_allclose(levelling_rotation(upright, [True] * 3), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(levelling_rotation(R, [False] * len(R)), np.eye(3))

