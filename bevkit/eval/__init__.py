"""Evaluation: closed-loop driving benchmarks and reports."""
