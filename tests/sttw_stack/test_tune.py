"""``sttw tune``: the search space, the ranking, the results files, the errors, and a real sweep on Ray."""

from __future__ import annotations

import csv
import json
import math
import os
import re
from pathlib import Path

import pytest

from sttw_stack.app.cli import main
from sttw_stack.app.tune import (
    COSTS,
    Ranked,
    TuneError,
    build_settings,
    compiled_keys,
    parse_grid,
    parse_random,
    rank,
    targets_from,
    write_results,
)

# ----------------------------------------------------------------------------------------
# The search space


def test_a_grid_spec_reads_its_values_as_toml_and_keeps_lists_whole():
    assert parse_grid("controller.mu=0.3,0.4") == ("controller.mu", [0.3, 0.4])
    assert parse_grid("controller.q_diag=[10,200,1,50,0.1],[10,300,1,50,0.1]") == (
        "controller.q_diag",
        [[10, 200, 1, 50, 0.1], [10, 300, 1, 50, 0.1]],
    )
    assert parse_grid("estimator.name=ekf,sensors") == ("estimator.name", ["ekf", "sensors"])
    assert parse_grid('run.name="a,b",c') == ("run.name", ["a,b", "c"])


@pytest.mark.parametrize(
    "spec, message",
    [
        ("controller.mu", "expected TABLE.KEY=v1,v2"),
        ("mu=0.3", "expected TABLE.KEY=v1,v2"),
        ("controller.mu=", "expected TABLE.KEY=v1,v2"),
        ("controller.mu=0.3,,0.4", "an empty value"),
        ("control.mu=0.3", "unknown table [control]"),
    ],
)
def test_a_bad_grid_spec_is_one_line_naming_it(spec, message):
    with pytest.raises(TuneError, match=re.escape(message)) as info:
        parse_grid(spec)
    assert spec in str(info.value) and "\n" not in str(info.value)


def test_a_random_spec_is_a_range_with_finite_ordered_bounds():
    assert parse_random("controller.mu=0.25:0.5") == ("controller.mu", 0.25, 0.5)
    assert parse_random("run.seed=0:9") == ("run.seed", 0, 9)
    for bad in ("controller.mu=0.5:0.25", "controller.mu=0.3", "controller.mu=a:b", "controller.mu=0:inf"):
        with pytest.raises(TuneError, match="lo < hi"):
            parse_random(bad)


def test_the_grid_is_the_product_with_the_last_grid_fastest():
    settings = build_settings(["run.seed=0,1", "controller.mu=0.3,0.4,0.5"])
    assert len(settings) == 6
    assert settings[:3] == [{"run.seed": 0, "controller.mu": mu} for mu in (0.3, 0.4, 0.5)]
    assert settings[3]["run.seed"] == 1


def test_random_draws_are_reproducible_in_range_and_shared_by_every_grid_point():
    a = build_settings(
        ["run.seed=0,1"], ["controller.mu=0.25:0.5", "controller.horizon=10:12"], samples=5, seed=3
    )
    b = build_settings(
        ["run.seed=0,1"], ["controller.mu=0.25:0.5", "controller.horizon=10:12"], samples=5, seed=3
    )
    assert a == b and len(a) == 10
    assert all(0.25 <= s["controller.mu"] <= 0.5 and s["controller.horizon"] in (10, 11, 12) for s in a)
    assert all(isinstance(s["controller.horizon"], int) for s in a)
    draws = lambda seed: [(s["controller.mu"], s["controller.horizon"]) for s in a if s["run.seed"] == seed]  # noqa: E731
    assert draws(0) == draws(1)  # grid points compared on the same draws
    other = build_settings([], ["controller.mu=0.25:0.5"], samples=5, seed=4)
    assert [s["controller.mu"] for s in other] != [s["controller.mu"] for s in a[:5]]


def test_an_empty_or_ambiguous_space_is_refused():
    with pytest.raises(TuneError, match="nothing to tune"):
        build_settings()
    with pytest.raises(TuneError, match="--samples"):
        build_settings([], ["controller.mu=0.2:0.3"])
    with pytest.raises(TuneError, match="controller.mu: given more than once"):
        build_settings(["controller.mu=0.3"], ["controller.mu=0.2:0.3"], samples=2)
    with pytest.raises(TuneError, match="nothing to tune on"):
        targets_from()


def test_the_horizon_is_known_to_be_compiled_and_the_weights_and_mu_are_not():
    keys = compiled_keys()
    assert "controller.horizon" in keys and "controller.dt_s" in keys and "controller.solver" in keys
    assert not {"controller.q_diag", "controller.r_diag", "controller.mu", "controller.deadline_s"} & set(
        keys
    )


# ----------------------------------------------------------------------------------------
# The ranking and the results


def _record(index, setting_index, target, cost, error="", survived=True):
    costs = {name: math.nan for name in COSTS}
    costs["yaw_rate_rms"] = cost
    return {
        "index": index,
        "setting_index": setting_index,
        "setting": {"controller.mu": 0.1 * (setting_index + 1)},
        "target": target,
        "target_kind": "log",
        "costs": costs,
        "survived": survived,
        "stop_reason": "" if survived else "fell: |roll| 61 deg",
        "error": error,
        "wall_s": 1.0,
    }


def _records():
    return [
        _record(0, 0, "a", 0.3),
        _record(1, 0, "b", 0.5),  # mean 0.4
        _record(2, 1, "a", 0.1),
        _record(3, 1, "b", 0.5),  # mean 0.3: best on the mean, not on b
        _record(4, 2, "a", 0.01),
        _record(5, 2, "b", math.nan, error="RuntimeError: boom"),
        _record(6, 3, "a", 0.02),
        _record(7, 3, "b", 0.02, survived=False),
    ]


def test_the_ranking_is_the_mean_over_targets_with_failures_last():
    ranking = rank(_records(), "yaw_rate_rms")
    assert [r.setting_index for r in ranking] == [1, 0, 2, 3]
    assert [r.rank for r in ranking] == [1, 2, 3, 4]
    assert ranking[0].mean_cost == pytest.approx(0.3) and ranking[1].mean_cost == pytest.approx(0.4)
    assert ranking[0].costs == {"a": 0.1, "b": 0.5}
    assert math.isinf(ranking[2].mean_cost) and ranking[2].failures == ["b: RuntimeError: boom"]
    assert ranking[3].failures == [
        "b: fell: |roll| 61 deg"
    ]  # a fall is no good setting, however low its cost


def test_results_files_hold_every_trial_and_the_ranking(tmp_path):
    records = _records()
    ranking = rank(records, "yaw_rate_rms")
    write_results(tmp_path / "r.csv", records, ranking, "yaw_rate_rms")
    write_results(tmp_path / "r.json", records, ranking, "yaw_rate_rms")
    with open(tmp_path / "r.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 8 and [int(r["rank"]) for r in rows] == [1, 1, 2, 2, 3, 3, 4, 4]
    assert set(COSTS) <= set(rows[0]) and rows[0]["controller.mu"] == "0.2"
    assert rows[5]["error"] == "RuntimeError: boom" and rows[5]["mean_cost"] == "inf"
    doc = json.loads((tmp_path / "r.json").read_text())  # strict JSON: NaN and inf are null
    assert doc["cost"] == "yaw_rate_rms" and len(doc["trials"]) == 8
    assert [r["setting_index"] for r in doc["ranking"]] == [1, 0, 2, 3]
    assert doc["ranking"][2]["mean_cost"] is None
    with pytest.raises(TuneError, match="expected a .csv or .json"):
        write_results(tmp_path / "r.txt", records, ranking, "yaw_rate_rms")
    assert not (tmp_path / "r.txt").exists()
    assert isinstance(ranking[0], Ranked)


# ----------------------------------------------------------------------------------------
# The command's errors: one line, exit 2, before anything runs


@pytest.mark.parametrize(
    "args, message",
    [
        (
            ["--grid", "controller.mu:0.3", "--scenario", "steady-drift"],
            "--grid controller.mu:0.3: expected TABLE.KEY",
        ),
        (
            ["--grid", "controller.horizn=10,20", "--scenario", "steady-drift"],
            "[controller] horizn: unknown key",
        ),
        (["--grid", "io.floor=ice", "--scenario", "steady-drift"], "floor"),
        # the virtual bike's [io] keys (frames) are checked as early as the direct plant's
        (["--grid", "io.mu_afterr=0.2", "--scenario", "friction-step"], "[io] mu_afterr"),
        (
            ["--grid", "estimator.friction_change_sigma=-1", "--scenario", "friction-step"],
            "friction-step (--set estimator.friction_change_sigma=-1): [estimator] friction_change_sigma: "
            "expected 0",
        ),
        (["--grid", "controller.max_iter=0", "--scenario", "friction-step"], "[controller] max_iter"),
        (
            ["--grid", "controller.mu=0.3", "--scenario", "steady-drift", "--cost", "speed"],
            "--cost speed: unknown cost",
        ),
        (["--grid", "controller.mu=0.3", "--log", "missing.mcap"], "missing.mcap"),
        (["--grid", "controller.mu=0.3", "--scenario", "no-such-scenario"], "no-such-scenario"),
        (["--grid", "controller.mu=0.3", "--scenario", "steady-drift", "--out", "r.txt"], "--out"),
        (["--grid", "controller.mu=0.3", "--scenario", "steady-drift", "--workers", "0"], "--workers"),
        (["--random", "controller.mu=0.2:0.3", "--scenario", "steady-drift"], "--samples"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(args, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(["tune", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1, err
    assert list(tmp_path.iterdir()) == []  # nothing written


# ----------------------------------------------------------------------------------------
# A real sweep on a local Ray instance


def _descendants() -> set[int]:
    """Processes below this one (Ray's GCS, raylet and workers while Ray runs), from /proc."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                parents[int(entry.name)] = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    found, frontier = set(), {os.getpid()}
    while frontier:
        frontier = {pid for pid, ppid in parents.items() if ppid in frontier} - found
        found |= frontier
    return found


def _listening_addresses(pids: set[int]) -> list[str]:
    """Local addresses (as /proc/net spells them) of the TCP sockets those processes listen on."""
    inodes = set()
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    out = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            cols = line.split()
            if cols[3] == "0A" and cols[9] in inodes:  # LISTEN
                out.append(cols[1].rsplit(":", 1)[0])
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:  # ended meanwhile
        return b""


def _nice(pid: int) -> int | None:
    """The process' nice value (field 19 of /proc/PID/stat), None if it ended meanwhile."""
    try:
        return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[16])
    except OSError:
        return None


#: 127.0.0.1 in /proc/net/tcp, and as an IPv4-mapped IPv6 address in /proc/net/tcp6.
LOOPBACK = {"0100007F", "0000000000000000FFFF00000100007F"}


@pytest.fixture(scope="module")
def two_logs(tmp_path_factory) -> list[Path]:
    """Two 2 s steady-drift logs (the direct simulator, seeds 0 and 1)."""
    folder = tmp_path_factory.mktemp("tune-logs")
    paths = []
    for seed in (0, 1):
        path = folder / f"seed{seed}.mcap"
        assert (
            main(
                [
                    "sim",
                    "--scenario",
                    "steady-drift",
                    "--duration",
                    "2",
                    "--seed",
                    str(seed),
                    "--log",
                    str(path),
                    "--json",
                ]
            )
            == 0
        )
        paths.append(path)
    return paths


@pytest.mark.slow
def test_a_sweep_of_8_settings_on_2_logs_runs_on_ray_with_2_workers_and_ranks_them(
    two_logs, tmp_path, capsys, monkeypatch
):
    import sttw_stack.app.tune as tune

    seen: list[list[str]] = []
    niceness: set[int] = set()
    progress_calls: list[int] = []
    real_progress = tune.run_on_ray

    def run_on_ray(trials, workers, address, progress):
        def spy(done, total, record):
            progress_calls.append(done)
            if len(seen) < 2:  # Ray is up: what do its processes listen on, at which priority do they run?
                pids = _descendants()
                seen.append(_listening_addresses(pids))
                niceness.update(_nice(pid) for pid in pids if b"ray::" in _cmdline(pid))
                niceness.discard(None)
            progress(done, total, record)

        assert workers == 2 and address is None
        return real_progress(trials, workers, address, spy)

    monkeypatch.setattr(tune, "run_on_ray", run_on_ray)
    noise = "0.3,1,3,10,30,100,300,1000"
    code = main(
        [
            "tune",
            "--grid",
            "estimator.name=ekf",
            "--grid",
            f"estimator.yaw_accel_noise_rad_s2_sqrt_hz={noise}",
            "--log",
            str(two_logs[0]),
            "--log",
            str(two_logs[1]),
            "--cost",
            "yaw_rate_estimate_rms",
            "--workers",
            "2",
            "--out",
            str(tmp_path / "r.csv"),
            "--out",
            str(tmp_path / "r.json"),
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "16/16 trials" in err and progress_calls == list(range(1, 17))
    # Ray's servers listened, and on loopback only.
    assert seen and all(seen) and all(addr in LOOPBACK for addrs in seen for addr in addrs), seen
    # The workers run at our priority (Ray's default nice 15 starves them on a shared machine).
    assert niceness == {os.getpriority(os.PRIO_PROCESS, 0)}, niceness
    # ... and every Ray process is gone once the sweep is over.
    assert not [pid for pid in _descendants() if b"ray" in _cmdline(pid)]

    doc = json.loads((tmp_path / "r.json").read_text())
    assert len(doc["trials"]) == 16 and not any(t["error"] for t in doc["trials"])
    assert {(t["setting_index"], t["target"]) for t in doc["trials"]} == {
        (i, p.name) for i in range(8) for p in two_logs
    }
    means = [r["mean_cost"] for r in doc["ranking"]]
    assert len(means) == 8 and means == sorted(means) and all(m > 0 for m in means)
    for row in doc["ranking"]:  # the mean is over both logs' trials of that setting
        trials = [
            t["costs"]["yaw_rate_estimate_rms"]
            for t in doc["trials"]
            if t["setting_index"] == row["setting_index"]
        ]
        assert row["mean_cost"] == pytest.approx(sum(trials) / 2, rel=1e-12)
    assert len(set(means)) > 1  # the noise density matters to the estimate
    with open(tmp_path / "r.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 16 and [int(r["rank"]) for r in rows] == sorted(int(r["rank"]) for r in rows)
    assert out.splitlines()[0].startswith("ranking by yaw_rate_estimate_rms")
    best = doc["ranking"][0]["setting"]["estimator.yaw_accel_noise_rad_s2_sqrt_hz"]
    assert f"estimator.yaw_accel_noise_rad_s2_sqrt_hz={best:g}" in out.splitlines()[2]


def test_a_trial_that_fails_is_a_record_with_its_error_not_an_exception():
    from sttw_stack.app.tune import Trial, run_trial

    target = targets_from([], ["steady-drift"], duration_s=0.1)[0]
    # Valid for the configuration parser; the EKF refuses the key when the run builds it.
    record = run_trial(Trial(0, 0, {"estimator.name": "ekf", "estimator.no_such_key": 1.0}, target))
    assert "no_such_key" in record["error"] and "\n" not in record["error"]
    assert record["survived"] is False and all(math.isnan(v) for v in record["costs"].values())
    assert rank([record], "yaw_rate_rms")[0].failures == [f"steady-drift: {record['error']}"]


def test_the_help_names_the_compiled_keys_as_the_code_has_them(capsys):
    # The help said "MPC weights ... are compiled" (they are runtime parameters) and left out the
    # RTI's iterations (max_iter, tol_pr, tol_du), solver options that build a new solver from the same
    # compiled library: it is generated from the code now.
    from sttw_stack.app.tune import compiled_keys, solver_option_keys

    assert main(["tune", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    assert set(solver_option_keys()) == {"controller.max_iter", "controller.tol_pr", "controller.tol_du"}
    assert not set(solver_option_keys()) & set(compiled_keys())
    assert ", ".join(solver_option_keys()) + " are the solver's options" in text
    assert "Compiled into the MPC's solver: " + ", ".join(compiled_keys()) + " and controller.model;" in text
    assert "Its weights and bounds, controller.mu, the estimator's keys" in text
