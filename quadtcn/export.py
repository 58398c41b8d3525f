"""A saved model as deployable artifacts: a serialized ``jax.export`` program (StableHLO) and ONNX.

Both artifacts are the predict function of one saved model for fixed shapes (batch B, past P,
future F), its variables baked in as constants:

    inputs   past_states [B, P, 12]   euler (rad), pos (m), body_rate (rad/s), vel (m/s) at t0-P+1 .. t0
             past_commands [B, P, 4]  motor commands at t0-P+1 .. t0, the vehicle's command unit
             future_commands [B, F, 4] commands at t0+1 .. t0+F (u_k drives state k-1 -> k)
    outputs  mean [B, F, 6]           predicted body_rate (rad/s), vel (m/s) at t0+1 .. t0+F
             std [B, F, 6]            spread over ensemble members (0 for one member)

``export.json`` next to them lists these names, shapes, dtypes and units. Reload the first with
``jax.export.deserialize(bytes).call(*arrays)``; run the second with onnxruntime. ONNX needs the
optional ``jax2onnx`` (``pip install quadtcn[export]``); models it cannot convert (the diffrax
rollouts of the physics-based models and hybrids) get the StableHLO artifact only, and the
result says why.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import fileio, saving
from .data import windowing
from .errors import ConfigError

JAX_FILE = "predict.jax_export"
ONNX_FILE = "predict.onnx"
META_FILE = "export.json"
INPUT_NAMES = ("past_states", "past_commands", "future_commands")
OUTPUT_NAMES = ("mean", "std")
UNITS = {
    "past_states": "euler rad (0:3), pos m (3:6), body_rate rad/s (6:9), vel m/s (9:12)",
    "past_commands": "motor commands, the vehicle's command unit",
    "future_commands": "motor commands, the vehicle's command unit",
    "mean": "body_rate rad/s (0:3), vel m/s (3:6)",
    "std": "body_rate rad/s (0:3), vel m/s (3:6), spread over ensemble members",
}
# Models whose ONNX file onnxruntime runs and matches (tested); each conversion is checked under
# onnxruntime, and a failure is recorded in the result and export.json.
ONNX_MODELS = ("hold", "physics", "physics_sysid", "end2end_tcn", "lstm_hybrid")
# The TCN hybrids are not attempted: jax2onnx 0.17.1 takes about half a minute for even a one-block
# hybrid (its time grows with the square of the rollout body) and writes a graph onnxruntime rejects
# (the stepped TCN inside the rollout loop), so trying would only make the user wait for no file.
NOT_ONNX = ("motor_hybrid", "accel_error_hybrid", "combined_hybrid")
NOT_ONNX_REASON = ("not attempted: jax2onnx's graph of a TCN hybrid (its stepped TCN inside the rollout loop) "
                   "is rejected by onnxruntime; use the jax_export artifact")


class ExportResult(NamedTuple):
    """What ``export`` wrote."""

    jax_path: Path
    onnx_path: Path | None  # None when the model could not be converted
    onnx_error: str | None  # one line: why not
    metadata: dict


def predict_function(predictor: saving.Predictor) -> Callable:
    """(past_states, past_commands, future_commands) -> (mean, std), the predictor's variables as constants."""
    model, variables = predictor.model, predictor.variables

    def predict(past_states, past_commands, future_commands):
        batch = windowing.make_batch(past_states, past_commands, future_commands)
        preds = jax.vmap(lambda v: model.apply(v, batch, train=False)[0])(variables)
        return jnp.mean(preds, axis=0), jnp.std(preds, axis=0)

    return predict


def shapes(batch: int, past: int, future: int) -> dict[str, tuple[int, ...]]:
    """Every input's and output's shape."""
    return {"past_states": (batch, past, 12), "past_commands": (batch, past, 4), "future_commands": (batch, future, 4),
            "mean": (batch, future, 6), "std": (batch, future, 6)}


def export(model_dir: str | os.PathLike, out_dir: str | os.PathLike, *, batch: int = 1, past: int | None = None,
           future: int | None = None, onnx: bool = True) -> ExportResult:
    """Write ``predict.jax_export``, ``predict.onnx`` (where convertible) and ``export.json`` to out_dir.

    past and future default to the model's trained P and F (model.json); End2End-TCN's head needs
    that F. Shapes are fixed: a caller with another batch size exports again.
    """
    predictor = saving.load(model_dir)
    meta = predictor.metadata
    past = int(past or meta.get("past_steps") or 0)
    future = int(future or meta.get("future_steps") or 0)
    if batch < 1 or past < 1 or future < 1:
        raise ConfigError(f"export: batch, past and future must be >= 1 (got {batch}, {past}, {future}; "
                          f"{model_dir} saves no P or F, pass them)")
    trained_future = meta.get("future_steps")
    if predictor.model.name == "end2end_tcn" and trained_future and future != int(trained_future):
        raise ConfigError(f"export: {model_dir} is an End2End-TCN trained for F={trained_future}; its head "
                          f"predicts exactly that horizon, got --future {future}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fn = predict_function(predictor)
    dims = shapes(batch, past, future)
    structs = [jax.ShapeDtypeStruct(dims[name], jnp.float32) for name in INPUT_NAMES]
    exported = jax.export.export(jax.jit(fn))(*structs)
    jax_path = out / JAX_FILE
    fileio.atomic_write(jax_path, lambda handle: handle.write(exported.serialize()))
    command_level = float(np.mean(predictor.norm["command_mean"])) if "command_mean" in predictor.norm else 0.0
    if not onnx:
        onnx_path, onnx_error = None, "not requested"
    elif predictor.model.name in NOT_ONNX:
        onnx_path, onnx_error = None, NOT_ONNX_REASON
    else:
        onnx_path, onnx_error = _to_onnx(fn, structs, out / ONNX_FILE, command_level)
    metadata = {
        "model_name": meta.get("model_name"), "model_dir": str(Path(model_dir).absolute()), "members": predictor.members,
        "batch": batch, "past_steps": past, "future_steps": future, "dt": meta.get("dt"),
        "inputs": [{"name": n, "shape": list(dims[n]), "dtype": "float32", "units": UNITS[n]} for n in INPUT_NAMES],
        "outputs": [{"name": n, "shape": list(dims[n]), "dtype": "float32", "units": UNITS[n]} for n in OUTPUT_NAMES],
        "jax_export": JAX_FILE, "onnx": ONNX_FILE if onnx_path else None, "onnx_error": onnx_error,
        "jax_version": jax.__version__,
    }
    fileio.write_json(out / META_FILE, metadata)
    return ExportResult(jax_path, onnx_path, onnx_error, metadata)


def _to_onnx(fn: Callable, structs, path: Path, command_level: float) -> tuple[Path | None, str | None]:
    """(path, None) when jax2onnx converted ``fn``, else (None, one line saying why)."""
    try:
        from jax2onnx import to_onnx
    except ImportError:
        return None, "jax2onnx is not installed (pip install quadtcn[export])"
    try:
        proto = to_onnx(inline_custom_calls(fn), list(structs), model_name="quadtcn_predict", input_names=list(INPUT_NAMES),
                        output_names=list(OUTPUT_NAMES))
    except Exception as error:  # the converter raises many types for unsupported primitives
        message = str(error).strip().splitlines()
        return None, f"jax2onnx: {type(error).__name__}: {message[0][:200] if message else ''}"
    fileio.atomic_write(path, lambda handle: handle.write(proto.SerializeToString()))
    problem = _check_onnx(fn, structs, path.parent, command_level)
    if problem is not None:
        path.unlink()
        return None, problem
    return path, None


def _check_onnx(fn: Callable, structs, out_dir: Path, command_level: float) -> str | None:
    """None when onnxruntime runs the file and matches JAX on a smooth test input, else why not
    (a converter can write graphs onnxruntime rejects, e.g. reshapes inside loops)."""
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return None  # cannot check here; the file stays
    steps = [np.linspace(0.0, 1.0, s.shape[1], dtype=np.float32)[None, :, None] for s in structs]
    args = [np.broadcast_to(0.1 * np.sin(3.0 * t + np.arange(s.shape[2])), s.shape).astype(np.float32)
            for t, s in zip(steps, structs)]
    args[1], args[2] = args[1] + command_level, args[2] + command_level  # commands near the training mean
    want = [np.asarray(x) for x in jax.jit(fn)(*args)]
    try:
        got = run_onnx(out_dir, *args)
    except Exception as error:  # onnxruntime raises its own Fail/InvalidGraph types
        return f"onnxruntime cannot run the converted graph ({type(error).__name__}: {str(error)[:160]})"
    worst = max(float(np.max(np.abs(g - w) / (1.0 + np.abs(w)))) for g, w in zip(got, want))
    if not worst <= 1e-4:
        return f"onnxruntime's outputs differ from JAX's by up to {worst:.3g} (relative)"
    return None


# Wrappers whose plain computation (the param named) is what an ONNX graph needs: quadtcn's TCN
# convolutions carry custom derivative and custom batching rules that jax2onnx does not read.
_WRAPPERS = {"custom_jvp_call": "call_jaxpr", "custom_vjp_call": "call_jaxpr", "custom_vmap_call": "call",
             "pjit": "jaxpr", "jit": "jaxpr", "closed_call": "call_jaxpr"}


def inline_custom_calls(fn: Callable) -> Callable:
    """``fn`` re-traced with its custom-derivative, custom-batching and nested-jit wrappers replaced
    by the computations they wrap, inside loop and conditional bodies too."""

    def inlined(*args):
        closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*args)
        outs = _evaluate(closed.jaxpr, closed.consts, jax.tree.leaves(args))
        return jax.tree.unflatten(jax.tree.structure(out_shape), outs)

    return inlined


def _evaluate(jaxpr, consts, args) -> list:
    env = {}

    def read(var):
        return var.val if isinstance(var, jax.extend.core.Literal) else env[var]

    env.update(zip(jaxpr.constvars, consts))
    env.update(zip(jaxpr.invars, args))
    for eqn in jaxpr.eqns:
        inputs = [read(v) for v in eqn.invars]
        key = _WRAPPERS.get(eqn.primitive.name)
        if key is not None and key in eqn.params:
            sub = eqn.params[key]
            outs = _evaluate(sub.jaxpr, sub.consts, inputs)
        else:
            params = {name: _inline_body(value) for name, value in eqn.params.items()}
            outs = eqn.primitive.bind(*inputs, **eqn.primitive.get_bind_params(params))
            outs = outs if eqn.primitive.multiple_results else [outs]
        env.update(zip(eqn.outvars, outs))
    return [read(v) for v in jaxpr.outvars]


def _inline_body(value):
    """A loop or conditional body (ClosedJaxpr, or a tuple of them) with its wrappers inlined; other params as given."""
    if isinstance(value, tuple) and value and all(isinstance(v, jax.extend.core.ClosedJaxpr) for v in value):
        return tuple(_inline_body(v) for v in value)
    if not isinstance(value, jax.extend.core.ClosedJaxpr):
        return value
    avals = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in value.in_avals]
    return jax.make_jaxpr(lambda *args: _evaluate(value.jaxpr, value.consts, args))(*avals)


def load_jax(out_dir: str | os.PathLike) -> Callable:
    """The exported predict function from ``out_dir`` (``jax.export.deserialize``): call it with
    numpy or jax arrays of the exported shapes, it returns (mean, std)."""
    exported = jax.export.deserialize(bytearray((Path(out_dir) / JAX_FILE).read_bytes()))
    return exported.call


def run_onnx(out_dir: str | os.PathLike, past_states, past_commands, future_commands) -> tuple[np.ndarray, np.ndarray]:
    """(mean, std) from the ONNX file in ``out_dir`` under onnxruntime (CPU)."""
    import onnxruntime

    session = onnxruntime.InferenceSession(str(Path(out_dir) / ONNX_FILE), providers=["CPUExecutionProvider"])
    feed = {name: np.asarray(value, np.float32) for name, value in
            zip(INPUT_NAMES, (past_states, past_commands, future_commands))}
    mean, std = session.run(list(OUTPUT_NAMES), feed)
    return mean, std
