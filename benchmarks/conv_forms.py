"""One causal dilated convolution of End2End-TCN in several formulations, against the matmul rate.

    python -m benchmarks.conv_forms [--quick] [--json PATH] [--width 28] [--kernel 5] [--dilation 8]

The TCN's time is its convolutions (channels-last ``[batch, steps, c]``, a ``[k, c, c]`` kernel). At
each shape below, one convolution is timed in every formulation that computes the same output:

    nwc      ``lax.conv_general_dilated``, channels last (what ``quadtcn.conv`` uses)
    ncw      the same, channels first (inputs transposed outside the timed call)
    im2col   the k dilated taps concatenated on the channel axis, one ``[B*T, k*c] @ [k*c, c]`` GEMM
    taps     a sum of k ``[B*T, c] @ [c, c]`` GEMMs, one per tap

Shapes (P = 64, F = 90): ``mpc`` is MPPI's shared-past extension (K = 256 candidates x F new
positions after the (k-1)*d positions of history), ``batch256`` and ``batch1`` forward_rate's full
windows (left padding). GFLOP/s is 2 * B * T * k * c^2 per call; ``fraction_of_matmul`` divides it
by a float32 2048^3 matmul timed in the same run. XLA's CPU flags are read from $XLA_FLAGS when
the process starts: run once per setting (``xla_flags`` is recorded).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

if __package__ in (None, ""):  # run as a script: make the repository root importable
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks import common  # noqa: E402

FORMS = ("nwc", "ncw", "im2col", "taps")


def shapes(past: int, future: int) -> dict[str, tuple[int, int, bool]]:
    """name -> (batch, output positions, left-padded)."""
    return {"mpc": (256, future, False), "batch256": (256, past + future, True), "batch1": (1, past + future, True)}


def form(name: str, kernel_size: int, dilation: int, padded: bool):
    """(fn(x, kernel) -> [B, T, c], how to lay out x and kernel for it) of one formulation."""
    pad = (kernel_size - 1) * dilation if padded else 0

    def conv(layout):
        spec = ("NWC", "WIO", "NWC") if layout == "nwc" else ("NCW", "OIW", "NCW")
        return lambda x, w: jax.lax.conv_general_dilated(x, w, (1,), [(pad, 0)], rhs_dilation=(dilation,),
                                                         dimension_numbers=spec)

    def taps_of(x):
        x = jnp.pad(x, ((0, 0), (pad, 0), (0, 0)))
        steps = x.shape[1] - (kernel_size - 1) * dilation
        return [x[:, j * dilation:j * dilation + steps] for j in range(kernel_size)]

    if name in ("nwc", "ncw"):
        layout = (lambda x, w: (x, w)) if name == "nwc" else (lambda x, w: (jnp.swapaxes(x, 1, 2), jnp.transpose(w, (2, 1, 0))))
        return conv(name), layout
    if name == "im2col":
        return (lambda x, w: jnp.concatenate(taps_of(x), axis=-1) @ w.reshape(-1, w.shape[-1])), (lambda x, w: (x, w))
    return (lambda x, w: sum(t @ w[j] for j, t in enumerate(taps_of(x)))), (lambda x, w: (x, w))


def measure(shape: str, batch: int, steps: int, padded: bool, width: int, kernel_size: int, dilation: int,
            matmul: float, call_seconds: float) -> list[dict]:
    """Rows of every form at one shape; the forms' outputs are checked equal to nwc's."""
    rng = np.random.default_rng(0)
    history = 0 if padded else (kernel_size - 1) * dilation
    x = jnp.asarray(rng.normal(size=(batch, steps + history, width)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(kernel_size, width, width)) / np.sqrt(kernel_size * width), jnp.float32)
    flops = 2.0 * batch * steps * kernel_size * width * width
    rows, reference = [], None
    for name in FORMS:
        fn, layout = form(name, kernel_size, dilation, padded)
        args = layout(x, w)
        compiled = jax.jit(fn).lower(*args).compile()
        out = np.asarray(compiled(*args))
        out = np.swapaxes(out, 1, 2) if name == "ncw" else out
        reference = out if reference is None else reference
        np.testing.assert_allclose(out, reference, rtol=1e-3, atol=1e-3 * float(np.abs(reference).max()))
        seconds = common.median(common.time_within(lambda: compiled(*args), min_calls=10, max_calls=2000,
                                                   seconds=call_seconds, warmup=3))
        rows.append({"shape": shape, "form": name, "batch": batch, "steps": steps, "ms": 1e3 * seconds,
                     "gflops": flops / seconds / 1e9, "fraction_of_matmul": flops / seconds / 1e9 / matmul})
    return rows


def run(*, quick: bool = False, width: int = 28, kernel_size: int = 5, dilation: int = 8,
        past: int = common.PAST_STEPS, future: int = common.FUTURE_STEPS, matmul_n: int = 2048) -> dict:
    out = common.window_header(past, future, quick)
    out.update(width=width, kernel_size=kernel_size, dilation=dilation, xla_flags=os.environ.get("XLA_FLAGS", ""))
    out["matmul_gflops"] = common.matmul_gflops(matmul_n)
    out["rows"] = []
    for shape, (batch, steps, padded) in shapes(past, future).items():
        out["rows"] += measure(shape, batch, steps, padded, width, kernel_size, dilation, out["matmul_gflops"],
                               0.5 if quick else 2.0)
    return out


COLUMNS = [("shape", "shape", "s"), ("form", "form", "s"), ("batch", "B", "d"), ("steps", "T", "d"),
           ("ms", "ms", ".3f"), ("gflops", "GFLOP/s", ".1f"), ("fraction_of_matmul", "of matmul", ".2f")]


def report(out: dict) -> str:
    flags = out.get("xla_flags") or "(none)"
    lines = [common.title(out), f"width {out['width']}, kernel {out['kernel_size']}, dilation {out['dilation']}; "
             f"float32 matmul {out['matmul_gflops']:.1f} GFLOP/s; XLA_FLAGS {flags}", "",
             common.markdown_table(out["rows"], COLUMNS)]
    return "\n".join(lines)


def main(argv=None) -> dict:
    parser = common.parser(__doc__, "time each form for 0.5 s instead of 2 s")
    parser.add_argument("--width", type=int, default=28, help="channels in and out (the quick End2End-TCN: 28)")
    parser.add_argument("--kernel", type=int, default=5)
    parser.add_argument("--dilation", type=int, default=8)
    parser.add_argument("--matmul-n", type=int, default=2048, help="side of the reference matmul")
    args = parser.parse_args(argv)
    out = run(quick=args.quick, width=args.width, kernel_size=args.kernel, dilation=args.dilation, past=args.past,
              future=args.future, matmul_n=args.matmul_n)
    return common.finish(out, report, "conv_forms", argv, args.json)


if __name__ == "__main__":
    main(sys.argv[1:])
