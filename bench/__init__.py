"""Benchmarks (``make bench``): timing targets live here, never in tests.

Every ``bench/bench_*.py`` module exposes ``run() -> dict``; ``python -m bench [NAME ...]`` runs
them (all by default) on one thread and prints one JSON object ``{name: result}``.
"""
