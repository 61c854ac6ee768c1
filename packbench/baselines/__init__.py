"""Heuristic packing methods and buffer orderings: the paper's baselines and the tuned surface evaluation."""
