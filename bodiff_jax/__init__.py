"""bodiff_jax: BoDiffusion (full-body motion from sparse VR tracking) in JAX/Flax."""

__version__ = "0.1.0"
