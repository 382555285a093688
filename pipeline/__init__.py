"""The `pipeline` command line: thin orchestration over the stages (typer, DVC)."""

import os

# Before torch loads OpenMP: passive workers instead of spinning ones (a large win on small shared CPUs).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
os.environ.setdefault("DVC_NO_ANALYTICS", "1")
# For the stage processes DVC starts (a process reads it only at its start): glibc's malloc hands every freed
# large tensor back to the OS and page-faults it in again on the next step; keeping the memory makes training about
# a quarter faster on CPU (BENCHMARKS.md). Ignored where the C library is not glibc.
MALLOC_TUNABLES = "glibc.malloc.mmap_threshold=4294967296:glibc.malloc.trim_threshold=4294967296"
STARTED_WITH_MALLOC_TUNABLES = "GLIBC_TUNABLES" in os.environ
os.environ.setdefault("GLIBC_TUNABLES", MALLOC_TUNABLES)
