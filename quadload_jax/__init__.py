"""quadload_jax: differentiable, vectorised simulator of a quadrotor with an uncertain slung load."""
