"""Importing quadtcn must not start a JAX backend: users (and the multi-device tests) set device
options such as jax_num_cpu_devices after importing it."""

import subprocess
import sys

CODE = """
import jax
import quadtcn, quadtcn.models, quadtcn.models.frames, quadtcn.sim, quadtcn.train, quadtcn.cli
import experiments.table1_comparison, experiments.table3_ablation, experiments.floors
jax.config.update("jax_num_cpu_devices", 2)
assert len(jax.devices()) == 2, jax.devices()
"""


def test_import_leaves_the_backend_unstarted():
    result = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]


LIGHT = """
import sys
import quadtcn
from quadtcn import cli
heavy = [m for m in ("optax", "orbax", "orbax.checkpoint", "diffrax", "flax") if m in sys.modules]
assert not heavy, heavy
assert callable(quadtcn.load_flights) and quadtcn.WindowSpec(4, 2).future_steps == 2
"""


def test_import_quadtcn_is_light_and_the_front_door_resolves():
    result = subprocess.run([sys.executable, "-c", LIGHT], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
