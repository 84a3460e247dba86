"""Experiments above training and evaluation: the paper's protocol (``paper``), the main job (``quickstart``) and the retention evaluation and gate (``retention``).

(Speed and memory measurements are elsewhere: the repository's ``benchmarks/`` scripts.)
"""
