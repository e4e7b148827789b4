"""Skeleton and body geometry: rotations (JAX) and their NumPy mirror, the SMPL skeleton,
forward kinematics, the SMPL body model and the sparse tracking signal."""
