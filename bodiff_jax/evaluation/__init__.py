"""Evaluation: the metrics, FID, the evaluation of a trained run, its report and the
published reference numbers."""
