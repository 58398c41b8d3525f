"""What identified physics misses on a dataset: the statistics that compare a plant with real flights.

    python -m experiments.plant_residuals [--data PATH --vehicle NAME] [--plant crazyflie] [--out DIR]

Fits ``physics_sysid`` on the training flights (as Table I does) and, on the test flights, reports
its one-step acceleration residual (the measured change of body rate and velocity over one sample
minus the model's, over dt: rad/s^2 and m/s^2), how that residual's power spreads over frequency
(Welch), and its multi-step error against hold-last-state at 0.45 s and 0.90 s. On the built-in
flights it adds the noise floor and the gust-blind floor. Run on real flights and on the built-in
plant of the same vehicle class, the report puts them side by side (``report``).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import numpy as np

from quadtcn import ensemble, evaluate, metrics
from quadtcn.data import windowing
from quadtcn.data.windowing import WindowSpec

from . import common, floors, records, seeds
from .runner import run_model

# Frequency bands (Hz) of the residual's power; the last ends at Nyquist.
BANDS_HZ = (0.0, 1.0, 5.0, 15.0)
CHECK_SECONDS = seeds.CHECK_SECONDS
QUANTITIES = {"body_rate": slice(0, 3), "velocity": slice(3, 6)}


def main(argv=None) -> int:
    args = common.parser("plant_residuals", __doc__).parse_args(argv)
    setup = common.prepare(args, "plant_residuals")
    outcome = run_model(setup, "physics_sysid", members=1)
    entries = {"physics_sysid": outcome.entry, "hold": run_model(setup, "hold").entry}
    one = one_step_residuals(jax.jit(functools.partial(outcome.model.predict, ensemble.member(outcome.variables, 0))),
                             setup.test)
    stats = {**residual_stats(one, setup.dt), **ratio_stats(entries, setup)}
    record = records.results_record(setup, "plant_residuals", entries)
    record["residuals"] = stats
    records.write_outputs(setup, record, "\n".join(stats_table({str(setup.out_dir): record})))
    return 0


def one_step_residuals(predict, windows: windowing.Windows) -> list[np.ndarray]:
    """Per flight of ``windows``, [N, 6] the one-step residual (measured minus predicted change of
    body rate and velocity, over dt) at every sample with a full past window."""
    spec = WindowSpec(past_steps=windows.spec.past_steps, future_steps=1)
    lengths = np.diff(windows.offsets)
    local = [windowing.evaluation_starts(int(n), spec.past_steps, 1) for n in lengths]
    every = dataclasses.replace(windows, spec=spec, starts=np.concatenate([s + o for s, o in zip(local, windows.offsets)]),
                                flight_ids=np.concatenate([np.full(len(s), k, np.int32) for k, s in enumerate(local)]))
    pred, target, _ = evaluate.predict_windows(predict, every)
    residual = (target[:, 0] - pred[:, 0]) / windows.dt
    return [residual[every.flight_ids == k] for k in range(len(lengths)) if (every.flight_ids == k).any()]


def residual_stats(residuals: list[np.ndarray], dt: float) -> dict:
    """RMS per quantity (over samples and axes) and the fraction of its power in each of ``BANDS_HZ``."""
    from scipy import signal

    stats = {}
    for name, axes in QUANTITIES.items():
        parts = [r[:, axes] for r in residuals]
        stacked = np.concatenate(parts)
        stats[f"rms_{name}"] = float(np.sqrt(np.mean(stacked ** 2)))
        power = None
        for part in parts:
            if len(part) < 64:
                continue
            freq, psd = signal.welch(part - part.mean(0), fs=1 / dt, nperseg=min(256, len(part)), axis=0)
            weighted = psd.sum(1) * len(part)
            power = weighted if power is None else power + weighted
        if power is None:
            continue
        # each frequency bin in one band: [0, 1), [1, 5), [5, 15), [15, Nyquist]
        band = np.bincount(np.digitize(freq, BANDS_HZ[1:]), weights=power, minlength=len(BANDS_HZ))
        stats[f"band_fraction_{name}"] = (band / power.sum()).tolist()
    return stats


def ratio_stats(entries: dict, setup: common.Setup) -> dict:
    """physics_sysid over hold (and, on the built-in flights, over the floors) at ``CHECK_SECONDS``."""
    sysid, hold = entries["physics_sysid"], entries["hold"]
    steps = metrics.horizon_steps(setup.dt, CHECK_SECONDS, setup.window.future_steps)
    noise, blind = floors.noise_floor(setup), floors.predictability_floor(setup, gust_known=False)
    out = {"seconds": [(k + 1) * setup.dt for k in steps]}
    for name in QUANTITIES:
        ours = np.asarray(sysid[f"mse_{name}"])[steps]
        out[f"sysid_over_hold_{name}"] = (ours / np.asarray(hold[f"mse_{name}"])[steps]).tolist()
        if blind is not None:
            out[f"sysid_over_gust_blind_{name}"] = (ours / np.asarray(blind[f"mse_{name}"])[steps]).tolist()
            out[f"noise_over_sysid_{name}"] = (noise[f"mse_{name}"] / ours).tolist()
    return out


def stats_table(records: dict[str, dict]) -> list[str]:
    """One markdown row per run (``records``: label -> results.json of this experiment)."""
    head = ["data", "vehicle", "R^2 (vert., roll, pitch, yaw)"]
    for name, unit in (("body_rate", "rad/s^2"), ("velocity", "m/s^2")):
        head += [f"{name} residual RMS ({unit})", "its RMS < 1 / 1-5 / 5-15 / > 15 Hz"]
    head += [f"{q} {s:g} s / hold" for s in CHECK_SECONDS for q in ("vel", "rate")]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, record in records.items():
        stats, r2 = record["residuals"], (record.get("identification") or {}).get("r2") or {}
        cells = [f"`{label}`", record["vehicle"]["name"], ", ".join(f"{v:.2f}" for v in r2.values())]
        for name in QUANTITIES:
            bands = stats.get(f"band_fraction_{name}")
            rms = stats[f"rms_{name}"]
            cells += [f"{rms:.3g}", " / ".join(f"{rms * b ** 0.5:.2g}" for b in bands) if bands else "-"]
        cells += [f"{stats[f'sysid_over_hold_{q}'][i]:.3g}" for i in range(len(CHECK_SECONDS))
                  for q in ("velocity", "body_rate")]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
