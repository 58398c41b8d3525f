"""Data aggregation for MPC: the model learns where its own controller flies.

Round r flies ``courses`` training references (never the held-out ones) with MPPI and the current
End2End-TCN, adds the flown flights (measured states and the commands sent, ``closedloop.to_flight``)
to the training windows and refits the model from its current variables (a warm start: another
cosine cycle of the recipe's learning rate, ``refit_steps`` steps); then the held-out courses are
flown again. The flown windows are repeated to make up ``AGGREGATE_SHARE`` of the training
windows: a few seconds of flight among hours would otherwise barely reach a batch.
"""

from __future__ import annotations

import dataclasses
import functools
import time

from quadtcn import ensemble, closedloop, workflows
from quadtcn.data import windowing
from quadtcn.evaluate import score

from . import common
from .runner import run_model

AGGREGATE_SHARE = 0.25  # of the training windows, the flown flights' (repeated)


def test_mse(setup: common.Setup, model, variables) -> list[float]:
    """[F] velocity MSE, (m/s)^2, of the members' mean on the test windows (the cascade's flights)."""
    predict = functools.partial(ensemble.member_predictions, model, variables)
    return score(predict, setup.test, batch_size=workflows.eval_batch_size(setup.as_prepared())).entry["mse_velocity"]


def flight_indices(names) -> list[int]:
    """The built-in flights' indices (``sim_07`` -> 7), what ``closedloop.course`` takes."""
    return [int(n.split("_")[1]) for n in names]


def training_courses(setup: common.Setup, count: int, round_: int, samples: int) -> list[closedloop.Course]:
    """Round ``round_``'s (1, 2, ...) ``count`` training references, new ones each round."""
    train = sorted(flight_indices(setup.split.train))
    pick = [train[((round_ - 1) * count + i) % len(train)] for i in range(count)]
    return [closedloop.course(setup.sim_config, i, samples, setup.window.future_steps) for i in pick]


def with_flown(setup: common.Setup, flights) -> tuple[windowing.Windows, int]:
    """(training windows plus the flown flights' windows repeated to ``AGGREGATE_SHARE``, repeats)."""
    if not flights:  # every flown course crashed before a window's length
        return setup.train, 0
    flown = windowing.make_windows(flights, setup.window, part="aggregated flights")
    repeat = max(1, round(AGGREGATE_SHARE / (1 - AGGREGATE_SHARE) * len(setup.train) / len(flown)))
    return windowing.concatenate([setup.train] + [flown] * repeat), repeat


def run(setup: common.Setup, settings, samples: int, model, variables, rounds: int, fly, score) -> tuple[dict, list[dict]]:
    """(refitted variables, one record per round, round 0 = before aggregation).

    fly(variables, courses, samples) -> traces flies MPPI with the model (courses None: the held-out
    ones); score(variables, traces, test_mse=None) -> the results entry over the held-out courses.
    A round's record: its entry, the held-out traces
    (key "traces"), flights added so far, training windows, refit steps and seconds.
    """
    traces = fly(variables, None)
    history = [{"round": 0, "entry": score(variables, traces), "traces": traces, "flights_added": 0,
                "train_windows": len(setup.train), "refit_steps": 0, "refit_seconds": 0.0}]
    flights, long_enough = [], max(samples, setup.window.window_steps)
    for r in range(1, rounds + 1):
        flown = fly(variables, training_courses(setup, settings.courses, r, long_enough), long_enough)
        flights += [closedloop.to_flight(t, f"mpc_round{r}_{i}", setup.dt) for i, t in enumerate(flown)
                    if len(t["measured"]) >= setup.window.window_steps]
        train, repeat = with_flown(setup, flights)
        train_config = dataclasses.replace(setup.run.train, seed=setup.args.seed + r, steps=settings.refit_steps)
        start = time.perf_counter()
        outcome = run_model(setup._replace(train=train), "end2end_tcn", model.config, train_config,
                            tag=f"end2end_tcn_round{r}", members=1, init_variables=variables)
        variables = outcome.variables
        seconds = time.perf_counter() - start
        traces = fly(variables, None)
        entry = score(variables, traces, outcome.entry["mse_velocity"])  # run_model scored the test windows
        history.append({"round": r, "entry": entry, "traces": traces, "flights_added": len(flights),
                        "repeat": repeat, "train_windows": len(train), "refit_steps": settings.refit_steps,
                        "refit_seconds": seconds})
    return variables, history


def table(history: list[dict], dt: float, future: int) -> str:
    """Markdown: per round, tracking and the velocity error along the flown flights against the test windows'."""
    lines = [f"| round | flights added | training windows | refit steps | position RMSE (m) | crashes | "
             f"vel MSE at {future * dt:.2f} s along its flights | on the test windows | ratio |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for h in history:
        e = h["entry"]
        lines.append(f"| {h['round']} | {h['flights_added']} | {h['train_windows']} | {h['refit_steps']} | "
                     f"{e['position_rmse_m']:.3f} | {e['crashes']} | {error_cells(e)} |")
    return "\n".join(lines)


def error_cells(entry: dict) -> str:
    """Table cells: last-step velocity MSE along the flown flights | on the test windows | their ratio
    (dashes where the flights were shorter than one window)."""
    along, test = entry.get("prediction_mse_velocity"), entry.get("test_mse_velocity")
    if not along or not test:
        return "- | - | -"
    return f"{along[-1]:.4g} | {test[-1]:.4g} | {along[-1] / test[-1]:.2f}"
