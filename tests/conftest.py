"""Shared test configuration: keep BLAS and torch to one thread so parallel helpers and CI's 2 cores stay predictable."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("LP_NUM_THREADS", "1")
