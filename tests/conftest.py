"""Shared test fixtures and settings."""

import os
import signal
import socket
import subprocess
import sys

import pytest

# Offscreen rendering on CPUs (MuJoCo); harmless for tests that never render.
os.environ.setdefault("MUJOCO_GL", "egl")


@pytest.fixture
def free_udp_port():
    """free_udp_port() -> a UDP port on 127.0.0.1 that nothing listens on now."""

    def pick() -> int:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    return pick


class SttwProcesses:
    """`sttw` commands started as their own processes, each ended by its own pid (SIGTERM, then
    SIGKILL after 10 s), always: by :meth:`stop`, or at the test's teardown even when it fails."""

    def __init__(self) -> None:
        self._started: list[subprocess.Popen] = []

    def start(self, *args: str, **popen_kwargs) -> subprocess.Popen:
        code = "import sys; from sttw_stack.app.cli import main; sys.exit(main(sys.argv[1:]))"
        env = dict(os.environ, MUJOCO_GL="egl")
        # stdout/stderr are pipes unless the caller redirects them (e.g. stderr to a file read while it runs)
        streams = {"stdout": subprocess.PIPE, "stderr": subprocess.PIPE, **popen_kwargs}
        proc = subprocess.Popen([sys.executable, "-c", code, *args], text=True, env=env, **streams)
        self._started.append(proc)
        return proc

    @staticmethod
    def stop(proc: subprocess.Popen) -> str:
        """End ``proc`` if it still runs; its stderr (read once: later calls return "")."""
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        return proc.stderr.read() if proc.stderr and not proc.stderr.closed else ""

    def stop_all(self) -> None:
        for proc in self._started:
            self.stop(proc)


@pytest.fixture
def sttw_processes():
    """Start `sttw` commands as processes; every one is ended by its pid when the test ends."""
    processes = SttwProcesses()
    yield processes
    processes.stop_all()


@pytest.fixture
def floor_mu_oracle(monkeypatch):
    """``apply(lag_s)``: make the "truth" estimator report the mu under the rear tyre as a certain
    estimate (std 0), ``lag_s`` after each change of it (held at the previous value until then).

    An instrument that separates the controller from the estimator: what the controller does when
    handed the floor's mu at once or late, against what the real EKF's mu gives it. Undone with the
    test's monkeypatch."""
    import dataclasses

    from estimators.ground_truth import GroundTruthEstimator
    from sttw_stack.app import plugins

    update = GroundTruthEstimator.update

    def apply(lag_s: float) -> None:
        def with_mu(self, frame, applied=None):
            estimate = update(self, frame, applied)
            truth = self.source.latest_truth()
            if estimate is None or truth is None:
                return estimate
            last = getattr(self, "_mu_change", None)  # (mu now, when it changed, mu reported)
            if last is None or truth.mu_rear != last[0]:
                last = (truth.mu_rear, truth.t_ns, last[2] if last else truth.mu_rear)
            if truth.t_ns - last[1] >= lag_s * 1e9:
                last = (last[0], last[1], last[0])
            self._mu_change = last
            return dataclasses.replace(estimate, friction_coefficient=float(last[2]), friction_std=0.0)

        monkeypatch.setattr(GroundTruthEstimator, "update", with_mu)
        # so patched, "truth" estimates mu: it may adapt (sttw_stack.app.plugins.check_friction_adaptation)
        monkeypatch.setattr(plugins, "FRICTION_ESTIMATORS", plugins.FRICTION_ESTIMATORS | {"truth"})

    return apply
