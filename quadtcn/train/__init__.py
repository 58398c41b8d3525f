"""One training loop for every model: K ensemble members trained at once, vmapped over seeds.

    result = fit("end2end_tcn", None, FitData(train, val, norm), TrainConfig(epochs=5), seeds=[0, 1, 2])

Three rooms, each readable top to bottom:
    step.py        the loss, the optimiser (optax.adamw) and the compiled K-member steps:
                   ``train_step`` / ``eval_step`` build jit(vmap(...)) over the member axis, all
                   members on the same batch; ``step_program`` hands the step to benchmarks.
    loop.py        ``fit``: epochs of the step in ``TrainConfig.seed``'s data order, validation,
                   each member's best-on-validation variables, early stopping, progress.
    checkpoint.py  orbax checkpoints with sha256 checksums, resume (passing over a damaged
                   checkpoint, named in ``FitResult.notes``), the run lock, SIGINT/SIGTERM
                   deferred to a step boundary.
The records ``TrainConfig``, ``FitData`` and ``FitResult`` live in ``quadtcn.fitting`` (free of
optax and orbax, so ``quadtcn.saving`` does not load this package); they are re-exported here.
"""

from ..fitting import HORIZON_WEIGHTINGS, LOSSES, SCHEDULES, FitData, FitResult, TrainConfig
from ..fileio import to_jsonable
from ..fileio import write_json as write_json_atomic
from .checkpoint import CHECKPOINT_DIR, CHECKSUM_FILE, LOCK_FILE, RUN_FILE
from .loop import fit
from .step import StepProgram, eval_step, loss_weights, make_optimizer, make_schedule, per_window_loss, step_program, train_step

__all__ = [
    "CHECKPOINT_DIR", "CHECKSUM_FILE", "HORIZON_WEIGHTINGS", "LOCK_FILE", "LOSSES", "RUN_FILE", "SCHEDULES",
    "FitData", "FitResult", "StepProgram", "TrainConfig", "eval_step", "fit", "loss_weights", "make_optimizer",
    "make_schedule", "per_window_loss", "step_program", "to_jsonable", "train_step", "write_json_atomic",
]
