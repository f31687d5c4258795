"""Benchmark evaluation clients (Meta-World MT50, LIBERO) speaking the reference serving
protocol."""
