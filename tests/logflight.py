"""A smooth synthetic flight for the log-format tests: angles a quaternion can carry back
(|roll|, |pitch| < 0.6 rad, |yaw| < 2.5 rad), rates consistent with nothing in particular, commands
inside any reader's range once scaled (``commands`` in 0..1)."""

import numpy as np

from quadtcn.data.flight import Flight, from_table


def log_flight(seconds: float = 4.0, dt: float = 0.01, seed: int = 0, name: str = "log") -> Flight:
    """[N] samples at ``dt`` of smooth sinusoids; commands u in [0.3, 0.9] (normalised)."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(seconds / dt))) * dt
    def smooth(count, amplitude, offset=0.0):
        freq = rng.uniform(0.1, 1.0, size=(2, count))
        phase = rng.uniform(0, 2 * np.pi, size=(2, count))
        wave = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(axis=1) / 2
        return offset + amplitude * wave
    euler = smooth(3, np.array([0.5, 0.5, 2.4]))
    table = np.concatenate([t[:, None], euler, smooth(3, 2.0, 1.0), smooth(3, 1.5), smooth(3, 1.0),
                            smooth(4, 0.25, 0.6)], axis=1)
    return from_table(name, table)
