"""Linearisation rate: one window's prediction and its Jacobian in the future commands, as MPC needs.

    python -m benchmarks.jacobian_rate [--quick] [--json PATH] [--models end2end_tcn@quick,...]

For each model (``name`` or ``name@size``), batch 1: ms per call (median) of the jit-compiled
prediction [F, 6] from ``windowing.make_batch(past_states, past_commands, u)``, of ``jax.jacfwd``
and of ``jax.jacrev`` of it with respect to u [F, 4] (the full [F, 6, F, 4] Jacobian), and the
largest difference between the two Jacobians. Weights are the untrained initialisation (speed
does not depend on them). ``--quick`` times fewer calls.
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
from quadtcn.data import windowing  # noqa: E402
from quadtcn.models import build, default_config  # noqa: E402

MODELS = ("physics", "end2end_tcn@quick", "end2end_tcn@5", "motor_hybrid@quick", "lstm_hybrid@quick")


def measure(label: str, *, seconds: float, past: int, future: int) -> dict:
    """One row: ms/call of predict, jacfwd and jacrev for the model ``label`` (``name[@size]``)."""
    name, _, size = label.partition("@")
    model = build(name, default_config(name, size=size or None))
    data = {k: jnp.asarray(v) for k, v in common.synthetic_batch(1, past, future).items()}
    variables = model.init(jax.random.PRNGKey(0), data)
    xs, us, u = data["past_states"][0], data["past_commands"][0], data["future_commands"][0]

    def predict(u):
        return model.predict(variables, windowing.make_batch(xs, us, u))[0]

    fns = {"predict": jax.jit(predict), "jacfwd": jax.jit(jax.jacfwd(predict)), "jacrev": jax.jit(jax.jacrev(predict))}
    row = {"model": label, "name": name, "size": size or None}
    for key, fn in fns.items():
        times = common.time_within(lambda: fn(u), min_calls=3, max_calls=100, seconds=seconds, warmup=1)
        row[f"{key}_ms"] = 1e3 * common.median(times)
    row["jac_max_abs_diff"] = float(np.abs(np.asarray(fns["jacfwd"](u)) - np.asarray(fns["jacrev"](u))).max())
    return row


COLUMNS = [("model", "model", "s"), ("predict_ms", "predict ms", ".2f"), ("jacfwd_ms", "jacfwd ms", ".1f"),
           ("jacrev_ms", "jacrev ms", ".1f"), ("jac_max_abs_diff", "max |fwd - rev|", ".1e")]


def run(models=MODELS, *, quick: bool = False, past: int = common.PAST_STEPS, future: int = common.FUTURE_STEPS,
        seconds: float | None = None) -> dict:
    out = common.window_header(past, future, quick)
    seconds = seconds if seconds is not None else (0.5 if quick else 2.0)
    out["jacobians"] = [measure(m, seconds=seconds, past=past, future=future) for m in models]
    return out


def report(out: dict) -> str:
    return "\n".join([common.title(out),
                      f"P={out['past_steps']} F={out['future_steps']}, batch 1, Jacobian [F, 6, F, 4]", "",
                      common.markdown_table(out["jacobians"], COLUMNS)])


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "fewer timed calls")
    parser.add_argument("--models", default=",".join(MODELS), help="comma-separated name or name@size")
    parser.add_argument("--seconds", type=float, default=None,
                        help="seconds of timed calls per function, at least 3 calls (default 2, quick 0.5)")
    args = parser.parse_args(argv)
    out = run(common.comma_list(args.models), quick=args.quick, past=args.past, future=args.future, seconds=args.seconds)
    return common.finish(out, report, "jacobian_rate", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
