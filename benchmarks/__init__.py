"""Benchmarks of the pipeline's parts, importable (``pipeline bench speed`` calls them) and runnable as
scripts from a checkout (``python benchmarks/bench_rasterizer.py ...``)."""
