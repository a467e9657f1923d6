"""Simulated robots and benchmarks (Meta-World on MuJoCo) with their instruction phrasings."""
