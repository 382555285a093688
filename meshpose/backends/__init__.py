"""Backends of the per-object stages: segmenters (``segment``), the Zero-1-to-3 ONNX sampler (``zero123``,
``ddim``), upscalers (``superres``), the ONNX session contract (``onnx_session``) and the crop onto the virtual
canvas (``crop``).

Each stage names its backend in params.yaml; the classical ones (``threshold``, ``grabcut``, ``lanczos``) always
work, the ONNX ones (``sam_onnx``, ``zero123_onnx``, ``esrgan_onnx``) need user-supplied model files
(docs/CONTRACTS.md). Submodules are imported where used, so a stage's code is only what it runs.
"""
