"""mbca_jax: multi-agent model-based credit assignment for MJX locomotion, in JAX."""

__version__ = "0.1.0"
