"""The IMU vote (estimators.imu_vote): which IMU the estimators fuse, and that a switch is seamless.

Synthetic frames of real message types: two or three IMUs read the same motion with their own
biases and seeded white noise, as the virtual bike's flight controller streams them (sample
times 2 ms apart, one frame per 20 ms control period).
"""

from __future__ import annotations

import numpy as np
import pytest

from estimators.imu_vote import ImuVoteOptions, ImuVoter
from sttw_stack.core.errors import UserError
from sttw_stack.core.msgs import AttitudeSample, AxisFeedback, ImuSample, SensorFrame

MS = 1_000_000
#: each IMU's bias (gyro x, y, z rad/s; accel x, y, z m/s^2): different, within the datasheet's
BIASES = (
    (0.004, -0.003, 0.006, 0.1, -0.05, 0.12),
    (-0.005, 0.002, -0.007, -0.15, 0.08, -0.1),
    (0.001, 0.006, 0.002, 0.05, 0.15, 0.02),
)
GYRO_STD, ACCEL_STD = 1.1e-3, 0.015


class Bike:
    """Frames of ``imus`` IMUs on one motion; ``fault(index, kind)`` breaks one from now on."""

    def __init__(self, imus: int = 2, seed: int = 0) -> None:
        self.imus = imus
        self.rng = np.random.default_rng(seed)
        self.t_ns = 0
        self.faults: dict[int, tuple[str, float]] = {}
        self.last: dict[int, tuple[float, ...]] = {}
        self.bias = [list(b) for b in BIASES[:imus]]

    def truth(self, t_ns: int) -> np.ndarray:
        t = t_ns / 1e9
        return np.array([0.3 * np.sin(3 * t), 0.05, 1.5 + 0.2 * np.sin(2 * t), 0.7, -1.2, -9.3])

    def frame(self) -> SensorFrame:
        msgs = []
        for k in range(10):
            t = self.t_ns + k * 2 * MS
            ideal = self.truth(t)
            for i in range(self.imus):
                kind, value = self.faults.get(i, ("", 0.0))
                if kind == "silent":
                    continue
                noise = self.rng.standard_normal(6) * ([GYRO_STD] * 3 + [ACCEL_STD] * 3)
                values = tuple(ideal + self.bias[i] + noise)
                if kind == "stuck":
                    values = self.last[i]
                self.last[i] = values
                msgs.append(ImuSample(t + MS, t, 1, *values, imu_index=i))
            if k % 5 == 0:
                msgs.append(AttitudeSample(t + MS, t, 1, 0.37, 0.0, 0.0, ideal[0], 0.0, ideal[2]))
        msgs.append(AxisFeedback(self.t_ns + 20 * MS, "steer", -0.27, 0.0))
        self.t_ns += 20 * MS
        return SensorFrame(self.t_ns, tuple(msgs))

    def fault(self, index: int, kind: str, value: float = 0.0) -> None:
        if kind == "bias":
            self.bias[index][2] += value
        else:
            self.faults[index] = (kind, value)


def run(voter: ImuVoter, bike: Bike, frames: int, consistent=None) -> list[SensorFrame]:
    return [
        voter.vote(bike.frame(), consistent(voter) if callable(consistent) else consistent)
        for _ in range(frames)
    ]


def imu_of(frame: SensorFrame) -> list[ImuSample]:
    return frame.of_type(ImuSample)


def test_one_imu_passes_through_untouched() -> None:
    voter, bike = ImuVoter(), Bike(imus=1)
    for _ in range(5):
        frame = bike.frame()
        assert voter.vote(frame) is frame
    assert voter.selected == 0 and [s.as_dict()["to"] for s in voter.timeline] == [0]
    bike.fault(0, "stuck")  # one IMU is no vote: its faults are the failsafe's, the frames go on as they came
    for _ in range(5):
        frame = bike.frame()
        assert voter.vote(frame) is frame
    assert voter.selected == 0 and voter.drain_records() == [] and len(voter.timeline) == 1


def test_two_healthy_imus_the_primary_is_used_and_the_other_dropped() -> None:
    voter, bike = ImuVoter(), Bike(imus=2)
    frames = run(voter, bike, 50)  # 1 s
    assert all({s.imu_index for s in imu_of(f)} == {0} and len(imu_of(f)) == 10 for f in frames)
    assert all(len(f.of_type(AttitudeSample)) == 2 and len(f.of_type(AxisFeedback)) == 1 for f in frames)
    assert voter.faults() == {} and len(voter.timeline) == 1


@pytest.mark.parametrize("kind", ["stuck", "silent"])
def test_a_failed_primary_is_left_within_a_period_and_its_successor_continues_its_calibration(kind) -> None:
    voter, bike = ImuVoter(), Bike(imus=2)
    run(voter, bike, 100)  # 2 s: the offset between the two IMUs is learned
    bike.fault(0, kind)
    frames = run(voter, bike, 10)
    switch = voter.timeline[-1]
    assert (switch.before, switch.after) == (0, 1) and switch.reason.startswith(kind)
    assert switch.t_ns - 2000 * MS <= 40 * MS  # within two periods of the fault
    # ATTITUDE is IMU 0's lane: it goes with it
    assert all(not f.of_type(AttitudeSample) for f in frames[2:]) and not voter.attitude_trusted
    # IMU 1's samples come minus its offset to IMU 0: they read with IMU 0's biases (the estimator's
    # bias states stay right), within the noise
    after = [s for f in frames[2:] for s in imu_of(f)]
    assert after and {s.imu_index for s in after} == {1}
    errors = np.array(
        [
            [s.gyro_x_rad_s, s.gyro_y_rad_s, s.gyro_z_rad_s, s.accel_x_m_s2, s.accel_y_m_s2, s.accel_z_m_s2]
            - bike.truth(s.sample_time_ns)
            - BIASES[0]
            for s in after
        ]
    )
    assert np.all(np.abs(errors.mean(axis=0)) < [1e-3] * 3 + [0.01] * 3)
    records = voter.drain_records()
    assert any(not ok and "IMU 0 out of the vote" in text for _, ok, text in records)
    assert any(ok and text.startswith("IMU switch 0 -> 1") for _, ok, text in records)


def test_a_primary_back_from_a_dropout_rejoins_but_the_selection_stays() -> None:
    voter, bike = ImuVoter(), Bike(imus=2)
    run(voter, bike, 50)
    bike.fault(0, "silent")
    run(voter, bike, 5)
    bike.faults.clear()
    run(voter, bike, 10)  # 0.2 s back: not yet eligible (imu_rejoin_s 0.5)
    assert not voter.eligible(0) and not voter.attitude_trusted
    frames = run(voter, bike, 30)
    assert voter.eligible(0) and voter.attitude_trusted and frames[-1].of_type(AttitudeSample)
    assert voter.selected == 1 and len(voter.timeline) == 2  # no switch back: each is a step


def test_two_that_disagree_the_model_decides() -> None:
    # a bias step on the primary: the estimator's gate refused its samples -> switch to IMU 1
    voter, bike = ImuVoter(), Bike(imus=2)
    run(voter, bike, 100, consistent=True)
    bike.fault(0, "bias", 0.03)
    run(voter, bike, 5, consistent=False)
    assert voter.selected == 1 and voter.timeline[-1].reason.startswith("disagrees with IMU 1")
    # the same step on the other IMU while the model agrees with the primary: IMU 1 is out, 0 stays
    voter, bike = ImuVoter(), Bike(imus=2)
    run(voter, bike, 100, consistent=True)
    bike.fault(1, "bias", 0.03)
    run(voter, bike, 5, consistent=True)
    assert voter.selected == 0 and not voter.eligible(1) and voter.attitude_trusted
    # no model to ask (the sensor-direct estimator): nothing is decided, the disagreement stays open
    voter, bike = ImuVoter(), Bike(imus=2)
    run(voter, bike, 100)
    bike.fault(0, "bias", 0.03)
    run(voter, bike, 5)
    assert voter.selected == 0 and voter.faults() == {}


def test_three_imus_vote_by_majority() -> None:
    voter, bike = ImuVoter(), Bike(imus=3)
    run(voter, bike, 100)
    bike.fault(0, "bias", 0.03)
    run(voter, bike, 5)
    assert voter.selected == 1 and "majority" in voter.faults()[0]
    assert voter.eligible(2)


def test_noise_alone_never_switches() -> None:
    for seed in range(3):
        voter, bike = ImuVoter(), Bike(imus=3, seed=seed)
        run(voter, bike, 500, consistent=True)  # 10 s
        assert voter.faults() == {} and len(voter.timeline) == 1


def test_options_are_checked_in_one_line() -> None:
    with pytest.raises(UserError, match=r"^imu_silent_s: expected a positive number, got -1"):
        ImuVoteOptions(imu_silent_s=-1)
    with pytest.raises(UserError, match=r"^imu_stuck_samples: expected an integer >= 2, got 1$"):
        ImuVoteOptions(imu_stuck_samples=1)
