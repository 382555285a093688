"""One module per pipeline stage (a thin shell: read through stages.catalog, call meshpose, write through schemas)."""
