"""The float32 criterion the fast path is held to against the reference implementation (issue 13): statuses
identical, no fatal run, final states within 1e-5 of the state's norm over the mission."""

import numpy as np

from quadload_jax.model import plant


def assert_final_states_agree(fast, reference, tol=1e-5):
    """``fast`` and ``reference``: the :class:`~quadload_jax.batch.BatchResult` of one batch on each path (with
    logs).  Compares the last log sample's vehicle and cable state, member by member."""
    n = np.shape(reference.status)[0]
    finals = [np.stack([np.concatenate([np.asarray(leaf[i, -1]).ravel() for leaf in res.log[1:7]])
                        for i in range(n)]).astype(np.float64) for res in (fast, reference)]
    status = np.asarray(reference.status)
    np.testing.assert_array_equal(np.asarray(fast.status), status)
    assert np.all(status & plant.STATUS_FATAL == 0)
    d = np.linalg.norm(finals[0] - finals[1], axis=1) / np.linalg.norm(finals[1], axis=1)
    assert np.all(d <= tol), d
