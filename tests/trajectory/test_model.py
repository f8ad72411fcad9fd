"""The linear model (9)-(12), its ZOH discretization (13) and the thrust extension (6)/(16)."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.signal import cont2discrete

from tacflight.params import TrajectoryParams, load_config
from tacflight.trajectory.model import (
    LinearModel,
    is_controllable,
    is_hurwitz,
    thrust_extension,
    zoh,
)


def _poles_params(p_r: float, p_psi: float) -> TrajectoryParams:
    """Params with four poles at -p_r on every axis and two at -p_psi for yaw."""
    gains = [p_r**4, 4 * p_r**3, 6 * p_r**2, 4 * p_r]
    eye = np.eye(3).ravel()
    kw = {f"a_r{i}": tuple(-g * eye) for i, g in enumerate(gains)}
    return TrajectoryParams(a_psi0=-p_psi**2, a_psi1=-2 * p_psi, **kw)


def test_model_blocks_have_the_shape_of_10_to_12() -> None:
    model = LinearModel.from_params(TrajectoryParams())
    a, b = model.a_cont, model.b_cont
    assert a.shape == (14, 14) and b.shape == (14, 4)
    np.testing.assert_array_equal(a[0:9, 3:12], np.eye(9))  # chain of integrators
    assert np.all(b[:9] == 0) and np.all(b[12] == 0)  # input enters at r⁽⁴⁾ and ψ̈ only
    assert a[12, 13] == 1.0
    assert is_hurwitz(a[:12, :12]) and is_hurwitz(a[12:, 12:])
    assert is_controllable(a[:12, :12], b[:12]) and is_controllable(a[12:, 12:], b[12:])


@given(st.floats(0.2, 4.0), st.floats(0.2, 4.0), st.floats(0.01, 0.5))
def test_zoh_matches_scipy_cont2discrete(p_r: float, p_psi: float, dt: float) -> None:
    model = LinearModel.from_params(_poles_params(p_r, p_psi))
    a_d, b_d = zoh(model.a_cont, model.b_cont, dt)
    ref = cont2discrete((model.a_cont, model.b_cont, np.eye(14), np.zeros((14, 4))), dt,
                        method="zoh")
    np.testing.assert_allclose(a_d, ref[0], rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(b_d, ref[1], rtol=1e-9, atol=1e-11)


def test_zoh_matches_simulation_of_the_continuous_model() -> None:
    params = TrajectoryParams()
    model = LinearModel.from_params(params)
    disc = model.discretize(params.dt_s)
    rng = np.random.default_rng(3)
    chi0 = rng.normal(size=14)
    lam = rng.normal(size=(12, 4)) * 3.0
    states = disc.simulate(chi0, lam)
    chi = chi0.copy()
    for j, u in enumerate(lam):
        sol = solve_ivp(lambda _t, x, u=u: model.a_cont @ x + model.b_cont @ u,
                        (0.0, params.dt_s), chi, rtol=1e-11, atol=1e-12)
        chi = sol.y[:, -1]
        np.testing.assert_allclose(states[j + 1], chi, rtol=1e-7, atol=1e-9)


def test_lifted_response_is_the_step_by_step_simulation() -> None:
    params = TrajectoryParams()
    disc = LinearModel.from_params(params).discretize(params.dt_s)
    rng = np.random.default_rng(7)
    n = 17
    chi0 = rng.normal(size=14)
    lam = rng.normal(size=(n, 4)) * 3.0
    phi, gamma = disc.lifted(n)
    assert phi.shape == ((n + 1) * 14, 14) and gamma.shape == ((n + 1) * 14, 4 * n)
    lifted = (phi @ chi0 + gamma @ lam.ravel()).reshape(n + 1, 14)
    np.testing.assert_allclose(lifted, disc.simulate(chi0, lam), rtol=1e-12, atol=1e-12)
    # causal: an input acts on the states after it only
    np.testing.assert_array_equal(gamma.reshape(n + 1, 14, n, 4)[3, :, 3:, :], 0.0)
    with pytest.raises(ValueError, match="n_steps"):
        disc.lifted(0)


def test_intra_step_propagation_is_exact() -> None:
    params = TrajectoryParams()
    model = LinearModel.from_params(params)
    chi0 = np.arange(14, dtype=float) / 10
    lam = np.array([1.0, -2.0, 0.5, 0.3])
    inside = model.propagate(chi0, lam, np.array([0.0, 0.04, params.dt_s]))
    np.testing.assert_allclose(inside[0], chi0)
    np.testing.assert_allclose(inside[-1], model.discretize(params.dt_s).simulate(chi0, lam)[1])


def test_snap_and_input_are_inverse() -> None:
    model = LinearModel.from_params(TrajectoryParams())
    rng = np.random.default_rng(1)
    chi = rng.normal(size=(5, 14))
    lam = rng.normal(size=(5, 4))
    snap, yaw_acc = model.highest_derivatives(chi, lam)
    np.testing.assert_allclose(model.input_for(chi, snap, yaw_acc), lam, atol=1e-12)
    # r⁽⁴⁾ is the derivative of the jerk in (9), ψ̈ that of ψ̇.
    deriv = chi @ model.a_cont.T + lam @ model.b_cont.T
    np.testing.assert_allclose(deriv[:, 9:12], snap)
    np.testing.assert_allclose(deriv[:, 13], yaw_acc)


@given(st.floats(0.01, 2.0), st.floats(-5, 5), st.floats(-5, 5), st.floats(-20, 20))
def test_thrust_extension_16_is_the_exact_zoh_of_6(dt: float, u0: float, du0: float,
                                                    eta: float) -> None:
    a_d, b_d = thrust_extension(dt)
    np.testing.assert_array_equal(a_d, [[1.0, dt], [0.0, 1.0]])  # not the printed [[1, 1], ...]
    exact = np.array([u0 + du0 * dt + 0.5 * eta * dt * dt, du0 + eta * dt])
    np.testing.assert_allclose(a_d @ [u0, du0] + b_d * eta, exact, rtol=1e-12, atol=1e-12)
    a_ref, b_ref = zoh(np.array([[0.0, 1.0], [0.0, 0.0]]), np.array([[0.0], [1.0]]), dt)
    np.testing.assert_allclose(a_d, a_ref, atol=1e-12)
    np.testing.assert_allclose(b_d, b_ref[:, 0], atol=1e-12)


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"a_r0": (1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0)}, "a_r0..a_r3"),  # not Hurwitz
        ({"a_psi0": 1.0}, "a_psi0"),
        ({"b_r": (1.0, 0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 0)}, "b_r"),  # z not actuated
        ({"b_psi": (0.0, 0.0, 0.0, 0.0)}, "b_psi"),
        ({"b_r": (1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0), "b_psi": (1.0, 0, 0, 0)}, "b_r"),
        ({"weight_lambda": (0.0,) * 16}, "weight_lambda"),
        ({"weight_r": (1.0, 2.0, 0, 0, 1.0, 0, 0, 0, 1.0)}, "weight_r"),  # not symmetric
        ({"a_r1": (1.0, 2.0)}, "a_r1"),
        ({"open_final_accel_m_s2": 10.0}, "open_final_accel_m_s2"),
        ({"open_distance_m": 0.5}, "open_distance_m"),
        ({"corridor_directions": 8}, "corridor_directions"),
    ],
)
def test_bad_model_or_weights_fail_at_load_naming_the_field(change: dict, field: str) -> None:
    with pytest.raises(ValueError, match=f"trajectory.{field.split(',')[0]}"):
        dataclasses.replace(TrajectoryParams(), **change)


def test_presets_load() -> None:
    tactical = load_config("trajectory/tactical")
    reckless = load_config("trajectory/reckless")
    assert tactical.trajectory.coast_blend < 1.0
    assert reckless.trajectory.coast_blend == 1.0
    assert tactical.vehicle == reckless.vehicle == load_config("vehicle/default").vehicle


def test_zoh_at_is_zoh_and_is_cached() -> None:
    from tacflight.trajectory.model import ZOH_CACHE_SIZE, zoh

    model = LinearModel.from_params(load_config("tactical-greedy").trajectory)
    a, b = model.zoh_at(0.037)
    a_ref, b_ref = zoh(model.a_cont, model.b_cont, 0.037)
    np.testing.assert_array_equal(a, a_ref)
    np.testing.assert_array_equal(b, b_ref)
    assert model.zoh_at(0.037)[0] is a  # the second call is a cache hit
    assert not a.flags.writeable
    for k in range(ZOH_CACHE_SIZE + 5):  # the cache starts over instead of growing
        model.zoh_at(1e-3 * k)
    assert len(model._zoh_cache) <= ZOH_CACHE_SIZE
