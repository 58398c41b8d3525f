"""What no model can beat on the built-in flights: the recording noise and the unpredictable gusts;
and what the truth plant itself does when it cannot see the current gust."""

from __future__ import annotations

import numpy as np

from quadtcn import metrics, plantfloor
from quadtcn.data.windowing import gather

from . import common


def noise_floor(setup: common.Setup) -> dict | None:
    """MSE of the recorded test targets against the simulator's noise-free truth (built-in flights only)."""
    if setup.truth_test is None:
        return None
    idx = np.arange(len(setup.test))
    recorded = gather(setup.test, idx)["targets"]
    truth = gather(setup.truth_test, idx)["targets"]
    mse = metrics.mse_per_step(recorded, truth)
    return {"mse_velocity": float(mse["velocity"].mean()), "mse_body_rate": float(mse["body_rate"].mean())}


def predictability_floor(setup: common.Setup, *, gust_known: bool = True) -> dict | None:
    """Per-step MSE [F] against the recorded test targets of the truth plant itself, rolled out from
    each window's true state with the future gusts unknown (``plantfloor.gust_free_rollout``); built-in flights only.

    gust_known=False also hides the gust at the window's start (its filter states set to zero, their
    mean): the plant then knows its rotor, battery and steady-wind states but not the current gust,
    the position of a predictor that cannot estimate the gust from the past window at all.
    """
    if setup.sim_config is None or setup.plant is None or setup.truth_test is None:
        return None
    truth = setup.truth_test  # the test windows over the noise-free flights, same starts as setup.test
    local_t0 = truth.starts - truth.offsets[truth.flight_ids]
    pred = np.zeros((len(truth), truth.spec.future_steps, 6))
    for fid, name in enumerate(truth.names):
        rows = np.flatnonzero(truth.flight_ids == fid)
        flight = slice(truth.offsets[fid], truth.offsets[fid + 1])
        plant = setup.plant[name] if gust_known else plantfloor.without_gust(setup.plant[name])
        pred[rows] = plantfloor.predictability_floor(setup.sim_config, truth.states[flight], truth.commands[flight],
                                              plant, local_t0[rows], truth.spec.future_steps)
    mse = metrics.mse_per_step(pred, gather(setup.test, np.arange(len(setup.test)))["targets"])
    return {"mse_velocity": mse["velocity"].tolist(), "mse_body_rate": mse["body_rate"].tolist()}


def floor_lines(noise: dict | None, predictability: dict | None, dt: float, gust_blind: dict | None = None) -> str:
    """The table's notes on the floors ('' when there are none)."""
    lines = []
    if noise is not None:
        lines.append(f"Noise floor of the recorded targets (MSE against the simulator's noise-free truth): "
                     f"velocity {noise['mse_velocity']:.3g} (m/s)^2, body rate {noise['mse_body_rate']:.3g} (rad/s)^2.")
    for floor, what in ((predictability, "Predictability floor (the truth plant from the true state, future gusts unknown, "
                                         "scored like the models)"),
                        (gust_blind, "Gust-blind plant (the same, but the gust at the window's start unknown too)")):
        if floor is not None:
            steps = metrics.horizon_steps(dt, (0.01, 0.45, 0.90), len(floor["mse_velocity"]))
            at = lambda q: ", ".join(f"{floor[q][k]:.3g}" for k in steps)  # noqa: E731
            times = " / ".join(f"{(k + 1) * dt:.2f}" for k in steps)
            lines.append(f"{what} at {times} s: velocity {at('mse_velocity')} (m/s)^2, "
                         f"body rate {at('mse_body_rate')} (rad/s)^2.")
    return "\n\n".join(lines)
