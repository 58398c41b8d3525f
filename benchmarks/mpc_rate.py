"""MPPI control steps per second and per-step latency with physics and End2End-TCN predictors.

    python -m benchmarks.mpc_rate [--quick] [--json PATH] [--ks 64,256,1024] [--models physics,end2end_tcn@quick,end2end_tcn@5]
                                  [--shared-past off|on|both]

One control step is one jit-compiled ``quadtcn.control`` MPPI update: K candidate command
sequences over the model's horizon (P = 64, F = 90 at 100 Hz, commands held 2 steps), predicted
and scored, the plan moved. Per (model, K): steps per second (1 / median), p50 and p99 latency over
repeated steps after a compiling warm-up. ``--shared-past on`` computes the past once per step and
shares it with the K candidates (End2End-TCN; other models have no shared-past predictor, so
those points are skipped with a note). ``--quick``: fewer calls (about 2 s per point).

What bounds a point: ``predictor_ms`` is the K-candidate prediction alone (compiled by itself),
``predictor_gflop`` its work per control step (XLA's cost analysis; not given for the physics
rollout, whose loop body the analysis counts once), and
``matmul_bound_steps_per_s`` the rate were that work done at this machine's float32 2048^3 matmul
rate (``matmul_gflops``, measured once per run) and the rest of the step were free: no formulation
of the same arithmetic on this machine gets much past it.
"""

from __future__ import annotations

import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402
from quadtcn import control, vehicles  # noqa: E402
from quadtcn.models import build, default_config  # noqa: E402

MODELS = ("physics", "end2end_tcn@quick", "end2end_tcn@5")
KS = (64, 256, 1024)
DT = 0.01


def shared_past_predictor(model):
    """The predictor computing the past once per control step (``control.shared_past``: End2End-TCN's
    past positions through ``TCN.warm``, the K futures through ``TCN.extend``), or None where the
    model has none (its shared-past points would only repeat the plain ones)."""
    return control.shared_past(model) if control.has_shared_past(model) else None


def model_and_variables(spec: str, past: int, future: int):
    """(name, size, Model, variables) for 'name' or 'name@size'."""
    name, _, size = spec.partition("@")
    model = build(name, default_config(name, size=size or None, dt_s=DT))
    example = {k: jnp.asarray(v) for k, v in common.synthetic_batch(2, past, future).items()}
    return name, size or None, model, model.init(jax.random.PRNGKey(0), example)


def shared_window(k: int, past: int, future: int):
    """(past_states [P, 12], past_commands [P, 4], future_commands [K, F, 4]) of one synthetic window,
    its future copied to the K candidates."""
    window = common.synthetic_batch(1, past, future)
    futures = jnp.asarray(np.repeat(window["future_commands"], k, axis=0))
    return jnp.asarray(window["past_states"][0]), jnp.asarray(window["past_commands"][0]), futures


def predictor_cost(predict, variables, k: int, past: int, future: int, *, quick: bool) -> dict:
    """The K-candidate prediction alone: predictor_ms (median) and predictor_gflop (XLA's cost
    analysis; None for a program with a loop, whose body the analysis counts once, not per trip)."""
    args = (variables, *shared_window(k, past, future))
    lowered = jax.jit(lambda *a: predict(*a)[0]).lower(*args)
    compiled = lowered.compile()
    times = common.time_within(lambda: compiled(*args), min_calls=5, max_calls=50 if quick else 300,
                               seconds=1.0 if quick else 5.0, warmup=2)
    looped = "stablehlo.while" in lowered.as_text()
    return {"predictor_gflop": None if looped else float(lowered.cost_analysis()["flops"]) / 1e9,
            "predictor_ms": 1e3 * common.median(times)}


def measure(model, variables, predict, k: int, past: int, future: int, *, quick: bool) -> dict:
    """Timing of one MPPI configuration: steps_per_s, p50_ms, p99_ms."""
    config = control.MPPIConfig(samples=k, horizon=future, hold=2)
    mppi = control.make_mppi(predict, config, vehicles.PELICAN, DT)
    past_s, past_u, _ = shared_window(1, past, future)
    last = np.asarray(past_s[-1])
    t = DT * np.arange(1, future + 1)[:, None]
    reference = control.reference_window(last[3:6] + t * np.array([0.5, 0.0, 0.0]), np.tile([0.5, 0.0, 0.0], (future, 1)),
                                         np.full(future, last[2]))
    state = [mppi.init(jax.random.PRNGKey(1))]

    def one():
        u, state[0], _ = mppi.step(variables, state[0], past_s, past_u, reference)
        return u

    times = common.time_within(one, min_calls=5 if quick else 20, max_calls=50 if quick else 300,
                               seconds=2.0 if quick else 10.0, warmup=2)
    return {"steps_per_s": 1.0 / common.median(times), "p50_ms": 1e3 * common.median(times),
            "p99_ms": 1e3 * common.p99(times), "calls": int(len(times))}


def run(model_specs=MODELS, ks=KS, *, shared=("off",), quick: bool = False, past: int = common.PAST_STEPS,
        future: int = common.FUTURE_STEPS, matmul_n: int = 2048) -> dict:
    out = common.window_header(past, future, quick)
    out["hold"], out["dt"], out["points"], out["notes"] = 2, DT, [], []
    out["matmul_gflops"] = common.matmul_gflops(matmul_n)
    for spec in model_specs:
        name, size, model, variables = model_and_variables(spec, past, future)
        for mode in shared:
            predict = control.broadcast_past(model) if mode == "off" else shared_past_predictor(model)
            if predict is None:
                out["notes"].append(f"{spec}: no shared-past predictor (its rollout reads the past only through "
                                    f"its initial state); skipped")
                continue
            for k in ks:
                row = {"model": name, "size": size, "k": k, "shared_past": mode == "on"}
                row.update(measure(model, variables, predict, k, past, future, quick=quick))
                row.update(predictor_cost(predict, variables, k, past, future, quick=quick))
                gflop = row["predictor_gflop"]
                row["matmul_bound_steps_per_s"] = None if gflop is None else out["matmul_gflops"] / gflop
                out["points"].append(row)
    return out


COLUMNS = [("model", "model", "s"), ("size", "size", "s"), ("k", "K", "d"), ("shared_past", "shared past", ""),
           ("steps_per_s", "steps/s", ".1f"), ("p50_ms", "p50 ms", ".2f"), ("p99_ms", "p99 ms", ".2f"),
           ("predictor_ms", "predictor ms", ".2f"), ("predictor_gflop", "predictor GFLOP", ".3f"), ("matmul_bound_steps_per_s", "matmul bound steps/s", ".1f")]


def report(out: dict) -> str:
    lines = [common.title(out), f"P={out['past_steps']} F={out['future_steps']}, commands held {out['hold']} steps; "
             f"float32 matmul {out['matmul_gflops']:.1f} GFLOP/s", "",
             common.markdown_table(out["points"], COLUMNS)]
    return "\n".join(lines + [f"note: {n}" for n in out["notes"]])


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "fewer calls per point (about 2 s each)")
    parser.add_argument("--ks", default=",".join(map(str, KS)), help="comma-separated candidate counts K")
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated name or name@size")
    parser.add_argument("--shared-past", choices=("off", "on", "both"), default="off",
                        help="share the past's computation among the K candidates (End2End-TCN; both: measure each)")
    parser.add_argument("--matmul-n", type=int, default=2048, help="side of the reference matmul")
    args = parser.parse_args(argv)
    shared = ("off", "on") if args.shared_past == "both" else (args.shared_past,)
    out = run(common.comma_list(args.models), common.comma_list(args.ks, int), shared=shared, quick=args.quick,
              past=args.past, future=args.future, matmul_n=args.matmul_n)
    return common.finish(out, report, "mpc_rate", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
