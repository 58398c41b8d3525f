"""What a run writes into its folder: results.json (its record: provenance, dataset and split,
vehicle, identification, seeds, every model's entry) and table.md."""

from __future__ import annotations

import datetime as _dt
import json

from quadtcn import fileio, provenance, vehicles
from quadtcn.data import windowing

from .common import Setup


def dataset_record(setup: Setup) -> dict:
    """The "dataset" entry of results.json."""
    return {
        "source": setup.source,
        "dt": setup.dt,
        "train_flights": list(setup.split.train),
        "val_flights": list(setup.split.val),
        "test_flights": list(setup.split.test),
        **_group_record(setup),
        "n_train_windows": len(setup.train),
        "n_test_windows": len(setup.test),
        "test_stride": setup.recipe.test_stride,
    }


def _group_record(setup: Setup) -> dict:
    """The "groups" entry ({group: [flight names]}) and "group_split" ({part: [groups]}); empty without groups."""
    if not setup.groups:
        return {}
    parts = {part: list(dict.fromkeys(setup.groups[n] for n in getattr(setup.split, part)))
             for part in ("train", "val", "test")}
    return {"groups": windowing.groups_listing(setup.groups), "group_split": parts}


def results_record(setup: Setup, experiment: str, entries: dict) -> dict:
    """results.json of an experiment: how it was made, on what, and ``entries`` (model -> entry)."""
    return {
        "experiment": experiment,
        "created": _dt.datetime.now().isoformat(timespec="seconds"),
        "machine": provenance.machine(),
        "provenance": provenance.record(setup.started, setup.git_at_start),
        "dataset": dataset_record(setup),
        "past_steps": setup.window.past_steps,
        "future_steps": setup.window.future_steps,
        "vehicle": vehicles.to_dict(setup.vehicle),
        "identified_vehicle": vehicles.to_dict(setup.identified.vehicle) if setup.identified else None,
        "identification": {"r2": setup.identified.r2, "delay_steps": setup.identified.delay_steps, "tau_s": setup.identified.tau_s,
                           "samples": setup.identified.samples} if setup.identified else None,
        "seeds": {"seed": setup.args.seed, "split_seed": setup.args.split_seed, "members": setup.args.seeds},
        "models": entries,
    }


def write_outputs(setup: Setup, record: dict, table: str) -> None:
    """Print the table; write table.md and results.json into the run folder."""
    print(table)
    fileio.write_text(setup.out_dir / "table.md", table + "\n")
    text = json.dumps(fileio.to_jsonable(record), indent=1)  # unsorted: models stay in the table's order
    fileio.atomic_write(setup.out_dir / "results.json", lambda handle: handle.write(text.encode()))
    print(f"wrote {setup.out_dir}")
