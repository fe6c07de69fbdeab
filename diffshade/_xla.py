"""The places where diffshade works around XLA's CPU back-end, in one file.

Each entry says what XLA does, what diffshade does instead, and the benchmark
that justifies it (``benchmarks/``; figures in ``docs/benchmarks.md``). Code
elsewhere calls these helpers instead of repeating the workaround, so that a
fixed XLA needs one change here.
"""

from __future__ import annotations
