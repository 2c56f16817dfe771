"""Evaluation: policies run on a split, the paper's metrics, tables, pictures and training curves."""
