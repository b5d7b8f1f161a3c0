import jax

# Precision tests need float64; float32 paths are exercised with explicit dtypes.
jax.config.update("jax_enable_x64", True)
