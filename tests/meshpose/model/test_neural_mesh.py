"""Neural meshes: icosphere, visibility (depth test vs front-facing), momentum update, vertex sampling."""

import math

import numpy as np
import pytest
import torch
import trimesh

from meshpose.geometry.pose import pascal_pose_to_rotmat
from meshpose.geometry.proxy import proxy_normals
from meshpose.model.camera import VirtualCamera
from meshpose.model.neural_mesh import (
    NeuralMeshBank,
    compute_visibility,
    front_facing_visibility,
    make_icosphere,
    momentum_update,
    sample_vertex_features,
    sphere_background_cells,
    twin_vertices,
    vertex_neighbours,
    vertex_visibility,
)
from meshpose.render import Fragments


def random_rotations(n, seed=0):
    rng = np.random.default_rng(seed)
    R = pascal_pose_to_rotmat(rng.uniform(0, 2 * np.pi, n), rng.uniform(-1.2, 1.2, n), rng.uniform(-1, 1, n))
    return torch.tensor(R, dtype=torch.float32)


def test_icosphere_counts_and_radius():
    vertices, faces = make_icosphere(3, 0.55)
    assert vertices.shape == (642, 3) and vertices.dtype == np.float32
    assert faces.shape == (1280, 3) and faces.dtype == np.int64
    np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 0.55, rtol=1e-6)
    assert make_icosphere(2)[0].shape == (162, 3)


def test_bank_init_is_seeded_unit_and_shaped():
    v, f = make_icosphere(1)
    a, b = NeuralMeshBank(3, v, f, d=16, seed=1), NeuralMeshBank(3, v, f, d=16, seed=1)
    c = NeuralMeshBank(3, v, f, d=16, seed=2)
    assert a.features.shape == (3, 42, 16) and a.num_meshes == 3 and a.dim == 16
    torch.testing.assert_close(a.features.norm(dim=-1), torch.ones(3, 42))
    assert torch.equal(a.features, b.features) and not torch.equal(a.features, c.features)
    assert {"vertices", "faces", "features"} <= set(a.state_dict())


def test_facing_vertices_visible_back_ones_not():
    cam = VirtualCamera(64)
    vertices, faces = (torch.tensor(x) for x in make_icosphere(3, 0.55))
    # Pose (a, e, θ) = (0, 0, 0): the camera sits at −y (C = (0, −5, 0)), looking at the object's front.
    R = torch.tensor(pascal_pose_to_rotmat(0.0, 0.0, 0.0), dtype=torch.float32)[None]
    vis = vertex_visibility(vertices, faces, R, cam)[0]
    y = vertices[:, 1] / 0.55
    assert vis[y < -0.3].all() and not vis[y > 0.1].any()


def test_depth_test_equals_front_facing_on_the_sphere():
    cam = VirtualCamera(128)
    vertices, faces = (torch.tensor(x) for x in make_icosphere(3, 0.55))
    R = random_rotations(12)
    depth_vis = vertex_visibility(vertices, faces, R, cam, tau=0.05)
    front = front_facing_visibility(vertices, R, cam)
    centre = cam.camera_center(R)
    to_cam = centre[:, None] - vertices[None]
    cos = (vertices[None] / 0.55 * to_cam).sum(-1) / to_cam.norm(dim=-1)
    away_from_limb = cos.abs() > 0.15
    assert torch.equal(depth_vis[away_from_limb], front[away_from_limb])
    assert (depth_vis == front).float().mean() > 0.97
    # The visible set is about the front-facing part of the sphere (a bit under half for a camera at 5 r/0.55).
    assert 0.4 < front.float().mean() < 0.5


def test_spheroid_proxy_is_flattened_along_up_and_its_normals_are_the_surface_normals():
    vertices, faces = make_icosphere(3, 0.55, height=0.5)
    assert np.abs(vertices[:, 2]).max() == pytest.approx(0.275, rel=1e-3)
    assert np.abs(vertices[:, :2]).max() == pytest.approx(0.55, rel=1e-3)
    mesh = trimesh.Trimesh(vertices, faces, process=False)  # area-weighted vertex normals of the mesh itself
    normals = proxy_normals(vertices)
    assert (normals * mesh.vertex_normals).sum(1).min() > 0.999
    # the radial direction is not the normal of a spheroid: it is off by up to about 20 degrees here
    radial = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    assert (radial * mesh.vertex_normals).sum(1).min() < 0.95


def test_depth_test_equals_front_facing_on_the_spheroid():
    cam = VirtualCamera(128)
    vertices, faces = (torch.tensor(x) for x in make_icosphere(3, 0.55, height=0.5))
    R = random_rotations(12)
    depth_vis = vertex_visibility(vertices, faces, R, cam, tau=0.05)
    front = front_facing_visibility(vertices, R, cam)
    normals = torch.as_tensor(proxy_normals(vertices.numpy()), dtype=torch.float32)
    to_cam = cam.camera_center(R)[:, None] - vertices[None]
    cos = (normals[None] * to_cam).sum(-1) / to_cam.norm(dim=-1)
    away_from_limb = cos.abs() > 0.15
    # every vertex facing the camera passes the depth test; near the thin rim the depth test (τ = 0.05) also
    # passes some just past it, whose front surface lies within τ in front of them
    assert depth_vis[front & away_from_limb].all()
    assert torch.equal(depth_vis[cos > 0.35], front[cos > 0.35]) and not depth_vis[cos < -0.35].any()
    assert (depth_vis == front).float().mean() > 0.96


def test_twin_vertices_is_the_half_turn_about_up():
    for height in (1.0, 0.5):
        vertices = torch.tensor(make_icosphere(3, 0.55, height=height)[0])
        twins = twin_vertices(vertices)
        assert sorted(twins.tolist()) == list(range(len(vertices)))  # a permutation
        torch.testing.assert_close(vertices[twins], vertices * torch.tensor([-1.0, -1.0, 1.0]))
        assert torch.equal(twins[twins], torch.arange(len(vertices)))


def test_tau_is_honoured_with_a_known_depth_map():
    cam = VirtualCamera(32)
    vertices, faces = (torch.tensor(x) for x in make_icosphere(2, 0.55))
    R = random_rotations(3)
    plane = 5.0  # a fake renderer: the depth map is the plane −z = 5 everywhere

    def fake_rasterize(verts_cam, faces, image_size, focal, principal):
        b, (h, w) = verts_cam.shape[0], image_size
        depth = torch.full((b, h, w), plane)
        return Fragments(face_ids=torch.zeros(b, h, w, dtype=torch.long), bary=torch.zeros(b, h, w, 3),
                         depth=depth, mask=torch.ones(b, h, w, dtype=torch.bool))

    _, depth = cam.project(vertices, R)
    for tau in (0.05, 0.2, 0.4):
        vis = compute_visibility(vertices, faces, R, cam, tau=tau, rasterize_fn=fake_rasterize).visible
        assert torch.equal(vis, (depth - plane).abs() <= tau)
    # With the real renderer a larger τ can only add vertices.
    small = vertex_visibility(vertices, faces, R, cam, tau=0.01)
    large = vertex_visibility(vertices, faces, R, cam, tau=0.3)
    assert (small <= large).all() and large.sum() > small.sum()


def test_vertices_outside_the_image_are_not_visible():
    cam = VirtualCamera(64, focal_px=900.0)  # sphere disk radius ≈ 100 px on a 64 px image
    vertices, faces = (torch.tensor(x) for x in make_icosphere(3, 0.55))
    R = random_rotations(2)
    uv, _ = cam.project(vertices, R)
    inside = cam.inside_image(uv)
    vis = vertex_visibility(vertices, faces, R, cam, tau=10.0)  # τ so large that only the image bounds matter
    assert torch.equal(vis, inside) and (~inside).any()
    assert not (front_facing_visibility(vertices, R, cam) & ~inside).any()


def test_sphere_background_cells_lie_outside_the_rendered_silhouette():
    cam = VirtualCamera(64)
    vertices, faces = (torch.tensor(x) for x in make_icosphere(3, 0.55))
    vis = compute_visibility(vertices, faces, random_rotations(4), cam)
    covered = torch.nn.functional.max_pool2d(vis.silhouette[:, None].float(), cam.feature_stride)[:, 0] > 0
    bg = sphere_background_cells(cam, 0.55)
    assert not (covered & bg).any()
    assert 0.25 < bg.float().mean() < 0.55  # the corners and rim outside the 80 % disk


def test_momentum_update_hand_computed():
    theta = torch.tensor([[[1.0, 0.0], [0.0, 1.0], [0.6, 0.8]],
                          [[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]])
    before = theta.clone()
    f = torch.tensor([[[0.0, 1.0], [1.0, 0.0], [0.8, -0.6]]])
    visible = torch.tensor([[True, False, True]])
    momentum_update(theta, torch.tensor([0]), f, visible, beta=0.9)
    # k=0: 0.1·(0, 1) + 0.9·(1, 0) = (0.9, 0.1) / √0.82
    expected0 = [0.9 / math.sqrt(0.82), 0.1 / math.sqrt(0.82)]
    # k=2: 0.1·(0.8, −0.6) + 0.9·(0.6, 0.8) = (0.62, 0.66) / √(0.62² + 0.66²)
    n2 = math.hypot(0.62, 0.66)
    torch.testing.assert_close(theta[0, 0], torch.tensor(expected0))
    torch.testing.assert_close(theta[0, 2], torch.tensor([0.62 / n2, 0.66 / n2]))
    assert torch.equal(theta[0, 1], before[0, 1])  # invisible: unchanged
    assert torch.equal(theta[1], before[1])  # other mesh: unchanged
    torch.testing.assert_close(theta.norm(dim=-1), torch.ones(2, 3))


def test_momentum_update_averages_views_of_one_mesh_and_accepts_a_bank():
    v, faces = make_icosphere(0)
    bank = NeuralMeshBank(2, v, faces, d=2, features=torch.tensor([[1.0, 0.0]]).expand(2, 12, 2).clone())
    f = torch.zeros(3, 12, 2)
    f[0, :, :] = torch.tensor([0.0, 1.0])
    f[1, :, :] = torch.tensor([0.0, -1.0])
    f[2, :, :] = torch.tensor([0.0, 1.0])
    visible = torch.zeros(3, 12, dtype=torch.bool)
    visible[0, 0] = visible[1, 0] = True  # vertex 0 of mesh 1 seen twice with opposite features → mean 0
    visible[0, 1] = True  # vertex 1 seen once
    visible[2, 0] = True  # mesh 0, vertex 0
    momentum_update(bank, torch.tensor([1, 1, 0]), f, visible, beta=0.5)
    torch.testing.assert_close(bank.features[1, 0], torch.tensor([1.0, 0.0]))
    torch.testing.assert_close(bank.features[1, 1], torch.tensor([1.0, 1.0]) / math.sqrt(2))
    torch.testing.assert_close(bank.features[0, 0], torch.tensor([1.0, 1.0]) / math.sqrt(2))
    assert torch.equal(bank.features[0, 1:], torch.tensor([1.0, 0.0]).expand(11, 2))


def test_momentum_update_with_weighted_views():
    theta = torch.tensor([[[1.0, 0.0], [1.0, 0.0]]])
    f = torch.tensor([[[0.0, 1.0], [0.0, 1.0]], [[0.0, -1.0], [0.0, 1.0]]])
    # vertex 0: one view of weight 0.5 (w (1 − β) f + β θ); vertex 1: two views of weights 3 and 1, averaged by them
    weights = torch.tensor([[0.5, 3.0], [0.0, 1.0]])
    momentum_update(theta, torch.tensor([0, 0]), f, weights, beta=0.9)
    v0 = torch.tensor([0.9, 0.5 * 0.1])
    torch.testing.assert_close(theta[0, 0], v0 / v0.norm())
    v1 = torch.tensor([0.9, 0.1])  # the weighted mean of (0, 1) and (0, 1) is (0, 1), weight sum 4 ≥ 1
    torch.testing.assert_close(theta[0, 1], v1 / v1.norm())
    zero = torch.tensor([[[1.0, 0.0]]])
    momentum_update(zero, torch.tensor([0]), f[:1, :1], torch.zeros(1, 1), beta=0.9)
    assert torch.equal(zero, torch.tensor([[[1.0, 0.0]]]))  # weight 0: unchanged


def test_sample_vertex_features_bilinear():
    cam = VirtualCamera(16, feature_stride=4)
    fmap = torch.zeros(1, 2, 4, 4)
    fmap[0, 0] = torch.arange(4.0)[None, :]  # channel 0 = column index
    fmap[0, 1] = torch.arange(4.0)[:, None]  # channel 1 = row index
    uv = torch.tensor([[[6.0, 10.0], [8.0, 10.0], [2.0, 2.0]]])  # cell centres at 2 + 4j
    out = sample_vertex_features(fmap, uv, cam, normalize=False)
    torch.testing.assert_close(out[0], torch.tensor([[1.0, 2.0], [1.5, 2.0], [0.0, 0.0]]))
    unit = sample_vertex_features(fmap, uv, cam)
    torch.testing.assert_close(unit[0, 0], torch.tensor([1.0, 2.0]) / math.sqrt(5))


def test_vertex_neighbours_radius():
    vertices = torch.tensor(make_icosphere(3, 1.0)[0])
    assert not vertex_neighbours(vertices, 0.1).any()  # shortest icosphere edge ≈ 0.138 on the unit sphere
    nb = vertex_neighbours(vertices, 0.2)
    assert not nb.diagonal().any() and torch.equal(nb, nb.T)
    assert 5 <= int(nb.sum(1).min()) and int(nb.sum(1).max()) <= 6  # the first ring
