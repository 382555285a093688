"""Zero-1-to-3 novel-view generation on an ONNX model folder (generate backend ``zero123_onnx``).

Folder contract (float32 unless said), validated at construction:

- ``image_encoder/model.onnx``: ``pixel_values`` [B,3,224,224] CLIP-normalised → ``image_embeds`` [B,768];
- ``cc_projection/model.onnx``: ``embeds_and_pose`` [B,1,772] → ``encoder_hidden_states`` [B,1,768];
- ``vae_encoder/model.onnx``: ``sample`` [B,3,256,256] in [−1,1] → ``latent_parameters`` [B,8,32,32]
  (mean = first 4 channels) or ``latent_sample`` [B,4,32,32]; the image latent is the mean, *not* scaled;
- ``unet/model.onnx``: ``sample`` [B,8,32,32] (noisy latent ++ image latent), ``timestep`` (float scalar / [1]
  or int64 [B], read from the session), ``encoder_hidden_states`` [B,1,768] → ``out_sample`` [B,4,32,32] (ε);
- ``vae_decoder/model.onnx``: ``latent_sample`` [B,4,32,32] (latents / 0.18215) → ``sample`` [B,3,256,256];
- ``scheduler/scheduler_config.json``: diffusers DDIMScheduler config.

The flow follows diffusers' community ``pipeline_zero1to3.py``: CLIP embedding of the input, per view
``cc_projection(concat(embeds, [Δpolar rad, sin Δaz, cos Δaz, Δr]))`` with Δpolar = −Δel, VAE-encoder mean as
the image latent, classifier-free guidance with the batch [uncond (zeros for the projected embedding and the
image latent), cond], DDIM η = 0, VAE decode. All M views and both guidance halves go through one UNet call per
step (batch 2M).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .ddim import DDIMScheduler
from .onnx_session import ModelSignatureError, open_onnx_session

__all__ = [
    "Zero123OnnxGenerator",
    "ZERO123_FILES",
    "SCHEDULER_CONFIG",
    "VAE_SCALING_FACTOR",
    "CLIP_MEAN",
    "CLIP_STD",
    "clip_preprocess",
    "bicubic_matrix",
    "pose_vectors",
    "SamplerTiming",
]

VAE_SCALING_FACTOR = 0.18215
CLIP_MEAN = np.array([0.48145466, 0.4578275, 0.40821073], dtype=np.float32)
CLIP_STD = np.array([0.26862954, 0.26130258, 0.27577711], dtype=np.float32)
SCHEDULER_CONFIG = "scheduler/scheduler_config.json"
# file → (required inputs {name: rank | None}, required outputs {name: rank | None})
ZERO123_FILES: dict[str, tuple[dict[str, int | None], dict[str, int | None]]] = {
    "image_encoder/model.onnx": ({"pixel_values": 4}, {"image_embeds": 2}),
    "cc_projection/model.onnx": ({"embeds_and_pose": 3}, {"encoder_hidden_states": 3}),
    "vae_encoder/model.onnx": ({"sample": 4}, {}),  # + latent_parameters or latent_sample (checked below)
    "unet/model.onnx": ({"sample": 4, "timestep": None, "encoder_hidden_states": 3}, {"out_sample": 4}),
    "vae_decoder/model.onnx": ({"latent_sample": 4}, {"sample": 4}),
}
_ONNX_DTYPES = {"tensor(float)": np.float32, "tensor(float16)": np.float16, "tensor(double)": np.float64,
                "tensor(int64)": np.int64, "tensor(int32)": np.int32}


def bicubic_matrix(n_in: int, n_out: int, a: float = -0.75) -> np.ndarray:
    """(n_out, n_in) float64 matrix of 1-D bicubic resampling with ``align_corners=True`` (torch/kornia).

    Matches ``torch.nn.functional.interpolate(mode="bicubic", align_corners=True)``: source position
    ``x = i·(n_in − 1)/(n_out − 1)``, Keys kernel with a = −0.75, indices clamped at the borders.
    """
    def w(d):
        d = np.abs(d)
        return np.where(d <= 1, ((a + 2) * d - (a + 3)) * d * d + 1,
                        np.where(d < 2, ((a * d - 5 * a) * d + 8 * a) * d - 4 * a, 0.0))

    scale = (n_in - 1) / (n_out - 1) if n_out > 1 else 0.0
    x = np.arange(n_out) * scale
    x0 = np.floor(x).astype(np.int64)
    t = x - x0
    m = np.zeros((n_out, n_in))
    for k in (-1, 0, 1, 2):
        idx = np.clip(x0 + k, 0, n_in - 1)
        np.add.at(m, (np.arange(n_out), idx), w(t - k))
    return m


def clip_preprocess(image_m11: np.ndarray, size: int = 224) -> np.ndarray:
    """(H, W, 3) float32 RGB in [−1, 1] → (1, 3, size, size) float32 CLIP input, as the reference pipeline:
    bicubic resize (align_corners=True, no antialias — kornia in ``pipeline_zero1to3.py``), (x + 1)/2,
    then (x − CLIP mean)/CLIP std.
    """
    h, w = image_m11.shape[:2]
    rows, cols = bicubic_matrix(h, size).astype(np.float32), bicubic_matrix(w, size).astype(np.float32)
    x = np.einsum("ih,hwc,jw->cij", rows, image_m11.astype(np.float32), cols, optimize=True)
    x = (x + 1.0) / 2.0
    x = (x - CLIP_MEAN[:, None, None]) / CLIP_STD[:, None, None]
    return x[None].astype(np.float32)


def pose_vectors(deltas_deg: np.ndarray, delta_radius: float = 0.0) -> np.ndarray:
    """(M, 2) [Δaz, Δel] degrees → (M, 4) float32 Zero-1-to-3 pose [Δpolar rad, sin Δaz, cos Δaz, Δr].

    Δpolar = −Δel (docs/CONTRACTS.md): a camera moving up (Δel > 0) lowers the polar angle from the +z axis.
    """
    d = np.asarray(deltas_deg, dtype=np.float64).reshape(-1, 2)
    az, el = np.deg2rad(d[:, 0]), np.deg2rad(d[:, 1])
    return np.stack([-el, np.sin(az), np.cos(az), np.full_like(az, float(delta_radius))], axis=1).astype(np.float32)


def _dtype_of(arg) -> type:
    try:
        return _ONNX_DTYPES[arg.type]
    except KeyError:
        raise ModelSignatureError(f"input '{arg.name}' has unsupported type {arg.type}") from None


def _fixed_batch(arg) -> int | None:
    d = arg.shape[0] if arg.shape else None
    return d if isinstance(d, int) and d > 0 else None


@dataclass
class SamplerTiming:
    """Wall-clock split of the last ``denoise`` call (seconds)."""

    steps: int = 0
    loop_s: float = 0.0
    unet_s: float = 0.0
    per_step_overhead_s: list[float] = field(default_factory=list)

    @property
    def overhead_ms_per_step(self) -> float:
        """Median per-step time outside the UNet session call, in ms."""
        return 1e3 * float(np.median(self.per_step_overhead_s)) if self.per_step_overhead_s else 0.0


class Zero123OnnxGenerator:
    """Zero-1-to-3 on the ONNX folder ``model_dir`` (see the module doc for the contract).

    ``sessions``: optional {file: session-like object with ``run``/``get_inputs``/``get_outputs``} overriding
    the files (tests and benchmarks use stubs). ``decode_batch``: views per VAE-decoder call.
    """

    def __init__(
        self,
        model_dir: str | Path,
        steps: int = 50,
        guidance_scale: float = 3.0,
        providers=None,
        decode_batch: int = 16,
        scaling_factor: float = VAE_SCALING_FACTOR,
        sessions: dict | None = None,
    ):
        self.model_dir = Path(model_dir)
        self.steps, self.guidance_scale = int(steps), float(guidance_scale)
        self.decode_batch, self.scaling_factor = max(1, int(decode_batch)), float(scaling_factor)
        sched_path = self.model_dir / SCHEDULER_CONFIG
        if not sched_path.is_file():
            raise FileNotFoundError(f"Zero-1-to-3 folder {self.model_dir}: missing {SCHEDULER_CONFIG}")
        self.scheduler = DDIMScheduler.from_config_file(sched_path)
        self.sessions = {}
        for rel, (ins, outs) in ZERO123_FILES.items():
            if sessions and rel in sessions:
                self.sessions[rel] = sessions[rel]
                continue
            path = self.model_dir / rel
            if not path.is_file():
                raise FileNotFoundError(f"Zero-1-to-3 folder {self.model_dir}: missing {rel}")
            self.sessions[rel] = open_onnx_session(path, ins, outs, providers)
        self._inspect()
        self.last_timing = SamplerTiming()

    # ------------------------------------------------------------------ signature details read from sessions
    def _inspect(self) -> None:
        vae_enc = self.sessions["vae_encoder/model.onnx"]
        outs = {o.name for o in vae_enc.get_outputs()}
        if "latent_parameters" in outs:
            self.vae_output = "latent_parameters"
        elif "latent_sample" in outs:
            self.vae_output = "latent_sample"
        else:
            raise ModelSignatureError(
                f"{self.model_dir / 'vae_encoder/model.onnx'}: missing output 'latent_parameters' or "
                f"'latent_sample'; the model has outputs {sorted(outs)}"
            )
        unet = self.sessions["unet/model.onnx"]
        args = {a.name: a for a in unet.get_inputs()}
        ts = args["timestep"]
        self.timestep_dtype = _dtype_of(ts)
        self.timestep_shape = list(ts.shape) if ts.shape is not None else []
        if len(self.timestep_shape) > 1:
            raise ModelSignatureError(
                f"{self.model_dir / 'unet/model.onnx'}: input 'timestep' must be a scalar or rank 1, "
                f"has shape {self.timestep_shape}"
            )
        self.unet_dtype = _dtype_of(args["sample"])
        self.unet_hidden_dtype = _dtype_of(args["encoder_hidden_states"])
        self.unet_batch = _fixed_batch(args["sample"])

    def _timestep_array(self, t: int, batch: int) -> np.ndarray:
        """The UNet's ``timestep`` feed in the rank/dtype its session declares."""
        if len(self.timestep_shape) == 0:
            return np.array(t, dtype=self.timestep_dtype)
        dim = self.timestep_shape[0]
        if dim == 1:
            return np.array([t], dtype=self.timestep_dtype)
        return np.full((batch,), t, dtype=self.timestep_dtype)

    # ------------------------------------------------------------------ pieces of the flow
    def encode_image(self, crop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(256, 256, 3) uint8 RGB crop → (image_embeds (1, 768), image_latent (1, 4, h, w)) float32."""
        crop = np.asarray(crop)
        if crop.ndim != 3 or crop.shape[2] != 3 or crop.dtype != np.uint8:
            raise ValueError(f"zero123: crop must be (H,W,3) uint8 RGB, got {crop.shape} {crop.dtype}")
        x = crop.astype(np.float32) / 127.5 - 1.0
        enc = self.sessions["image_encoder/model.onnx"]
        embeds = enc.run(["image_embeds"], {"pixel_values": clip_preprocess(x)})[0].astype(np.float32)
        vae = self.sessions["vae_encoder/model.onnx"]
        lat = vae.run([self.vae_output], {"sample": x.transpose(2, 0, 1)[None].copy()})[0].astype(np.float32)
        return embeds, np.ascontiguousarray(lat[:, :4])

    def project(self, image_embeds: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """(1, 768) embeds, (M, 4) pose vectors → cond embeddings (M, 1, 768) float32."""
        m = poses.shape[0]
        feats = np.concatenate([np.repeat(image_embeds[:, None, :], m, axis=0), poses[:, None, :]], axis=-1)
        sess = self.sessions["cc_projection/model.onnx"]
        fixed = _fixed_batch(sess.get_inputs()[0]) if sess.get_inputs() else None
        chunk = fixed or m
        outs = []
        for i in range(0, m, chunk):
            part = feats[i : i + chunk].astype(np.float32)
            n = part.shape[0]
            if n < chunk:
                part = np.concatenate([part, np.repeat(part[-1:], chunk - n, axis=0)])
            outs.append(sess.run(["encoder_hidden_states"], {"embeds_and_pose": part})[0][:n])
        return np.concatenate(outs).astype(np.float32)

    def _unet(self, sample: np.ndarray, t: int, hidden: np.ndarray) -> np.ndarray:
        sess = self.sessions["unet/model.onnx"]
        b = sample.shape[0]
        if self.unet_batch is None or self.unet_batch == b:
            return sess.run(["out_sample"], {"sample": sample, "timestep": self._timestep_array(t, b),
                                             "encoder_hidden_states": hidden})[0]
        k = self.unet_batch  # a fixed-batch export: split (more calls per step, same maths)
        outs = []
        for i in range(0, b, k):
            s, h = sample[i : i + k], hidden[i : i + k]
            n = s.shape[0]
            if n < k:
                s = np.concatenate([s, np.repeat(s[-1:], k - n, axis=0)])
                h = np.concatenate([h, np.repeat(h[-1:], k - n, axis=0)])
            outs.append(sess.run(["out_sample"], {"sample": s, "timestep": self._timestep_array(t, k),
                                                  "encoder_hidden_states": h})[0][:n])
        return np.concatenate(outs)

    def denoise(self, image_latent: np.ndarray, cond: np.ndarray, noise: np.ndarray,
                max_steps: int | None = None, callback=None) -> np.ndarray:
        """DDIM with classifier-free guidance.

        ``image_latent`` (1 or M, 4, h, w), ``cond`` (M, 1, 768), ``noise`` (M, 4, h, w) float32 → latents
        (M, 4, h, w) float32 (scaled latent space). ``max_steps`` stops early (tests); ``callback(i, t, latents)``
        is called after each step (outside the timed overhead). Timing → ``last_timing``.
        """
        m = noise.shape[0]
        c = noise.shape[1]
        s = np.float32(self.guidance_scale)
        timesteps = self.scheduler.set_timesteps(self.steps)
        if max_steps is not None:
            timesteps = timesteps[: int(max_steps)]
        # Fixed parts of the UNet input, built once: [uncond (M), cond (M)] × [latents ++ image latent].
        unet_in = np.zeros((2 * m, c + image_latent.shape[1], *noise.shape[2:]), dtype=self.unet_dtype)
        unet_in[m:, c:] = np.broadcast_to(image_latent, (m, *image_latent.shape[1:]))
        hidden = np.zeros((2 * m, *cond.shape[1:]), dtype=self.unet_hidden_dtype)
        hidden[m:] = cond
        latents = (noise * np.float32(self.scheduler.init_noise_sigma)).astype(np.float32)
        timing = SamplerTiming(steps=len(timesteps))
        t_loop = time.perf_counter()
        for i, t in enumerate(timesteps):
            t0 = time.perf_counter()
            unet_in[:m, :c] = latents
            unet_in[m:, :c] = latents
            t1 = time.perf_counter()
            out = self._unet(unet_in, int(t), hidden)
            t2 = time.perf_counter()
            eps = out[m:].astype(np.float32, copy=True)
            eps -= out[:m]
            eps *= s
            eps += out[:m]
            latents = self.scheduler.step(eps, int(t), latents)
            t3 = time.perf_counter()
            timing.unet_s += t2 - t1
            timing.per_step_overhead_s.append((t1 - t0) + (t3 - t2))
            if callback is not None:
                callback(i, int(t), latents)
        timing.loop_s = time.perf_counter() - t_loop
        self.last_timing = timing
        return latents

    def decode(self, latents: np.ndarray) -> np.ndarray:
        """(M, 4, h, w) latents → (M, 8h, 8w, 3) uint8 RGB via ``vae_decoder(latents / scaling_factor)``."""
        sess = self.sessions["vae_decoder/model.onnx"]
        fixed = _fixed_batch(sess.get_inputs()[0])
        chunk = fixed or self.decode_batch
        outs = []
        for i in range(0, latents.shape[0], chunk):
            part = (latents[i : i + chunk] / np.float32(self.scaling_factor)).astype(np.float32)
            n = part.shape[0]
            if fixed and n < chunk:
                part = np.concatenate([part, np.repeat(part[-1:], chunk - n, axis=0)])
            img = sess.run(["sample"], {"latent_sample": part})[0][:n].astype(np.float32)
            outs.append((np.clip((img + 1.0) / 2.0, 0.0, 1.0) * 255.0).round().astype(np.uint8))
        return np.ascontiguousarray(np.concatenate(outs).transpose(0, 2, 3, 1))

    def initial_noise(self, m: int, latent_hw: tuple[int, int], seed: int) -> np.ndarray:
        """(M, 4, h, w) float32 standard normal from ``numpy.random.default_rng(seed)``."""
        return np.random.default_rng(int(seed)).standard_normal((m, 4, *latent_hw), dtype=np.float32)

    def generate(self, crop: np.ndarray, deltas_deg: np.ndarray, seed: int, delta_radius: float = 0.0) -> np.ndarray:
        """Novel views of the object in ``crop`` (256, 256, 3) uint8 RGB, centred on white.

        ``deltas_deg`` (M, 2) [Δaz, Δel] degrees relative to the input camera (docs/CONTRACTS.md); ``seed`` fixes the
        initial noise. Returns (M, 256, 256, 3) uint8 RGB.
        """
        deltas = np.asarray(deltas_deg, dtype=np.float64).reshape(-1, 2)
        embeds, image_latent = self.encode_image(crop)
        cond = self.project(embeds, pose_vectors(deltas, delta_radius))
        noise = self.initial_noise(deltas.shape[0], image_latent.shape[2:], seed)
        return self.decode(self.denoise(image_latent, cond, noise))
