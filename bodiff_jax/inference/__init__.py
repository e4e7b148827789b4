"""Inference: whole-sequence sampling and regression, the online Streamer, window plans,
smoothing, the tracker fit and the placement of a prediction in the world."""
