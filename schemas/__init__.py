"""Artifact contracts: pydantic row models, the Parquet/NPZ codecs that validate them, manifests.

The bottom layer: imports nothing of meshpose, stages or pipeline."""
