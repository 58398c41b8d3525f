"""Training throughput against device count: ``train.fit`` data-parallel over 1, 2, 4 ... devices.

    python -m benchmarks.scaling [--quick] [--json PATH] [--devices 1,2,4] [--shard batch|members]

Each point runs in its own subprocess (JAX fixes the device count when it starts): on the CPU
with that many forced host devices (``jax_num_cpu_devices``; they share this machine's cores, so
the CPU points measure the sharding overhead rather than a speed-up), on an accelerator with the
first N devices. The rate is the mean of ``fit``'s per-epoch ``samples_per_s`` (windows through
the whole K-member step per second, leaving out each epoch's first step, which may compile),
measured through the real loop: host-side gathering, placement of the global batch, the step.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np

from benchmarks import common

QUICK = dict(size="tiny", batch_size=64, steps=10, epochs=2, windows=2048)
FULL = dict(size="quick", batch_size=256, steps=20, epochs=3, windows=8192)


def _flights(n_windows: int, seed: int = 0):
    """Smooth random flights (sums of sinusoids) giving at least ``n_windows`` windows of P + F."""
    from quadtcn.data.flight import COLUMNS, from_table

    rng = np.random.default_rng(seed)
    per_flight = 2000
    length = per_flight + common.PAST_STEPS + common.FUTURE_STEPS
    flights = []
    for k in range(-(-n_windows // per_flight)):
        t = np.arange(length) * 0.01
        freq, phase = rng.uniform(0.1, 2.0, (3, len(COLUMNS) - 1)), rng.uniform(0, 2 * np.pi, (3, len(COLUMNS) - 1))
        signal = np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None]).sum(axis=1) * 0.3
        signal[:, -4:] = 100.0 + 30.0 * signal[:, -4:]  # motor commands around mid-range
        flights.append(from_table(f"bench{k}", np.concatenate([t[:, None], signal], axis=1)))
    return flights


def measure(devices: int, *, size: str, batch_size: int, steps: int, epochs: int, windows: int, shard: str,
            members: int) -> dict:
    """One point, in this process: fit end2end_tcn of ``size`` on the first ``devices`` devices."""
    import jax

    from quadtcn import models, train
    from quadtcn.data import windowing

    flights = _flights(windows)
    data = train.FitData(windowing.make_windows(flights, windowing.WindowSpec(common.PAST_STEPS, common.FUTURE_STEPS)),
                         None, windowing.fit_normalization(flights))
    config = train.TrainConfig(epochs=epochs, batch_size=batch_size, max_steps_per_epoch=steps, patience=None,
                               checkpoint_every=10**9)
    result = train.fit("end2end_tcn", models.default_config("end2end_tcn", size=size), data, config,
                       list(range(members)), progress=False, devices=jax.devices()[:devices],
                       data_parallel="on" if devices > 1 else "off", shard=shard)
    rates = [h["samples_per_s"] for h in result.history if h["samples_per_s"] is not None]
    return {"devices": devices, "samples_per_s": float(np.mean(rates)), "epochs_timed": len(rates)}


def _worker(args) -> None:
    import jax

    if args.platform_cpu:
        jax.config.update("jax_num_cpu_devices", args.worker)
    common.configure()
    options = QUICK if args.quick else FULL
    point = measure(args.worker, shard=args.shard, members=args.members, **options)
    point["device"] = common.device()
    print(json.dumps(point))


def _run_point(devices: int, args, cpu: bool) -> dict:
    command = [sys.executable, "-m", "benchmarks.scaling", "--worker", str(devices), "--shard", args.shard,
               "--members", str(args.members)] + (["--quick"] if args.quick else []) + (["--platform-cpu"] if cpu else [])
    done = subprocess.run(command, capture_output=True, text=True, timeout=args.timeout_s)
    if done.returncode != 0:
        raise SystemExit(f"scaling: the {devices}-device run failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="tiny model, few steps (seconds per point)")
    parser.add_argument("--json", default=None, help="write the results here")
    parser.add_argument("--devices", default=None,
                        help="comma-separated device counts (default: 1,2,4 on the CPU; 1,2,4.. up to the GPU count)")
    parser.add_argument("--shard", default="batch", choices=("batch", "members"))
    parser.add_argument("--members", type=int, default=None, help="K seeds (default 1 for batch, max devices for members)")
    parser.add_argument("--timeout-s", type=float, default=900.0, help="give up on a point after this long")
    parser.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    parser.add_argument("--platform-cpu", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker is not None:
        return _worker(args)

    # Probe in a subprocess: initialising a GPU backend here would hold memory the points need.
    probe = subprocess.run([sys.executable, "-c", "import jax; print(jax.default_backend(), jax.device_count())"],
                           capture_output=True, text=True, timeout=args.timeout_s, check=True)
    backend, count = probe.stdout.split()[-2:]
    cpu = backend == "cpu"
    available = 1 << 30 if cpu else int(count)
    if args.devices:
        counts = [int(c) for c in args.devices.split(",")]
    else:
        counts = [1, 2, 4] if cpu else [c for c in (1, 2, 4, 8, 16) if c <= available]
    if max(counts) > available:
        raise SystemExit(f"scaling: asked for {max(counts)} devices, {available} present")
    if args.members is None:
        args.members = max(counts) if args.shard == "members" else 1
    options = QUICK if args.quick else FULL
    points = [_run_point(n, args, cpu) for n in counts]
    for point in points:
        point["speedup"] = point["samples_per_s"] / points[0]["samples_per_s"]
    result = dict(common.header(), device=points[0]["device"], model=f"end2end_tcn size {options['size']}",
                  batch_size=options["batch_size"], members=args.members, shard=args.shard,
                  forced_cpu_devices=cpu, points=points)
    print(f"{result['machine']}\n{report(result)}")
    common.stamp(result, "scaling", argv)
    common.write_json(args.json, result)


def report(out: dict) -> str:
    """The run's setting and its table of samples/s per device count."""
    forced = " (forced host devices)" if out.get("forced_cpu_devices") else ""
    return (f"{out['device']}; {out['model']}, global batch {out['batch_size']}, K={out['members']}, "
            f"shard={out['shard']}{forced}\n\n"
            + common.markdown_table(out["points"], [("devices", "devices", "d"), ("samples_per_s", "samples/s", ".0f"),
                                                    ("speedup", "vs 1 device", ".2f")]))


if __name__ == "__main__":
    main()
