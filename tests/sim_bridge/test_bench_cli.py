"""``sttw bench stack``: the compute table a robot owner reads, from a real run of the stack's control
path."""

from __future__ import annotations

import json

from sttw_stack.app.cli import main
from sttw_stack.loop.control_loop import COMPUTE_PARTS


def test_bench_stack_reports_every_part_of_the_period_and_a_verdict(capsys):
    assert main(["bench", "stack", "--duration", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    compute = out["compute"]
    assert out["survived"] and compute["period_ms"] == 20.0 and compute["periods"] == 50
    for part in (*COMPUTE_PARTS, "total", "simulator"):
        c = compute[part]
        assert 0.0 <= c["p50_ms"] <= c["p99_ms"] <= c["max_ms"] * 1.01, (part, c)
    # the MPC and the EKF do real work every period; the simulator runs (in process) but is not in the total
    assert compute["controller"]["p50_ms"] > 0.1 and compute["estimator"]["p50_ms"] > 0.1
    assert compute["simulator"]["p50_ms"] > 0.1
    assert compute["total"]["max_ms"] >= max(compute[p]["max_ms"] for p in COMPUTE_PARTS) * 0.99
    assert out["fits"] == (compute["total"]["p99_ms"] <= 0.5 * compute["period_ms"])


def test_bench_stack_text_and_bad_input(capsys):
    assert main(["bench", "stack", "--duration", "0.5"]) == 0
    text = capsys.readouterr().out
    assert "compute per 20 ms period" in text and "total" in text and "of the period" in text
    assert main(["bench", "stack", "--duration", "0"]) == 2
    assert "--duration: expected a positive number" in capsys.readouterr().err
    assert main(["bench", "stack", "--duration", "nan"]) == 2
    assert "expected a finite number" in capsys.readouterr().err
