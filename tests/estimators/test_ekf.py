"""The EKF on the virtual bike through real frames (MuJoCo, the drivers, filterpy)."""

from __future__ import annotations

import math
from dataclasses import fields, replace

import numpy as np
import pytest

from drivers.odrive.axis import DEFAULT_AXES
from estimators import EkfEstimator
from estimators.ekf.filter import EkfOptions
from estimators.ekf.process_model import BIAS as BIAS_SLICE
from sim_bridge.bike.fault_flags import with_fault_flags
from sim_bridge.bike.imu_noise import NoiseTable
from sim_bridge.bike.virtual_bike import BikeIoOptions
from sim_bridge.experiments.scenarios import run_scenario, scenario_config
from sttw_stack.app.config import ConfigError, table_from_mapping
from sttw_stack.app.run import build_run, run
from sttw_stack.core import sensor_noise as sn
from sttw_stack.core.msgs import ImuSample, SensorFrame
from sttw_stack.telemetry import Topics

RMS_FIELDS = ("roll_rad", "roll_rate_rad_s", "yaw_rate_rad_s", "front_wheel_rad_s", "rear_wheel_rad_s")


def rms_errors(sink, t0_s: float = 0.5) -> dict[str, float]:
    """RMS of valid estimates minus the truth interpolated at each estimate's time (after ``t0_s``)."""
    truths = sink.messages(Topics.TRUTH)
    estimates = [e for e in sink.messages(Topics.ESTIMATE) if e.valid and e.t_ns >= t0_s * 1e9]
    t_truth = np.array([t.t_ns for t in truths], dtype=float)
    t_est = np.array([e.t_ns for e in estimates], dtype=float)
    out = {}
    for name in RMS_FIELDS:
        truth = np.interp(t_est, t_truth, [getattr(t, name) for t in truths])
        out[name] = float(np.sqrt(np.mean((np.array([getattr(e, name) for e in estimates]) - truth) ** 2)))
    return out


#: The steady drift the accuracy and consistency tests run (s): two ATTITUDE-error correlation times.
STEADY_RUN_S = 20.0


@pytest.fixture(scope="module")
def steady_runs():
    kwargs = dict(io="frames", duration_s=STEADY_RUN_S, seed=0)
    return run_scenario("steady-drift", estimator="ekf", **kwargs), run_scenario(
        "steady-drift", estimator="sensors", **kwargs
    )


@pytest.mark.slow
def test_the_drift_holds_on_the_ekf(steady_runs):
    summary = steady_runs[0].summary
    assert summary["survived"] and summary["estimator"] == "ekf", summary["stop_reason"]
    steady = summary["steady_state"]
    assert abs(steady["yaw_rate_rad_s"] - 1.5) <= 0.03, steady
    assert abs(math.degrees(steady["steer_rad"]) + 15.0) <= 1.5, steady
    errors = summary["estimator_errors"]
    # the targets through frames with the bike's sensor noise
    assert errors["roll_rms_deg"] <= 0.5 and errors["yaw_rate_rms_pct"] <= 2.0, errors
    assert errors["front_wheel_rms_pct"] <= 2.0 and errors["rear_wheel_rms_pct"] <= 2.0, errors


def _errors(outcome) -> dict[str, float]:
    """The run summary's ``estimator_errors`` and the roll rate's RMS (rad/s, not in the summary)."""
    return {
        **outcome.summary["estimator_errors"],
        "roll_rate_rad_s": rms_errors(outcome.sink)["roll_rate_rad_s"],
    }


@pytest.mark.slow
def test_the_ekf_beats_the_sensors_where_it_has_more_than_one_sensor(steady_runs):
    """EKF against sensor-direct, one frames run each, the same seed, the bike's sensor noise
    (docs/ekf.md, "Measured"). Roll: ATTITUDE's white noise averaged out and part of its wander
    seen through the model; front wheel: its encoder's PLL noise smoothed by the model.
    Steer and rear wheel: the encoder is all the filter knows at 10 ms (the servo model's
    error over a sample period is ~100x the encoder's noise), so the EKF can only match it:
    within 0.1 % of the sensor's RMS (measured +0.00 % and +0.05 %)."""
    ekf, sensors = (_errors(o) for o in steady_runs)
    for key in ("roll_rms_deg", "front_wheel_rms_pct"):
        assert ekf[key] < sensors[key], (key, ekf, sensors)
    for key in ("steer_rms_deg", "rear_wheel_rms_pct"):
        assert ekf[key] <= 1.001 * sensors[key], (key, ekf, sensors)


@pytest.mark.slow
def test_the_ekf_beats_the_sensors_on_the_rates(steady_runs):
    """The issue's "beats sensor-direct on every state", for the roll and yaw rates. Measured
    (20 s, frames, seed 0): roll rate 2.9e-3 against 3.8e-3 rad/s RMS, yaw rate 0.10 % against
    0.175 %. Before ATTITUDE's pitch error was a state (e_pitch) the roll rate lost (5.0e-3): its
    pitch wander (+2.6e-3 rad over the run) went through the gyro model into the roll rate as a
    +3.8e-3 rad/s bias (docs/ekf.md, "The rates")."""
    ekf, sensors = (_errors(o) for o in steady_runs)
    assert (
        ekf["roll_rate_rad_s"] < sensors["roll_rate_rad_s"]
        and ekf["yaw_rate_rms_pct"] < sensors["yaw_rate_rms_pct"]
    ), (ekf, sensors)


def _normalised_errors(sink) -> tuple[np.ndarray, np.ndarray]:
    """(e_i / sigma_i per estimate and state, NEES per estimate) of the 5 reported states, after 0.5 s."""
    names = ("steer_rad", "roll_rad", "roll_rate_rad_s", "yaw_rate_rad_s", "front_wheel_rad_s")
    truths = sink.messages(Topics.TRUTH)
    times = np.array([t.t_ns for t in truths], dtype=np.int64)
    estimates = [e for e in sink.messages(Topics.ESTIMATE) if e.valid and e.t_ns >= 0.5e9]
    # each valid estimate with the latest truth at or before its time, as the summary matches them
    index = np.searchsorted(times, [e.t_ns for e in estimates], side="right") - 1
    pairs = [(e, truths[i]) for e, i in zip(estimates, index) if i >= 0]
    E = np.array([[getattr(e, n) - getattr(t, n) for n in names] for e, t in pairs])
    P = np.array([np.reshape(e.covariance, (5, 5)) for e, _ in pairs])
    return E / np.sqrt(np.einsum("kii->ki", P)), np.einsum(
        "ki,ki->k", E, np.linalg.solve(P, E[..., None])[..., 0]
    )


@pytest.mark.slow
def test_the_ekf_is_consistent(steady_runs):
    """The EKF issue's consistency criterion: the NEES of the 5 reported states within its 95 %
    chi-square bounds (5 dof, 0.831..12.83) at least 80 % of the time on the steady drift (a
    consistent filter: 95 %; 80 % leaves room for the model error's correlation in time).
    Measured (20 s, seed 0): 81.1 % within with the merged MPC input-change term and fork
    geometry and command_noise_floor 2 % (77.4 % with 5 %); on branch ekf2 84.0 % within, NEES mean
    2.49 (15.9 % below, 0.1 % above); mean (e/sigma)^2 steer 0.99, roll 0.39, roll and yaw rate 0.18 / 0.15,
       front wheel
    0.81. With e_pitch and a constant rates' density it was 73.5 %: the rates' process noise
    follows the command period (docs/ekf.md, "The rates")."""
    _, nees = _normalised_errors(steady_runs[0].sink)
    assert len(nees) > 900
    assert np.mean((nees >= 0.831) & (nees <= 12.83)) >= 0.8, (np.mean(nees), np.median(nees))


@pytest.mark.slow
def test_no_reported_state_is_overconfident(steady_runs):
    """Per state, the mean of (error / sigma)^2 at most 3 (1 when consistent; measured: steer
    0.99, roll 0.39, rates 0.18 / 0.15, front wheel 0.81, i.e. conservative: docs/ekf.md), and the
    NEES above its upper bound at most 5 % of the time (nominal 2.5 %; measured 0.1 %)."""
    z, nees = _normalised_errors(steady_runs[0].sink)
    assert np.all(np.mean(z**2, axis=0) <= 3.0), np.mean(z**2, axis=0)
    assert np.mean(nees > 12.83) <= 0.05, np.mean(nees > 12.83)


@pytest.mark.slow
def test_a_gyro_bias_step_is_absorbed():
    """A 0.02 rad/s gyro bias step (z) at 3 s: flagged (the gyro + ATTITUDE pair is rejected, then
    recovered as a change), absorbed into the bias, and kept out of the yaw rate."""
    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=6.0, seed=0)
    config = with_fault_flags(config, ["gyro_bias_step_at_s=3", "gyro_bias_step_rad_s=[0,0,0.02]"])
    # one IMU: the filter absorbs the step (with two, the vote leaves the stepped one: the fault
    # suite's gyro-bias-2 case)
    config = config.replace(io=replace(config.io, options={**config.io.options, "imus": 1}))
    parts = build_run(config, confirm_arm=lambda: True)
    est, results, bias_before = parts.estimator, [], None
    try:
        for _ in range(300):
            results.append(parts.loop.step())
            if results[-1].t_ns <= 2.9e9:
                bias_before = est.gyro_bias_rad_s
                pair_before = (est.health["attitude"].rejected, est.health["attitude"].recovered)
        events = list(getattr(parts.io, "sim_events", []))
    finally:
        parts.close()
    assert any("bias" in e for e in events), events
    # flagged: the pair disagreed and was taken as a change (not ignored, not an invalid estimate)
    assert (
        est.health["attitude"].rejected > pair_before[0] and est.health["attitude"].recovered > pair_before[1]
    )
    assert all(r.estimate is not None and r.estimate.valid for r in results if r.t_ns > 1e9)
    # absorbed: the bias estimate moved by the step (+-10 %), the other axes stayed
    np.testing.assert_allclose(est.gyro_bias_rad_s - bias_before, [0.0, 0.0, 0.02], atol=0.002)
    # Settled 0.5 s after the step, the yaw-rate error is back at the steady run's level
    # (1.9e-3 rad/s RMS; measured 2.0e-3 from 3.5 s, against 2.2e-2 before this increment).
    after = rms_errors(parts.sink, t0_s=3.5)
    assert after["yaw_rate_rad_s"] <= 0.005, after


@pytest.fixture
def warm_filter():
    """An EKF that has run 0.6 s of a steady drift through frames, and that run's parts."""
    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=1.0, seed=0)
    config = config.replace(telemetry=replace(config.telemetry, sinks=("memory",)))  # the IMU samples too
    # one IMU: these tests hand the filter samples of their own (the vote between IMUs: test_imu_vote.py)
    config = config.replace(io=replace(config.io, options={**config.io.options, "imus": 1}))
    parts = build_run(config, confirm_arm=lambda: True)
    try:
        for _ in range(30):
            result = parts.loop.step()
        yield parts.estimator, result, parts.sink
    finally:
        parts.close()


def _imu_after(sink, gyro, accel=None) -> ImuSample:
    """The last IMU sample 2 ms later with ``gyro`` (and ``accel``; None: the last one's)."""
    last = sink.messages("/sensors/imu")[-1]
    accel = (last.accel_x_m_s2, last.accel_y_m_s2, last.accel_z_m_s2) if accel is None else accel
    return replace(
        last,
        t_ns=last.t_ns + 2_000_000,
        sample_time_ns=last.sample_time_ns + 2_000_000,
        gyro_x_rad_s=gyro[0],
        gyro_y_rad_s=gyro[1],
        gyro_z_rad_s=gyro[2],
        accel_x_m_s2=accel[0],
        accel_y_m_s2=accel[1],
        accel_z_m_s2=accel[2],
    )


_NAN3 = (math.nan,) * 3


@pytest.mark.parametrize(
    "sensor, values, counter",
    [
        ("gyro", (0.0, 0.5, 5.0), "rejected"),
        ("gyro", (math.nan, 0.5, 1.4), "invalid"),
        ("gyro", (0.0, 0.5, math.inf), "invalid"),
        # 30 m/s^2 sideways (~100 sigma of its R) is gated; 20 g is beyond the sensor's range
        ("accel", "sideways", "rejected"),
        ("accel", (0.0, 0.0, -200.0), "invalid"),
    ],
)
def test_a_corrupted_or_non_finite_imu_sample_changes_nothing(warm_filter, sensor, values, counter):
    """A gyro or accelerometer reading that is corrupted (gated) or not finite / out of range
    (refused) leaves the state as it was; the sample's other half is NaN (refused too)."""
    est, result, sink = warm_filter
    assert result.estimate is not None and result.estimate.valid
    last = sink.messages("/sensors/imu")[-1]
    if values == "sideways":
        values = (last.accel_x_m_s2, last.accel_y_m_s2 + 30.0, last.accel_z_m_s2)
    sample = _imu_after(sink, values, _NAN3) if sensor == "gyro" else _imu_after(sink, _NAN3, values)
    other = "accel" if sensor == "gyro" else "gyro"
    before, other_invalid = est.health[sensor], est.health[other].invalid
    counts = (before.accepted, before.rejected, before.invalid)
    without = est.update(SensorFrame(sample.t_ns, ()), result.applied)  # an empty frame fuses nothing
    with_bad = est.update(SensorFrame(sample.t_ns, (sample,)), result.applied)
    after = est.health[sensor]
    assert getattr(after, counter) == counts[("accepted", "rejected", "invalid").index(counter)] + 1
    assert after.accepted == counts[0] and est.health[other].invalid == other_invalid + 1
    np.testing.assert_allclose(with_bad.x, without.x, atol=1e-9)
    assert with_bad.valid


def test_a_plausible_gyro_sample_is_fused(warm_filter):
    """The control for the test above: the same path with a believable reading does change the state."""
    est, result, sink = warm_filter
    g = sink.messages("/sensors/imu")[-1]
    sample = _imu_after(sink, (g.gyro_x_rad_s, g.gyro_y_rad_s, g.gyro_z_rad_s + 0.004))
    accepted = est.health["gyro"].accepted
    without = est.update(SensorFrame(sample.t_ns, ()), result.applied)
    with_sample = est.update(SensorFrame(sample.t_ns, (sample,)), result.applied)
    assert est.health["gyro"].accepted == accepted + 1
    assert (
        abs(with_sample.yaw_rate_rad_s - without.yaw_rate_rad_s) > 1e-4
    )  # fused: the state moved towards it
    assert est.health["gyro"].last_nis < 25.0


def test_silence_makes_the_estimate_invalid(warm_filter):
    est, result, _ = warm_filter
    t = result.t_ns
    assert est.update(
        SensorFrame(t + 50_000_000, ()), result.applied
    ).valid  # 50 ms: within the 0.1 s timeout
    late = est.update(SensorFrame(t + 150_000_000, ()), result.applied)
    assert late is not None and not late.valid
    assert late.covariance_matrix.shape == (5, 5) and np.all(np.linalg.eigvalsh(late.covariance_matrix) > 0)


def test_options_are_checked_by_name():
    with pytest.raises(ConfigError, match=r"\[estimator\] gate_sigma: expected a positive number"):
        table_from_mapping(EkfOptions, {"gate_sigma": -1.0}, "estimator")
    with pytest.raises(ConfigError, match=r"\[estimator\] roll_std: unknown key"):
        table_from_mapping(EkfOptions, {"roll_std": 1.0}, "estimator")
    with pytest.raises(ConfigError, match=r"gate_recovery_s: expected less than timeout_s"):
        table_from_mapping(EkfOptions, {"gate_recovery_s": 0.2}, "estimator")
    assert isinstance(EkfEstimator(options=EkfOptions(gate_sigma=4.0)), EkfEstimator)


@pytest.mark.slow
def test_friction_is_estimated_while_the_rear_tyre_slides():
    """The steady drift (the floor's mu is 0.3) from a prior of 0.25: within 5 % in 3 s, with a std.

    Measured (seed 0, frames, the bike's sensor noise): mu_hat 0.3056-0.3122 over 3-5 s (up to
    4.1 % high: the drift model's own error against MuJoCo), std 0.0056-0.0057. Before e_pitch it
    was a strict xfail at 0.308-0.318: ATTITUDE's pitch wander biased the roll, which mu trades
    off with (docs/ekf.md, Known gaps)."""
    config = scenario_config("steady-drift", io="frames", estimator="ekf", duration_s=5.0, seed=0)
    config = replace(config, estimator_options={"initial_friction_coefficient": 0.25})
    outcome = run(config, confirm_arm=lambda: True)
    assert outcome.summary["survived"], outcome.summary["stop_reason"]
    assert {t.mu_rear for t in outcome.sink.messages(Topics.TRUTH)} == {0.3}
    after = [e for e in outcome.sink.messages(Topics.ESTIMATE) if e.valid and e.t_ns >= 3e9]
    mu = np.array([e.friction_coefficient for e in after])
    std = np.array([e.friction_std for e in after])
    assert np.all(np.abs(mu - 0.3) <= 0.05 * 0.3), (mu.min(), mu.max())  # measured 0.3056-0.3122
    assert np.all((std > 0) & (std < 0.05)), (std.min(), std.max())  # from 0.1; measured 0.0057


def _process_model(mu: float = 0.3):
    from estimators.ekf.process_model import MU, N_STATES, ProcessModel

    est = EkfEstimator()
    model = ProcessModel(est.params, 0.001, 0.05, np.diag(est.options.process_noise()))
    return model, MU, N_STATES


@pytest.mark.parametrize("rolling", [True, False])
def test_friction_is_held_unless_the_rear_tyre_slides(rolling):
    model, MU, n = _process_model()
    omega_f = -10.0
    # rear spin equal to the front's (same radius, straight, upright): the rear contact rolls
    z = np.zeros(n)
    z[4:6] = omega_f, omega_f if rolling else 2.0 * omega_f
    z[MU] = 0.3
    P = np.eye(n) * 1e-4
    model.predict(z, P, 0.0, None)  # the first step decides from the state it starts at
    z1, P1 = model.predict(z, P, 0.0, None, steps=10)
    assert model.sliding is not rolling
    if rolling:
        assert z1[MU] == 0.3 and P1[MU, MU] == pytest.approx(1e-4, rel=1e-12)  # held, variance too
    else:
        assert P1[MU, MU] > 1e-4  # random walk while it slides


def test_friction_is_kept_in_its_physical_range():
    model, MU, n = _process_model()
    z = np.zeros(n)
    z[4:6] = -10.0, -20.0
    z[MU] = 3.0
    z1, _ = model.predict(z, np.eye(n) * 1e-4, 0.0, None)
    assert z1[MU] == 1.5
    with pytest.raises(ConfigError, match=r"initial_friction_coefficient: expected within"):
        table_from_mapping(EkfOptions, {"initial_friction_coefficient": 2.0}, "estimator")


@pytest.mark.parametrize("turn", ["right", "left"])
def test_the_accelerometer_model_predicts_the_drifts_specific_force(turn):
    """MuJoCo's ideal accelerometer at a drift placement against the filter's h(z) at the truth.

    In a steady drift gravity alone does not explain the reading: the IMU point circles at
    psidot (|a_c| ~ 2.7 m/s^2). The model's prediction (centripetal and Coriolis terms, its own
    accelerations, the mount 0.15 m ahead of and 0.21 m above the rear contact) is within
    1 m/s^2 (MuJoCo's robot is not in equilibrium at the model's NDESA state: ~0.7 m/s^2,
    test_imu), while gravity alone misses by more than 2 m/s^2.
    """
    from estimators.ekf.process_model import ACCEL_BIAS, MU, N_STATES, AccelModel
    from sim_bridge import Plant
    from sim_bridge.plant.mjcf import imu_mount_m
    from sttw_stack.equilibrium import ndesa

    eq = ndesa(math.radians(-15 if turn == "right" else 15), 1.5 if turn == "right" else -1.5)
    plant = Plant()
    truth = plant.reset_to_equilibrium(eq)
    sample = plant.imu_sample()
    measured = np.array([sample.accel_x_m_s2, sample.accel_y_m_s2, sample.accel_z_m_s2])
    z = np.zeros(N_STATES)
    z[:6] = (
        truth.steer_rad,
        truth.roll_rad,
        truth.roll_rate_rad_s,
        truth.yaw_rate_rad_s,
        truth.front_wheel_rad_s,
        truth.rear_wheel_rad_s,
    )
    z[MU] = 0.3
    model = AccelModel(EkfEstimator().params, *imu_mount_m())
    h, H = model(z, 0.0, truth.pitch_rad)
    phi, g = truth.roll_rad, 9.81
    gravity_only = np.array([0.0, -g * math.sin(phi), -g * math.cos(phi)])
    assert np.linalg.norm(h - measured) < 1.0, (h, measured)
    assert np.linalg.norm(gravity_only - measured) > 2.0, (gravity_only, measured)
    # the bias enters one to one; H is the model's Jacobian (checked against a difference)
    np.testing.assert_allclose(H[:, ACCEL_BIAS], np.eye(3))
    dz = np.zeros(N_STATES)
    dz[3] = 1e-6
    np.testing.assert_allclose(
        (model(z + dz, 0.0, truth.pitch_rad)[0] - h) / 1e-6, H[:, 3], rtol=1e-4, atol=1e-6
    )


def test_the_ekf_defaults_are_the_bikes_sensor_table() -> None:
    """One source of truth: the EKF's default noise is what the virtual bike adds."""
    o, table, io = EkfOptions(), NoiseTable(), BikeIoOptions()
    assert o.gyro_std_rad_s == pytest.approx(table.gyro_sigma_rad_s, rel=1e-12)
    assert o.attitude_rate_std_rad_s == table.attitude_rate_std_rad_s
    for axis in ("steer", "rear", "front"):
        assert DEFAULT_AXES[axis]["gear_ratio"] == sn.DEFAULT_GEAR_RATIOS[axis]
        cov = sn.encoder_noise_covariance(
            io.encoder_cpr, io.encoder_bandwidth_rad_s, gear_ratio=DEFAULT_AXES[axis]["gear_ratio"]
        )
        std = {
            "steer": o.steer_std_rad,
            "rear": o.rear_wheel_speed_std_rad_s,
            "front": o.front_wheel_speed_std_rad_s,
        }[axis]
        assert std == pytest.approx(math.sqrt(cov[0, 0] if axis == "steer" else cov[1, 1]), rel=1e-12)
    assert (o.attitude_roll_std_rad, o.attitude_wander_std_rad, o.attitude_wander_time_s) == (
        table.attitude_white_std_rad,
        table.attitude_wander_std_rad,
        table.attitude_wander_time_s,
    )
    assert o.accel_std_m_s2 == pytest.approx(table.accel_sigma_m_s2, rel=1e-12)
    assert o.initial_accel_bias_std_m_s2 == pytest.approx(
        table.accel_initial_bias_m_s2 / math.sqrt(3.0), rel=1e-12
    )


def test_the_compiled_update_is_the_joseph_form():
    """UpdateModel (one compiled call per update) against the textbook numpy steps on a random
    prior, for each measurement size the filter uses, with mu's gain row held and free."""
    from estimators.ekf.process_model import MU, N_STATES, UpdateModel

    rng = np.random.default_rng(3)
    n = N_STATES
    for m in (1, 3, 7):
        update = UpdateModel(m)
        A = rng.standard_normal((n, n))
        P = A @ A.T + 0.1 * np.eye(n)
        H, B = rng.standard_normal((m, n)), rng.standard_normal((m, m))
        R = B @ B.T + 0.01 * np.eye(m)
        z, y = rng.standard_normal(n), rng.standard_normal(m)
        for hold in (None, MU):
            nis = update(z, P, y, H, R, hold=hold)
            S_inv = np.linalg.inv(H @ P @ H.T + R)
            K = P @ H.T @ S_inv
            if hold is not None:
                K[hold] = 0.0
            I_KH = np.eye(n) - K @ H
            assert nis == pytest.approx(float(y @ S_inv @ y), rel=1e-9)
            np.testing.assert_allclose(update.z, z + K @ y, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(update.P, I_KH @ P @ I_KH.T + K @ R @ K.T, rtol=1e-8, atol=1e-10)
            if hold is not None:
                assert update.z[hold] == z[hold]


def test_each_sources_compiled_update_is_its_measurement_noise_and_update():
    """A source's whole update in one compiled call (SourceUpdate: the gyro, the pair, the
    accelerometer) against the reference path on a random prior and context: the source's
    ``measure`` and ``noise`` (numpy, or the accelerometer's own compiled model), y = value - h,
    and UpdateModel; with mu's gain row held and free."""
    from estimators.ekf.aid_sources.base import Context
    from estimators.ekf.process_model import MU, N_STATES, UpdateModel

    est = EkfEstimator()
    pair = est._pair
    gyro, accel = pair.gyro, next(s for s in est.sources if s.name == "accel")
    rng = np.random.default_rng(5)
    n = N_STATES
    for source in (gyro, pair, accel):
        m = source.R.shape[0]
        reference = UpdateModel(m)
        for trial in range(4):
            z = rng.standard_normal(n) * 0.3
            z[MU] = 0.3
            A = rng.standard_normal((n, n)) * 0.1
            P = A @ A.T + 0.01 * np.eye(n)
            context = Context(
                pitch_rad=0.05 * rng.standard_normal(), body_y_rate_rad_s=0.1 * rng.standard_normal()
            )
            context.steer_rate_rad_s = 0.2 * rng.standard_normal()
            h, H = source.measure(z, context)
            R = source.noise(z, context)
            value = h + 0.01 * rng.standard_normal(m)
            hold = MU if trial % 2 else None
            nis = reference(z, P, value - h, H, R, hold=hold)
            source.set_context(context)
            assert source.update(z, P, value, source.R, hold=hold) == pytest.approx(nis, rel=1e-9)
            np.testing.assert_allclose(source.update.y, value - h, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(source.update.z, reference.z, rtol=1e-10, atol=1e-13)
            np.testing.assert_allclose(source.update.P, reference.P, rtol=1e-9, atol=1e-13)


def test_the_rate_models_take_attitudes_pitch_minus_its_error_state():
    """The gyro, ATTITUDE and accelerometer models read the pitch as ATTITUDE's minus e_pitch:
    a state e_pitch equal to ATTITUDE's pitch error gives the model of the true pitch, and
    H's e_pitch column is the models' derivative (checked against a central difference)."""
    from estimators.ekf.process_model import MU, N_STATES, PITCH_ERROR, AccelModel, gyro_model, imu_pair_model

    z = np.zeros(N_STATES)
    z[:6] = -0.26, 0.37, 0.05, 1.5, -17.5, -23.4
    z[MU], z[BIAS_SLICE] = 0.3, (0.001, -0.002, 0.003)
    true_pitch, wander = 0.02, 2.6e-3
    zp = z.copy()
    zp[PITCH_ERROR] = wander
    np.testing.assert_allclose(
        gyro_model(zp, true_pitch + wander)[0], gyro_model(z, true_pitch)[0], rtol=0, atol=1e-15
    )
    accel = AccelModel(EkfEstimator().params, 0.149, 0.211)
    np.testing.assert_allclose(
        accel(zp, 0.1, true_pitch + wander)[0], accel(z, 0.1, true_pitch)[0], atol=1e-12
    )
    # the roll-rate reading moves by ~ -d(theta) cos(phi) psidot: the bias the state removes
    shift = gyro_model(z, true_pitch + wander)[0][0] - gyro_model(z, true_pitch)[0][0]
    assert shift == pytest.approx(-wander * math.cos(0.37) * 1.5, rel=0.05)
    d = 1e-7
    for model in (lambda zz: imu_pair_model(zz, true_pitch), lambda zz: accel(zz, 0.1, true_pitch)):
        h, H = model(zp)
        up, down = zp.copy(), zp.copy()
        up[PITCH_ERROR] += d
        down[PITCH_ERROR] -= d
        np.testing.assert_allclose(
            (model(up)[0] - model(down)[0]) / (2 * d), H[:, PITCH_ERROR], rtol=1e-5, atol=1e-8
        )


def test_the_rates_process_noise_follows_the_time_since_the_command():
    """The roll and yaw rates' Q is the option's density for ``command_noise_hold_s`` after a new
    command and decays to ``command_noise_floor`` of it later in the period (the model's rate
    error is the servos' response to the command: docs/ekf.md, "The rates' process noise")."""
    from estimators.ekf.process_model import N_STATES, ProcessModel

    o = EkfOptions()
    Q = np.diag(o.process_noise())
    h = o.predict_step_s
    model = ProcessModel(
        EkfEstimator().params,
        h,
        0.05,
        Q,
        attitude_error_time_s=10.0,
        command_noise=(o.command_noise_hold_s, o.command_noise_time_s, o.command_noise_floor),
    )
    z = np.zeros(N_STATES)
    z[4:6] = -10.0, -10.0
    P = np.eye(N_STATES) * 1e-6

    def growth(since):
        P1 = model.predict(z, P, 0.0, None, since_command_s=since)[1]
        return np.array([P1[2, 2], P1[3, 3]]) - 1e-6

    early, late, unknown = growth(0.0), growth(0.05), growth(None)
    np.testing.assert_allclose(
        early, Q[[2, 3]], rtol=0.02
    )  # the density itself (the model adds ~nothing in 1 ms)
    np.testing.assert_allclose(unknown, early, rtol=1e-9)  # no command yet: the full density
    np.testing.assert_allclose(late, o.command_noise_floor * Q[[2, 3]], rtol=0.05)
    with pytest.raises(ConfigError, match=r"command_noise_floor: expected at most 1"):
        table_from_mapping(EkfOptions, {"command_noise_floor": 2.0}, "estimator")


def test_a_backlog_older_than_max_backlog_is_skipped_not_fused(warm_filter):
    """A frame that holds 0.3 s of IMU samples (a loop that fell behind) fuses only the newest
    ``max_backlog_s`` (0.1 s) of them: the rest is counted as skipped."""
    est, result, sink = warm_filter
    last = sink.messages("/sensors/imu")[-1]
    step_ns = 2_000_000  # the IMU's 500 Hz
    backlog = [
        replace(last, t_ns=last.t_ns + 300_000_000, sample_time_ns=last.sample_time_ns + (k + 1) * step_ns)
        for k in range(150)
    ]  # 0.3 s of samples, all received at once at its end
    before = {name: (h.accepted + h.rejected, h.skipped) for name, h in est.health.items()}
    estimate = est.update(SensorFrame(backlog[-1].t_ns, tuple(backlog)), result.applied)
    gyro = est.health["gyro"]
    skipped = gyro.skipped - before["gyro"][1]
    fused = gyro.accepted + gyro.rejected - before["gyro"][0]
    # the frame's time is the receive time; its samples' times are mapped onto the I/O clock
    # (offset, latency), so the cut falls within a sample or two of the 0.2 s of the 0.3 s
    assert 95 <= skipped <= 105 and skipped + fused == 150, (skipped, fused)
    # the filter went on from the newest samples (the encoders and ATTITUDE, absent from this
    # frame for 0.3 s, time out: the estimate says it is not valid, as it should)
    assert estimate is not None and all(math.isfinite(v) for v in estimate.x)
    assert gyro.last_accepted_ns is not None and estimate.t_ns - gyro.last_accepted_ns < 5_000_000


def test_the_options_are_the_sources_parts_each_key_in_exactly_one():
    """EkfOptions is composed of the filter's and each source's options: every flat [estimator] key is a
    field of exactly one part, by the same name, and each source gets its part."""
    from estimators.ekf.aid_sources.gyro import GyroOptions
    from estimators.ekf.filter import OPTION_PARTS

    names = [f.name for part in OPTION_PARTS for f in fields(part)]
    assert len(names) == len(set(names)) and names == [f.name for f in fields(EkfOptions)]
    o = EkfOptions(gyro_std_rad_s=0.002, friction_change_sigma=5.0)
    assert o.gyro == GyroOptions(gyro_std_rad_s=0.002) and o.friction_change.friction_change_sigma == 5.0
    est = EkfEstimator(options=o)
    assert (
        [s.name for s in est.sources]
        == list(est.health)
        == ["gyro", "accel", "attitude", "steer", "front", "rear"]
    )
    assert est.sources[0].R[0, 0] == 0.002**2
