"""The forward-mode derivative of a closed loop's final state with respect to one position gain, against a
central difference (float64): the check the loop's gradient tests share."""

import jax
import jax.numpy as jnp
import numpy as np


def assert_kp_x_derivative_matches_central_difference(gains, final_state_of, x0=10.0, h=1e-4):
    """d(final x + 3 final r)/d(kp_x) at ``kp_x = x0`` by ``jax.jacfwd`` against a central difference of
    step ``h``.  ``final_state_of(gains) -> State`` runs the loop (compiled once for every evaluation)."""

    def objective(kp_x):
        state = final_state_of(gains._replace(kp_pos=gains.kp_pos.at[0].set(kp_x)))
        return state.pos[0] + 3.0 * state.cable[0]

    x = jnp.asarray(x0, jnp.float64)
    grad = jax.jacfwd(objective)(x)
    fd = (objective(x + h) - objective(x - h)) / (2 * h)
    np.testing.assert_allclose(float(grad), float(fd), rtol=1e-5, atol=1e-9)
    assert abs(float(grad)) > 1e-6
