import numpy as np
import pytest
import torch
import trimesh
from rotation_helpers import deg, rot

from benchmarks.synthetic_maps import synthetic_feature_map
from meshpose.geometry.pose import rotmat_to_pascal_pose
from meshpose.geometry.torch_pose import pascal_pose_to_rotmat_t
from meshpose.inference.reference import (
    _image_side_loss,
    _surface_samples,
    estimate_pose_reference,
    nemo_initial_poses,
    reconstruction_loss,
    render_feature_maps,
)
from meshpose.model.camera import VirtualCamera


@pytest.fixture(scope="module")
def mesh():
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.55)
    V = torch.tensor(sphere.vertices, dtype=torch.float32)
    faces = torch.tensor(sphere.faces, dtype=torch.int64)
    gen = torch.Generator().manual_seed(0)
    features = torch.nn.functional.normalize(torch.randn(len(V), 32, generator=gen), dim=-1)
    return V, faces, features


@pytest.fixture(scope="module")
def camera():
    return VirtualCamera(image_size=128)


def test_nemo_initial_poses():
    init = nemo_initial_poses()
    assert init.shape == (144, 3)
    assert len(np.unique(init[:, 0])) == 12 and len(np.unique(init[:, 1])) == 4 and len(np.unique(init[:, 2])) == 3
    np.testing.assert_allclose(np.degrees(np.unique(init[:, 1])), [-30, 0, 30, 60], atol=1e-9)


def test_rendered_features_and_loss(mesh, camera):
    V, faces, features = mesh
    R_true = rot(70, 10, 5)
    fm = synthetic_feature_map(V, features, camera, R_true)
    R = torch.tensor(np.stack([R_true, rot(100, 10, 5)]), dtype=torch.float32)
    F_syn, fragments = render_feature_maps(V, faces, features, R, camera, (32, 32))
    assert F_syn.shape == (2, 32, 32, 32)
    norms = torch.linalg.vector_norm(F_syn, dim=-1)
    np.testing.assert_allclose(norms[fragments.mask].numpy(), 1.0, atol=1e-4)
    assert float(norms[~fragments.mask].abs().max()) == 0.0
    loss = reconstruction_loss(F_syn, fragments.mask, fm)
    assert float(loss[0]) < float(loss[1]) - 0.2
    clutter = reconstruction_loss(F_syn, fragments.mask, fm, torch.zeros(32, 32))
    assert float(clutter[0]) < float(clutter[1])


def test_image_side_loss_equals_the_rasterised_loss(mesh, camera):
    V, faces, features = mesh
    fm = synthetic_feature_map(V, features, camera, rot(70, 10, 5))
    a0 = np.array(rotmat_to_pascal_pose(rot(75, 12, 3)))
    angles = torch.tensor(a0, dtype=torch.float32, requires_grad=True)
    R = pascal_pose_to_rotmat_t(angles[0], angles[1], angles[2]).detach()
    points, theta_q, mask = _surface_samples(V, faces, features, R, camera, (32, 32))
    loss = _image_side_loss(angles, points, theta_q, mask, fm, None, camera, (32, 32))
    F_syn, fragments = render_feature_maps(V, faces, features, R[None], camera, (32, 32))
    assert float(loss.detach()) == pytest.approx(float(reconstruction_loss(F_syn, fragments.mask, fm)[0]), abs=1e-4)
    loss.backward()
    assert torch.isfinite(angles.grad).all() and float(angles.grad.abs().sum()) > 0


@pytest.mark.parametrize("pose", [(37.3, 12.7, 3.1), (201.4, -7.2, -12.5)])
def test_reference_recovers_an_off_grid_pose(mesh, camera, pose):
    V, faces, features = mesh
    R_true = rot(*pose)
    fm = synthetic_feature_map(V, features, camera, R_true)
    hyps = estimate_pose_reference(fm, V, faces, features, camera)
    assert len(hyps) == 1 and deg(hyps[0].rotation, R_true) < 5.0


def test_reference_with_clutter_features(mesh, camera):
    V, faces, features = mesh
    R_true = rot(300.0, 25.0, -6.0)
    clutter = torch.nn.functional.normalize(torch.randn(4, 32, generator=torch.Generator().manual_seed(1)), dim=-1)
    fm = synthetic_feature_map(V, features, camera, R_true, background_features=clutter)
    hyps = estimate_pose_reference(fm, V, faces, features, camera, steps=150, clutter_features=clutter)
    assert deg(hyps[0].rotation, R_true) < 5.0
