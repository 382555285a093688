"""The synthetic world's "real" photographs: a renderer unlike the emulator's, so that test photos and generated
views differ the way photos and Zero-1-to-3's images do.

Each photo: Blinn-Phong shading (an ambient term, diffuse and a specular highlight, glass shinier than paint) under
one light of random direction (from the upper hemisphere of the object frame) and colour temperature; a soft
shadow cast on the ground plane under the object; a white (studio) or cluttered background — a photo-like scene
(sky and ground gradients, texture, blurred shapes) with other objects of the world standing behind; optional
occluders covering a drawn fraction of the object (NeMo's occlusion levels L1–L3: 20–40 %, 40–60 %, 60–80 % of the
object's pixels); then a slight lens blur, sensor noise (Gaussian read noise plus shot noise) and JPEG
compression at a random quality.

Sources (knob ranges are estimates unless said): NeMo's occluded PASCAL3D+ benchmark (the L1–L3 ranges); JPEG
qualities 70–95 and read noise of a few grey levels as in consumer photos; specular exponents of a few tens
(Blinn-Phong) for car paint and glass.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
import torch

from meshpose.geometry.pose import pascal_pose_to_extrinsics
from meshpose.render import face_normals, object_to_camera, rasterize
from meshpose.synth.scene import SceneCamera, clutter_background
from meshpose.synth.shapes import Shape

__all__ = ["OCCLUSION_LEVELS", "PhotoSettings", "render_photo", "scene_background", "add_occluders",
           "finish_photo"]

OCCLUSION_LEVELS = {0: None, 1: (0.2, 0.4), 2: (0.4, 0.6), 3: (0.6, 0.8)}  # NeMo's L0–L3, share of object pixels
GLASS_LUMA = 0.25  # faces darker than this are treated as glass or chrome (shinier)


@dataclass(frozen=True)
class PhotoSettings:
    """Knobs of the photo renderer (module docstring for their sources).

    ambient: (lo, hi) of the ambient term; light_elevation_deg: (lo, hi) of the light's elevation above the
    ground plane (its azimuth is uniform); light_temperature: maximal warm/cool tint of the light (0 = white);
    specular: (paint, glass) specular weights; shininess: (paint, glass) Blinn-Phong exponents; shadow: opacity
    of the ground shadow (0 = none); shadow_blur: its blur σ as a fraction of the image side; noise_sigma:
    (lo, hi) read noise in grey levels; jpeg_quality: (lo, hi); blur_sigma: (lo, hi) lens blur, pixels.
    """

    ambient: tuple[float, float] = (0.25, 0.45)
    light_elevation_deg: tuple[float, float] = (25.0, 75.0)
    light_temperature: float = 0.12
    specular: tuple[float, float] = (0.25, 0.6)
    shininess: tuple[float, float] = (24.0, 80.0)
    shadow: float = 0.45
    shadow_blur: float = 0.02
    noise_sigma: tuple[float, float] = (1.0, 4.0)
    jpeg_quality: tuple[int, int] = (70, 95)
    blur_sigma: tuple[float, float] = (0.2, 0.6)


def _light(rng: np.random.Generator, settings: PhotoSettings) -> tuple[np.ndarray, np.ndarray]:
    """(direction towards the light (3,) in the object frame, RGB colour (3,))."""
    az = rng.uniform(0, 2 * np.pi)
    el = np.radians(rng.uniform(*settings.light_elevation_deg))
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    warm = rng.uniform(-1, 1) * settings.light_temperature  # > 0 warm (tungsten), < 0 cool (overcast)
    colour = np.array([1.0 + warm, 1.0, 1.0 - warm])
    return direction, colour / colour.max()


def _shade(shape: Shape, R: np.ndarray, t: np.ndarray, camera: SceneCamera, principal, light_obj: np.ndarray,
           light_rgb: np.ndarray, ambient: float, settings: PhotoSettings):
    """Blinn-Phong render: (rgb (S, S, 3) float32 in [0, 1] on black, mask (S, S) bool)."""
    S = camera.image_size
    verts_cam = object_to_camera(shape.vertices, R[None], t[None])
    faces = torch.as_tensor(shape.faces, dtype=torch.int64)
    frags = rasterize(verts_cam, faces, (S, S), camera.focal_px, principal)
    mask = frags.mask[0].numpy()
    normals = face_normals(verts_cam, faces)[0].numpy().astype(np.float64)          # (F, 3) camera frame
    ids = frags.face_ids[0].numpy()
    albedo = np.asarray(shape.face_colors, np.float64)
    glass = albedo.max(1) < GLASS_LUMA
    ks = np.where(glass, settings.specular[1], settings.specular[0])
    shin = np.where(glass, settings.shininess[1], settings.shininess[0])
    light_cam = R @ light_obj
    # the view direction per pixel: from the surface point towards the camera centre (the origin)
    v, u = np.mgrid[0:S, 0:S] + 0.5
    rays = np.stack([(u - principal[0]) / camera.focal_px, -(v - principal[1]) / camera.focal_px,
                     -np.ones_like(u)], -1)
    view = -rays / np.linalg.norm(rays, axis=-1, keepdims=True)
    f = np.where(mask, ids, 0)
    n = normals[f]
    diffuse = np.clip(n @ light_cam, 0.0, None)
    half = light_cam[None, None] + view
    half /= np.linalg.norm(half, axis=-1, keepdims=True)
    specular = ks[f] * np.clip(np.sum(n * half, -1), 0.0, None) ** shin[f] * (diffuse > 0)
    rgb = albedo[f] * (ambient + (1 - ambient) * diffuse[..., None] * light_rgb) + specular[..., None] * light_rgb
    return np.where(mask[..., None], np.clip(rgb, 0.0, 1.0), 0.0).astype(np.float32), mask


def _shadow(shape: Shape, R, t, camera: SceneCamera, principal, light_obj: np.ndarray, blur: float) -> np.ndarray:
    """(S, S) float32 in [0, 1]: the object's shadow on the ground plane z = z_min, cast along the light and
    softened (a soft contact shadow straight under the object is added)."""
    S = camera.image_size
    v = np.asarray(shape.vertices, np.float64)
    ground = v[:, 2].min()
    out = np.zeros((S, S), np.float32)
    faces = torch.as_tensor(shape.faces, dtype=torch.int64)
    for direction, weight, sigma in ((light_obj, 1.0, blur), (np.array([0.0, 0.0, 1.0]), 0.6, 2 * blur)):
        flat = v - direction[None] * ((v[:, 2] - ground) / max(direction[2], 0.2))[:, None]
        frags = rasterize(object_to_camera(flat.astype(np.float32), R[None], t[None]), faces, (S, S),
                          camera.focal_px, principal)
        m = frags.mask[0].numpy().astype(np.float32)
        out = np.maximum(out, weight * cv2.GaussianBlur(m, (0, 0), max(0.5, sigma * S)))
    return out


def scene_background(size: int, rng: np.random.Generator) -> np.ndarray:
    """A photo-like background (S, S, 3) uint8: a sky gradient over a ground gradient at a random horizon,
    both textured, with blurred shapes (buildings, foliage) of :func:`meshpose.synth.scene.clutter_background`."""
    horizon = rng.uniform(0.25, 0.6) * size
    rows = np.arange(size, dtype=np.float32)[:, None, None]
    sky = np.asarray(rng.uniform([140, 160, 180], [210, 225, 245]), np.float32)
    ground = np.asarray(rng.uniform([60, 60, 55], [150, 140, 120]), np.float32)
    up = np.clip((horizon - rows) / max(horizon, 1), 0, 1)
    img = np.where(rows < horizon, sky * (0.85 + 0.15 * up), ground * (0.8 + 0.2 * (rows - horizon) / size))
    img = np.broadcast_to(img, (size, size, 3)).copy()
    clutter = clutter_background(size, rng, num_blobs=int(rng.integers(6, 18))).astype(np.float32)
    alpha = np.clip(rng.uniform(0.3, 0.7) * (rows / size + 0.3), 0, 1)
    img = (1 - alpha) * img + alpha * clutter
    return np.clip(img, 0, 255).astype(np.uint8)


def add_occluders(image: np.ndarray, mask: np.ndarray, fraction: tuple[float, float],
                  rng: np.random.Generator, tries: int = 40) -> tuple[np.ndarray, float]:
    """Paint textured occluders over ``image`` until they cover a share of the object ``mask`` inside
    ``fraction`` = (lo, hi). Returns (occluded image uint8, the share covered). The occluder is a textured
    rectangle or ellipse centred near the object, grown by bisection on its size."""
    S = image.shape[0]
    area = max(int(mask.sum()), 1)
    ys, xs = np.nonzero(mask)
    target = rng.uniform(*fraction)
    best = (image, 0.0)
    for _ in range(tries):
        cy, cx = (ys[int(rng.integers(len(ys)))], xs[int(rng.integers(len(xs)))]) if len(ys) else (S // 2, S // 2)
        angle, aspect, ellipse = rng.uniform(0, 180), rng.uniform(0.4, 1.0), rng.random() < 0.5
        lo, hi = 1.0, float(S)
        occ = None
        for _ in range(18):  # bisection on the occluder's half-size
            r = (lo + hi) / 2
            occ = np.zeros((S, S), np.uint8)
            axes = (int(r), max(1, int(r * aspect)))
            if ellipse:
                cv2.ellipse(occ, (int(cx), int(cy)), axes, angle, 0, 360, 1, -1)
            else:
                box = cv2.boxPoints(((float(cx), float(cy)), (2 * axes[0], 2 * axes[1]), angle)).astype(np.int32)
                cv2.fillPoly(occ, [box], 1)
            covered = float((occ.astype(bool) & mask).sum()) / area
            if covered < target:
                lo = r
            else:
                hi = r
        covered = float((occ.astype(bool) & mask).sum()) / area
        if fraction[0] <= covered <= fraction[1]:
            texture = clutter_background(S, rng, num_blobs=8)
            out = np.where(occ.astype(bool)[..., None], texture, image)
            return out.astype(np.uint8), covered
        if abs(covered - target) < abs(best[1] - target):
            best = (image, covered)
    return best


def finish_photo(image: np.ndarray, rng: np.random.Generator, settings: PhotoSettings) -> np.ndarray:
    """Lens blur, sensor noise (read noise + shot noise) and JPEG compression of a (S, S, 3) uint8 photo."""
    img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), rng.uniform(*settings.blur_sigma))
    sigma = rng.uniform(*settings.noise_sigma)
    img = img + rng.normal(0.0, 1.0, img.shape).astype(np.float32) * np.sqrt(sigma ** 2 + 0.02 * img)
    img = np.clip(np.round(img), 0, 255).astype(np.uint8)
    quality = int(rng.integers(settings.jpeg_quality[0], settings.jpeg_quality[1] + 1))
    ok, data = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.cvtColor(cv2.imdecode(data, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) if ok else img


def render_photo(shape: Shape, azimuth: float, elevation: float, theta: float, camera: SceneCamera,
                 background: Literal["white", "clutter"], rng: np.random.Generator, principal,
                 settings: PhotoSettings = PhotoSettings(), occlusion: tuple[float, float] | None = None,
                 others: list[Shape] | None = None) -> tuple[np.ndarray, np.ndarray, dict]:
    """A "real" photo of ``shape`` at the PASCAL3D+ pose (radians, object frame) seen by ``camera``.

    Args:
        principal: (u, v) pixels where the object's origin projects. background: 'white' (a studio shot with a
            ground shadow) or 'clutter' (:func:`scene_background` with ``others`` standing behind).
        occlusion: (lo, hi) share of the object's pixels to cover (:data:`OCCLUSION_LEVELS`), or None.
        others: shapes of the world to place behind the object on clutter backgrounds (e.g. other instances).
    Returns:
        (image (S, S, 3) uint8 RGB, mask (S, S) bool of the object's pixels before occlusion, info dict with
        the light, the occluded share and the JPEG-free settings drawn).
    """
    S = camera.image_size
    principal = np.asarray(principal, np.float64)
    R, t = pascal_pose_to_extrinsics(azimuth, elevation, theta, camera.distance)
    light, light_rgb = _light(rng, settings)
    ambient = rng.uniform(*settings.ambient)
    rgb, mask = _shade(shape, R, t, camera, principal, light, light_rgb, ambient, settings)
    if background == "white":
        backdrop = np.full((S, S, 3), 250.0, np.float32) + rng.uniform(-4, 4)
    else:
        backdrop = scene_background(S, rng).astype(np.float32)
        for other in (others or [])[:int(rng.integers(0, 3))]:
            oa, oe = rng.uniform(0, 2 * np.pi), np.radians(rng.uniform(0, 30))
            od = camera.distance * rng.uniform(1.6, 3.0)
            Ro, to = pascal_pose_to_extrinsics(oa, oe, 0.0, od)
            shift = rng.uniform(-0.35, 0.35, 2) * S
            o_rgb, o_mask = _shade(other, Ro, to, camera, principal + shift, light, light_rgb, ambient, settings)
            backdrop = np.where(o_mask[..., None], o_rgb * 255.0, backdrop)
    shade = _shadow(shape, R, t, camera, principal, light, settings.shadow_blur)
    backdrop = backdrop * (1.0 - settings.shadow * shade[..., None])
    image = np.where(mask[..., None], rgb * 255.0, backdrop)
    image = np.clip(np.round(image), 0, 255).astype(np.uint8)
    covered = 0.0
    if occlusion is not None:
        image, covered = add_occluders(image, mask, occlusion, rng)
    image = finish_photo(image, rng, settings)
    return image, mask, {"light": light.tolist(), "ambient": float(ambient), "occluded": float(covered)}
