"""evojax: a JAX/Flax reimplementation of the Evo-Depth vision-language-action policy."""

__version__ = "0.1.0"
