"""Experiments above training and evaluation: the paper's protocol (``paper``) and the main job (``quickstart``).

(Speed and memory measurements are elsewhere: the repository's ``benchmarks/`` scripts.)
"""
