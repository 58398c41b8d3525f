import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from quadtcn import physics
from quadtcn.errors import ConfigError, DivergenceError
from quadtcn.physics import hover_command
from quadtcn.vehicles import PELICAN

DT = 0.01


def random_states(rng, n):
    """[n, 12] moderate random states (angles within +-0.6 rad, rates within +-3 rad/s)."""
    states = rng.uniform(-1.0, 1.0, size=(n, 12))
    states[:, 0:3] *= 0.6
    states[:, 6:9] *= 3.0
    states[:, 9:12] *= 2.0
    return states


def test_rotation_matrix_matches_scipy_extrinsic_xyz():
    euler = np.random.default_rng(0).uniform(-3.0, 3.0, size=(16, 3)) * np.array([1.0, 0.5, 1.0])
    expected = Rotation.from_euler("xyz", euler).as_matrix()
    np.testing.assert_allclose(np.asarray(physics.rotation_matrix(jnp.asarray(euler, jnp.float32))), expected, atol=2e-6)


def test_euler_rates_match_finite_differences_of_rotations():
    # Body rates: R_dot = R [omega]_x, so R(eta + h eta_dot) ~ R(eta) expm(h [omega]_x).
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(8):
        euler = rng.uniform(-1.2, 1.2, size=3)
        omega = rng.uniform(-3.0, 3.0, size=3)
        with jax.enable_x64(True):
            eta_dot = np.asarray(physics.euler_rates(jnp.asarray(euler), jnp.asarray(omega)))
        r_plus = Rotation.from_euler("xyz", euler + h * eta_dot)
        r_minus = Rotation.from_euler("xyz", euler - h * eta_dot)
        body_rotation = r_minus.inv() * r_plus  # = expm(2 h [omega]_x) to second order
        np.testing.assert_allclose(body_rotation.as_rotvec() / (2 * h), omega, rtol=1e-5, atol=1e-6)


def test_body_rates_invert_euler_rates():
    rng = np.random.default_rng(7)
    euler = jnp.asarray(rng.uniform(-1.2, 1.2, size=(10, 3)), jnp.float32)
    omega = jnp.asarray(rng.uniform(-3.0, 3.0, size=(10, 3)), jnp.float32)
    back = physics.body_rates(euler, physics.euler_rates(euler, omega))
    np.testing.assert_allclose(np.asarray(back), np.asarray(omega), rtol=1e-5, atol=1e-5)


def test_mixer_is_invertible_and_torques_follow_geometry():
    params = physics.vehicle_params(PELICAN)
    mix = np.asarray(physics.mixer(params))
    assert np.linalg.matrix_rank(mix) == 4
    a = float(params["arm_length"]) / np.sqrt(2.0)
    # Rotor 1 sits at (+a, +a) (front left, z up): torque +a about x, -a about y (nose up).
    wrench = mix @ np.array([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(wrench, [1.0, a, -a, -float(params["cq_ct"])], rtol=1e-6)


def test_motor_thrusts_quadratic_clipped_and_hover_balances_gravity():
    params = physics.vehicle_params(PELICAN)
    u_hover = hover_command(params)
    assert 100.0 < u_hover < 130.0
    thrust = physics.motor_thrusts(params, jnp.full(4, u_hover))
    np.testing.assert_allclose(float(thrust.sum()), float(params["mass"] * params["g"]), rtol=1e-5)
    # Commands below 0 or above 200 saturate; thrust never goes negative.
    clipped = physics.motor_thrusts(params, jnp.array([-50.0, 0.0, 200.0, 500.0]))
    assert float(clipped[0]) == float(clipped[1]) >= 0.0
    assert float(clipped[2]) == float(clipped[3])


def test_hover_equilibrium_holds():
    params = physics.vehicle_params(PELICAN)
    commands = jnp.full((100, 4), hover_command(params), dtype=jnp.float32)
    start = jnp.zeros(12).at[3:6].set(jnp.array([1.0, -2.0, 3.0]))
    states = np.asarray(physics.rollout(params, start, commands, DT))
    assert states.shape == (100, 12)
    np.testing.assert_allclose(states, np.broadcast_to(np.asarray(start), states.shape), atol=2e-4)


def test_free_fall_matches_half_g_t_squared():
    params = physics.vehicle_params(PELICAN)
    params = dict(params, k_t=jnp.float32(0.0))
    for key in ("thrust_quad", "thrust_lin", "thrust_const"):
        params[key] = jnp.zeros(4)
    steps = 50
    states = np.asarray(physics.rollout(params, jnp.zeros(12), jnp.zeros((steps, 4)), DT))
    t = DT * np.arange(1, steps + 1)
    g = float(params["g"])
    np.testing.assert_allclose(states[:, 5], -0.5 * g * t**2, rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(states[:, 11], -g * t, rtol=1e-5)
    np.testing.assert_allclose(states[:, [3, 4, 9, 10]], 0.0, atol=1e-7)


def test_accel_error_adds_to_rate_and_velocity_derivatives():
    params = physics.vehicle_params(PELICAN)
    state = jnp.asarray(random_states(np.random.default_rng(2), 1)[0], jnp.float32)
    thrusts = jnp.array([3.0, 4.0, 4.5, 3.5])
    error = jnp.array([0.1, -0.2, 0.3, 1.0, -2.0, 0.5])
    diff = physics.state_derivative(state, thrusts, params, error) - physics.state_derivative(state, thrusts, params)
    np.testing.assert_allclose(np.asarray(diff[6:12]), np.asarray(error), rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(np.asarray(diff[0:6]), 0.0, atol=1e-6)


def test_step_with_accel_error_is_jit_vmap_and_grad_friendly():
    # The AccelError-Hybrid's use: a learned [B, 6] term, vmapped steps, gradients into the term.
    params = physics.vehicle_params(PELICAN)
    rng = np.random.default_rng(8)
    states = jnp.asarray(random_states(rng, 4), jnp.float32)
    thrusts = jnp.full((4, 4), 3.9)
    errors = jnp.asarray(rng.normal(0.0, 1.0, size=(4, 6)), jnp.float32)

    def loss(errors):
        nxt = jax.vmap(lambda s, th, e: physics.step(params, s, th, DT, accel_error=e))(states, thrusts, errors)
        return jnp.sum(nxt[:, 6:12])

    grad = jax.jit(jax.grad(loss))(errors)
    # d(next rate, vel)/d(accel error) is dt to first order.
    np.testing.assert_allclose(np.asarray(grad), DT, rtol=0.05)


@pytest.mark.usefixtures("production_compiles")  # checked as users compile it
@pytest.mark.parametrize("name,reference", [("heun", diffrax.Heun), ("midpoint", diffrax.Midpoint), ("ralston", diffrax.Ralston)])
def test_unrolled_solvers_match_diffrax(name, reference):
    params = physics.vehicle_params(PELICAN)
    state = jnp.asarray(random_states(np.random.default_rng(3), 1)[0], jnp.float32)
    args = (params, jnp.array([3.0, 4.0, 4.5, 3.5]), None)
    ours = physics.integrate_interval(physics.vector_field, state, args, 0.05, solver=name, substeps=5)
    theirs = diffrax.diffeqsolve(
        diffrax.ODETerm(physics.vector_field), reference(), 0.0, 0.05, 0.01, state, args=args
    ).ys[-1]
    np.testing.assert_allclose(np.asarray(ours), np.asarray(theirs), rtol=1e-5, atol=1e-6)


def test_rk4_converges_at_fourth_order():
    with jax.enable_x64(True):
        params = physics.vehicle_params(PELICAN, jnp.float64)
        state = jnp.asarray(random_states(np.random.default_rng(4), 1)[0])
        args = (params, jnp.array([3.0, 4.0, 4.5, 3.5]), None)
        solve = lambda n: np.asarray(physics.integrate_interval(physics.vector_field, state, args, 0.2, substeps=n))
        exact = solve(256)
        errors = [np.abs(solve(n) - exact).max() for n in (4, 8)]
    assert 12.0 < errors[0] / errors[1] < 20.0


def test_unknown_solver_and_bad_substeps_raise_config_error():
    params = physics.vehicle_params(PELICAN)
    with pytest.raises(ConfigError, match="allowed: euler.*rk4"):
        physics.step(params, jnp.zeros(12), jnp.ones(4), DT, solver="rk45")
    with pytest.raises(ConfigError, match="substeps"):
        physics.step(params, jnp.zeros(12), jnp.ones(4), DT, substeps=0)


@pytest.mark.usefixtures("production_compiles")  # checked as users compile it
def test_vmap_equals_loop():
    params = physics.vehicle_params(PELICAN)
    rng = np.random.default_rng(5)
    starts = jnp.asarray(random_states(rng, 3), jnp.float32)
    commands = jnp.asarray(hover_command(params) + rng.normal(0.0, 5.0, size=(3, 20, 4)), jnp.float32)
    batched = jax.jit(jax.vmap(lambda s, c: physics.rollout(params, s, c, DT)))(starts, commands)
    single_rollout = jax.jit(lambda s, c: physics.rollout(params, s, c, DT))
    for i in range(3):
        single = single_rollout(starts[i], commands[i])
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(single), rtol=1e-5, atol=1e-5)


def _float64_case(seed, steps):
    """(nominal float64 params, a random start state [12], commands [steps, 4] near hover); call
    inside ``jax.enable_x64(True)``."""
    params = physics.vehicle_params(PELICAN, jnp.float64)
    rng = np.random.default_rng(seed)
    start = jnp.asarray(random_states(rng, 1)[0])
    return params, start, jnp.asarray(hover_command(params) + rng.normal(0.0, 5.0, size=(steps, 4)))


def test_gradient_matches_finite_differences_float64():
    with jax.enable_x64(True):
        params, start, commands = _float64_case(6, 15)

        @jax.jit
        def loss(mass, inertia, start):
            p = dict(params, mass=mass, inertia=inertia)
            return jnp.sum(physics.rollout(p, start, commands, DT)[:, 6:12] ** 2)

        grads = jax.grad(loss, argnums=(0, 1, 2))(params["mass"], params["inertia"], start)
        eps = 1e-6

        def central(f, x, i=None):
            bump = eps if i is None else jnp.zeros_like(x).at[i].set(eps)
            return (f(x + bump) - f(x - bump)) / (2 * eps)

        fd_mass = central(lambda m: loss(m, params["inertia"], start), params["mass"])
        fd_inertia = [central(lambda j: loss(params["mass"], j, start), params["inertia"], i) for i in range(3)]
        fd_start = [central(lambda s: loss(params["mass"], params["inertia"], s), start, i) for i in (0, 1, 6, 7, 8, 11)]
        np.testing.assert_allclose(float(grads[0]), float(fd_mass), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(grads[1]), np.asarray(fd_inertia), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(grads[2])[[0, 1, 6, 7, 8, 11]], np.asarray(fd_start), rtol=1e-5, atol=1e-7)


@pytest.mark.heavy
def test_forward_and_reverse_jacobians_agree_and_hessians_exist():
    """MPC linearises the rollout in the commands: jacfwd == jacrev, and second derivatives run."""
    with jax.enable_x64(True):
        params, start, commands = _float64_case(8, 6)
        rates = lambda u: physics.rollout(params, start, u, DT)[:, 6:12]  # noqa: E731
        forward, reverse = jax.jit(jax.jacfwd(rates))(commands), jax.jit(jax.jacrev(rates))(commands)
        assert forward.shape == (6, 6, 6, 4) and np.abs(np.asarray(forward)).max() > 1e-6
        np.testing.assert_allclose(np.asarray(forward), np.asarray(reverse), rtol=1e-9, atol=1e-12)
        # causal: the state after step k does not depend on later commands
        np.testing.assert_array_equal(np.asarray(forward)[0, :, 1:], 0.0)
        cost = lambda u: jnp.sum(rates(u) ** 2)  # noqa: E731
        hessian = jax.jit(jax.hessian(cost))(commands)
        np.testing.assert_allclose(np.asarray(hessian).reshape(24, 24), np.asarray(hessian).reshape(24, 24).T, rtol=1e-8, atol=1e-12)
        eps = 1e-5
        bump = jnp.zeros_like(commands).at[2, 1].set(eps)
        grad = jax.jit(jax.grad(cost))
        fd = (grad(commands + bump) - grad(commands - bump)) / (2 * eps)
        np.testing.assert_allclose(np.asarray(hessian)[:, :, 2, 1], np.asarray(fd), rtol=1e-5, atol=1e-9)


def test_divergence_is_reported_with_window_and_step():
    states = np.zeros((4, 10, 12))
    assert physics.first_divergence(states) is None
    physics.check_finite_rollout(states, "physics")
    states[3, 1, 0] = np.inf
    states[2, 5, 7] = np.nan
    states[2, 8, 0] = np.nan
    assert physics.first_divergence(states) == (2, 5)
    with pytest.raises(DivergenceError, match=r"physics: rollout diverged at window 2, step 5 \(t0\+6\)"):
        physics.check_finite_rollout(states, "physics")


def test_real_rollout_divergence_is_caught():
    # Body rates so large that the gyroscopic term overflows float32: we say where, never NaN silently.
    params = physics.vehicle_params(PELICAN)
    start = jnp.zeros(12).at[6:9].set(jnp.array([1e18, -1e18, 1e18]))
    states = jax.vmap(lambda s: physics.rollout(params, s, jnp.full((30, 4), hover_command(params)), DT))(
        jnp.stack([jnp.zeros(12), start])
    )
    found = physics.first_divergence(np.asarray(states))
    assert found is not None and found[0] == 1
    with pytest.raises(DivergenceError, match=f"window 1, step {found[1]} "):
        physics.check_finite_rollout(states, "physics")
