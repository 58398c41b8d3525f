"""A trained model on disk: one directory with ``model.json`` and the stacked variables (orbax).

    save("runs/e2e", fit_result, split=split)
    predictor = load("runs/e2e")
    mean, std = predictor.predict_with_spread(windows.gather(test_windows, idx))   # [B, F, 6] SI

The directory is written next to its final place (``<name>.tmp-<pid>``) and renamed into place
when complete, so a crash never leaves a half-written model; orbax writes the variables itself
through its own temporary directory and rename. ``model.json`` (format version 2) records the
sha256 of every file under ``variables/``; ``load`` checks them, so a damaged or missing file is
a one-line DataError naming it. Saving needs no training code: this module imports
``quadtcn.fitting``, not ``quadtcn.train``.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from . import fileio
from .errors import ConfigError, DataError
from .fitting import FitResult
from .predictor import FORMAT, FORMAT_VERSION, Predictor, metadata_of
from .models.base import Model

MODEL_FILE = "model.json"
VARIABLES_DIR = "variables"
_REQUIRED = ("model_name", "config", "variables", "norm")


def _parts(fit_result_or_parts: FitResult | dict[str, Any]) -> dict[str, Any]:
    """A FitResult, or a dict with model_name, config, variables (stacked), norm and optionally
    train_config, seeds, window {"past_steps", "future_steps", "dt"}, best_epoch, history."""
    if isinstance(fit_result_or_parts, FitResult):
        return fit_result_or_parts._asdict()
    if isinstance(fit_result_or_parts, dict):
        missing = [key for key in _REQUIRED if key not in fit_result_or_parts]
        if missing:
            raise ConfigError(f"save: parts lack {', '.join(missing)} (need {', '.join(_REQUIRED)})")
        return dict(fit_result_or_parts)
    raise ConfigError(f"save: expected a FitResult or a dict of parts, got {type(fit_result_or_parts).__name__}")


def save(directory: str | os.PathLike, fit_result_or_parts: FitResult | dict[str, Any], *, split: Any = None,
         extra: dict | None = None, overwrite: bool = False) -> Path:
    """Write a trained model (``model.json`` + ``variables/``) to ``directory``; returns its path.

    Args:
        directory: the model directory to create.
        fit_result_or_parts: a FitResult, or a dict (see ``_parts``).
        split: the flights of each part (``windows.Split`` or dict of name lists), recorded by name.
        extra: any JSON-ready dict to keep alongside (e.g. test metrics).
        overwrite: replace an existing directory; otherwise an existing one is a ConfigError.

    In a multi-process run every process may call it; process 0 writes, the others return.
    """
    parts = _parts(fit_result_or_parts)
    final = Path(directory).absolute()
    if jax.process_index() != 0:
        return final
    if final.exists() and not overwrite:
        raise ConfigError(f"save: {final} already exists (pass overwrite=True to replace it)")
    final.parent.mkdir(parents=True, exist_ok=True)
    tmp = final.with_name(f"{final.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        checkpointer = _primary_checkpointer()
        checkpointer.save(tmp / VARIABLES_DIR, jax.tree.map(np.asarray, parts["variables"]))
        checkpointer.wait_until_finished()
        checkpointer.close()
        checksums = fileio.tree_checksums(tmp, exclude=(MODEL_FILE,))
        fileio.write_json(tmp / MODEL_FILE, metadata_of(parts, split, extra, checksums))
        if final.exists():
            old = final.with_name(f"{final.name}.old-{os.getpid()}")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old)
        else:
            os.replace(tmp, final)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return final


def _primary_checkpointer() -> ocp.StandardCheckpointer:
    """An orbax checkpointer that process 0 can use alone, without waiting for the others."""
    if jax.process_count() == 1:
        return ocp.StandardCheckpointer()
    only_primary = ocp.options.MultiprocessingOptions(primary_host=0, active_processes={0})
    return ocp.StandardCheckpointer(multiprocessing_options=only_primary)


def model_dir(path: str | os.PathLike) -> Path:
    """``path`` itself, or where it is a run's workdir (``workflows.train_and_evaluate``: model/,
    checkpoints/, evaluation.json) the saved model in its model/."""
    path = Path(path)
    if not (path / MODEL_FILE).is_file() and (path / "model" / MODEL_FILE).is_file():
        return path / "model"
    return path


def read_metadata(path: str | os.PathLike) -> dict[str, Any]:
    """The parsed ``model.json`` of a saved model directory or a run's workdir (``model_dir``;
    DataError if missing or foreign)."""
    path = model_dir(path)
    file = path / MODEL_FILE
    try:
        metadata = json.loads(file.read_text())
    except FileNotFoundError:
        raise DataError(f"load: {file} not found (is {path} a saved quadtcn model?)") from None
    except json.JSONDecodeError as error:
        raise DataError(f"load: {file} is not valid JSON (line {error.lineno}: {error.msg})") from None
    if metadata.get("format") != FORMAT:
        raise DataError(f"load: {file} is not a quadtcn model file (format {metadata.get('format')!r})")
    version = metadata.get("format_version", 0)
    if version > FORMAT_VERSION:
        raise DataError(f"load: {file} has format_version {version}; this quadtcn reads up to {FORMAT_VERSION}")
    if version < FORMAT_VERSION:
        raise DataError(f"load: {file} has format_version {version}, older than this quadtcn's {FORMAT_VERSION} "
                        "(no checksums); retrain it with the same command (quadtcn train or the experiment) to save it again")
    return metadata


def check_files(path: str | os.PathLike, metadata: dict[str, Any]) -> None:
    """DataError naming the first file of ``metadata["checksums"]`` under ``path`` that is missing
    or whose sha256 differs (the model directory is damaged)."""
    path = Path(path)
    expected = metadata.get("checksums")
    if not isinstance(expected, dict) or not expected:
        raise DataError(f"load: {path / MODEL_FILE} records no checksums of {path / VARIABLES_DIR}; "
                        "retrain or restore the model")
    for name in fileio.damaged_files(path, expected):
        if not (path / name).is_file():
            raise DataError(f"load: {path / name}: missing, the model is incomplete; retrain or restore it")
        raise DataError(f"load: {path / name}: checksum mismatch, the file is damaged; retrain or restore it")


def _abstract_variables(path: Path) -> Any:
    """Shapes and dtypes of the saved variables, placed on this process's default device."""
    tree = ocp.StandardCheckpointer().metadata(path).item_metadata.tree
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype, sharding=sharding), tree)


def load(path: str | os.PathLike, *, model: Model | None = None) -> Predictor:
    """Load a directory written by ``save``, or the one in a run's workdir (``model_dir``).

    ``model`` overrides the model rebuilt from ``model.json`` (needed for models that are not in
    the ``quadtcn.models`` registry).
    """
    path = model_dir(path).absolute()
    metadata = read_metadata(path)
    if model is None:
        from . import models as models_lib

        name = metadata["model_name"]
        model = models_lib.build(name, models_lib.config_from_dict(name, metadata["config"], complete=True))
    variables_path = path / VARIABLES_DIR
    if not variables_path.is_dir():
        raise DataError(f"load: {variables_path} not found")
    check_files(path, metadata)
    checkpointer = ocp.StandardCheckpointer()
    try:
        variables = checkpointer.restore(variables_path, _abstract_variables(variables_path))
    except Exception as error:  # orbax raises many types for truncated or corrupted files
        raise DataError(f"load: {variables_path} is damaged or incomplete and cannot be read "
                        f"({type(error).__name__}: {str(error).splitlines()[0][:160] if str(error) else ''})") from None
    finally:
        checkpointer.close()
    return Predictor(model, variables, metadata)
