"""What sets high-error windows apart: per-window flight-regime features."""

from __future__ import annotations

import numpy as np


def window_features(batch: dict, dt: float) -> dict[str, np.ndarray]:
    """Per-window features over past and future: [B] each.

    speed (m/s): mean world speed; command_rate (units/s): mean |du/dt|;
    attitude_var (rad^2): variance of roll plus pitch; tilt (rad): mean |roll| + |pitch|.
    """
    states = np.concatenate([batch["past_states"], batch["future_states"]], axis=1)
    commands = np.concatenate([batch["past_commands"], batch["future_commands"]], axis=1)
    speed = np.linalg.norm(states[..., 9:12], axis=-1).mean(axis=1)
    command_rate = np.abs(np.diff(commands, axis=1)).mean(axis=(1, 2)) / dt
    attitude_var = states[..., 0].var(axis=1) + states[..., 1].var(axis=1)
    tilt = (np.abs(states[..., 0]) + np.abs(states[..., 1])).mean(axis=1)
    return {"speed": speed, "command_rate": command_rate, "attitude_var": attitude_var, "tilt": tilt}


def compare_tail(features: dict[str, np.ndarray], errors: np.ndarray, *, q: float = 90) -> dict[str, dict[str, float]]:
    """Mean of each feature for windows with error >= the q-th percentile against the rest."""
    tail = errors >= np.percentile(errors, q)
    return {name: {"p90": float(v[tail].mean()), "rest": float(v[~tail].mean()),
                   "ratio": float(v[tail].mean() / max(v[~tail].mean(), 1e-12))}
            for name, v in features.items()}
