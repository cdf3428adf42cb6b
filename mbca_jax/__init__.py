"""mbca_jax: multi-agent model-based credit assignment for MJX locomotion, in JAX.

Importing the package changes no environment variable or XLA flag; its command lines set the
flags they run with (`mbca_jax.run.xla_flags.for_this_process`).
"""

__version__ = "0.2.0"
