"""Seconds per training step of every model Table I trains, against the quick recipe's table.

    python -m benchmarks.step_cost [--quick] [--json PATH] [--models a,b] [--steps N] [--batch B]

Each model at the quick recipe's size and batch (one member, P = 64, F = 90, the step
``quadtcn.train.fit`` runs, compile and one warm-up step excluded), the median of ``steps`` timed
steps. ``quadtcn.recipes.STEP_SECONDS`` holds these numbers from the 2-core reference host; the
report prints both, and the steps ``recipes.steps_within`` would give from this run's
measurements, so a user on another machine sees what the quick recipe's time becomes there.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402
from benchmarks.train_rate import member_program, time_steps  # noqa: E402
from quadtcn import recipes, train  # noqa: E402
from quadtcn.models import build, default_config, hybrid  # noqa: E402


def run(*, models=tuple(recipes.STEP_SECONDS), steps: int = 8, batch_size: int | None = None,
        past: int = common.PAST_STEPS, future: int = common.FUTURE_STEPS, quick: bool = False,
        train_modes: tuple[str, ...] = (), members: int = 1, size: str | None = None) -> dict:
    """{"rows": [{"model", "mode", "step_s", "recipe_step_s", "ratio"}], "steps_within": ...} as the
    JSON document; a TCN hybrid gets a row per mode of ``train_modes`` (none: its config's mode)."""
    out = common.window_header(past, future, quick)
    quick_recipe = recipes.recipe("quick")
    batch_size = batch_size or quick_recipe.batch_size
    batch = common.synthetic_batch(batch_size, past, future)
    train_config = train.TrainConfig.from_recipe(quick_recipe, batch_size=batch_size)
    rows = []
    for name in models:
        config = default_config(name, size=size or quick_recipe.end2end_size, dt_s=0.01, vehicle="pelican")
        modes = (train_modes or (config.train_mode,)) if isinstance(config, hybrid.HybridConfig) else (None,)
        for mode in modes:
            built = build(name, dataclasses.replace(config, train_mode=mode) if mode else config)
            step, state, _ = member_program(built, train_config, members, batch)
            seconds, _ = time_steps(step, state, steps)
            measured = float(np.median(seconds))
            reference = recipes.STEP_SECONDS.get(name)
            rows.append({"model": name, "mode": mode, "step_s": measured, "recipe_step_s": reference,
                         "ratio": measured / reference if reference else None,
                         "segment_steps": config.segment_steps if mode == "segments" else None})
    out.update(batch_size=batch_size, size=size or quick_recipe.end2end_size, steps=steps, members=members,
               hybrid_train_modes=list(train_modes), rows=rows, quick_train_seconds=recipes.QUICK_TRAIN_SECONDS,
               recipe_steps=quick_recipe.steps)
    if set(models) == set(recipes.STEP_SECONDS) and members == 1 and not train_modes and size in (None, quick_recipe.end2end_size):
        out["steps_within"] = recipes.steps_within(recipes.QUICK_TRAIN_SECONDS, {r["model"]: r["step_s"] for r in rows})
    return out


COLUMNS = [("model", "model", "s"), ("mode", "hybrid train mode", "s"), ("step_s", "s per step", ".4f"), ("recipe_step_s", "recipes.STEP_SECONDS", ".3f"),
           ("ratio", "measured / recipe", ".2f")]


def report(out: dict) -> str:
    modes = out.get("hybrid_train_modes") or ([out["hybrid_train_mode"]] if out.get("hybrid_train_mode") else [])
    mode = f", hybrids {', '.join(modes)}" if modes else ""
    lines = [common.title(out), f"size {out.get('size')}, batch {out['batch_size']}, median of {out['steps']} steps, "
             f"{out.get('members', 1)} member(s){mode}", "",
             common.markdown_table(out["rows"], COLUMNS)]
    if "steps_within" in out:
        lines += ["", f"quick recipe: {out['recipe_steps']} steps per model in {out['quick_train_seconds']:g} s of "
                      f"training on the reference host; from this run's costs: {out['steps_within']}"]
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "2 timed steps per model")
    parser.add_argument("--models", default=",".join(recipes.STEP_SECONDS), help="comma-separated model names")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per model (default 8, quick 2)")
    parser.add_argument("--batch", type=int, default=None, help="windows per step (default: the quick recipe's)")
    parser.add_argument("--hybrid-train-mode", default="",
                        help=f"comma-separated training modes of the TCN hybrids, a row each ({', '.join(hybrid.TRAIN_MODES)}; "
                             "default: their config's)")
    parser.add_argument("--members", type=int, default=1, help="ensemble members trained together (default 1)")
    parser.add_argument("--size", help="named size of every model (default: the quick recipe's, which "
                        "recipes.STEP_SECONDS was measured at)")
    args = parser.parse_args(argv)
    unknown = set(common.comma_list(args.hybrid_train_mode)) - set(hybrid.TRAIN_MODES)
    if unknown:
        parser.error(f"--hybrid-train-mode: {', '.join(sorted(unknown))} is not one of {', '.join(hybrid.TRAIN_MODES)}")
    out = run(models=common.comma_list(args.models), steps=args.steps or (2 if args.quick else 8),
              batch_size=args.batch, past=args.past, future=args.future, quick=args.quick,
              train_modes=common.comma_list(args.hybrid_train_mode) if args.hybrid_train_mode else (),
              members=args.members, size=args.size)
    return common.finish(out, report, "step_cost", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
