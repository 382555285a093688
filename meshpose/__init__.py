"""The library: geometry, rendering, the synthetic world, the neural-mesh model, inference, backends.

No knowledge of the artifact layout (that is stages.catalog)."""
