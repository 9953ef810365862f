"""Configurations the tests sample (random ones plus the awkward ones), and finite differences."""
import numpy as np
from tolerances import FD_STEP


def random_configs(rng, n_sections, count=6, with_zero=True):
    """Random configurations plus the straight pose, theta = 1e-7 and a mixed one."""
    nq = 2 * n_sections
    qs = [rng.uniform(-1.5, 1.5, nq) for _ in range(count)]
    if with_zero:
        z = rng.uniform(-1.0, 1.0, nq)
        z[0::2] = 0.0
        tiny = z.copy()
        tiny[0::2] = 1e-7
        mixed = rng.uniform(-1.0, 1.0, nq)
        mixed[0] = 0.0
        qs += [z, tiny, mixed, np.zeros(nq)]
    return qs


def central_diff(f, x, h=FD_STEP):
    """Central differences of ``f`` at ``x`` (n,): ``df/dx`` with the derivative axis last."""
    cols = []
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = h
        cols.append((np.asarray(f(x + e)) - np.asarray(f(x - e))) / (2 * h))
    return np.stack(cols, axis=-1)
