"""The paper's figures (5-7) plus calibration and error-by-regime, from a Table I run.

    python -m experiments.figures --run runs/table1_comparison-<timestamp>/ [--only fig5,coverage]
    python -m experiments.figures [table1 flags]      # runs Table I first (it makes the figures)

(a) error against horizon, log scale, every model (Fig. 5); (b) box-whisker distribution of
End2End-TCN body-rate error over the horizon (Fig. 6); (c) predicted against true trajectories for
low- and high-error test windows (Fig. 7); (d) what sets the 90th-percentile windows apart
(speed, rate of change of commands, attitude variance), printed and saved as p90_features.json;
plus coverage of the ensemble spread and error against speed and attitude.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from quadtcn.errors import DataError

from . import common, table1_figures


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if "--run" not in argv:
        from . import table1_comparison

        return table1_comparison.main(argv)
    p = argparse.ArgumentParser(prog="python -m experiments.figures", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--run", required=True, metavar="RUN_DIR", help="the folder of a table1_comparison run")
    p.add_argument("--only", metavar="NAMES", help="comma-separated figures to redraw, each by a unique prefix of "
                   f"its file name (fig5, fig7, coverage); default all: {', '.join(table1_figures.FIGURES)}")
    args = p.parse_args(argv)
    figures = table1_figures.select(args.only)
    run = Path(args.run)
    for needed in ("results.json", "predictions.npz"):
        if not (run / needed).is_file():
            raise DataError(f"{run}: no {needed} (pass the folder of a table1_comparison run)")
    record = json.loads((run / "results.json").read_text())
    with np.load(run / "predictions.npz") as data:
        arrays = dict(data)
    for path in table1_figures.from_arrays(run, record, arrays, figures=figures):
        print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(common.run_main(main))
