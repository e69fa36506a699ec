"""Check reports: named pass / fail / warn / skip results with a one-line detail each.

Shared by the bring-up check (``sttw check``, :mod:`drivers.bringup.check`) and the pre-arm checks
that ``sttw run`` runs before arming (:mod:`drivers.bringup.prearm`, :mod:`sttw_stack.app.run`): one
report type, printed as a table or as JSON, so both read alike.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any, Literal

Status = Literal["pass", "fail", "warn", "skip"]


@dataclass(frozen=True)
class CheckResult:
    """One line of the report: ``name``, ``status`` ("pass", "fail", "warn": ran, not a failure, worth a
    look; "skip") and a one-line ``detail``."""

    name: str
    status: Status
    detail: str


@dataclass
class CheckReport:
    """Every check in the order it ran."""

    checks: list[CheckResult] = field(default_factory=list)

    def add(self, name: str, ok: bool | None, detail: str) -> None:
        """Append a check: ``ok`` True -> pass, False -> fail, None -> skip."""
        self.checks.append(CheckResult(name, "skip" if ok is None else ("pass" if ok else "fail"), detail))

    def warn(self, name: str, detail: str) -> None:
        """Append a warning: not a failure (the report still passes), printed as WARN."""
        self.checks.append(CheckResult(name, "warn", detail))

    @property
    def passed(self) -> bool:
        """Every check that ran passed (skipped ones do not count)."""
        return all(c.status != "fail" for c in self.checks)

    @property
    def exit_code(self) -> int:
        return 0 if self.passed else 1

    def failures(self) -> list[str]:
        """One line per failed check, ``"name: detail"`` (the reasons a refusal prints)."""
        return [f"{c.name}: {c.detail}" for c in self.checks if c.status == "fail"]

    def by_name(self, name: str) -> CheckResult:
        return next(c for c in self.checks if c.name == name)

    def to_dict(self) -> dict[str, Any]:
        return {"checks": [asdict(c) for c in self.checks], "passed": self.passed}

    def table(self) -> str:
        """The report as a text table: check, status, detail."""
        rows = [("check", "status", "detail")] + [(c.name, c.status.upper(), c.detail) for c in self.checks]
        w0 = max(len(r[0]) for r in rows)
        w1 = max(len(r[1]) for r in rows)
        lines = [f"{a:<{w0}}  {b:<{w1}}  {c}" for a, b, c in rows]
        lines.insert(1, f"{'-' * w0}  {'-' * w1}  {'-' * 6}")
        fails = sum(c.status == "fail" for c in self.checks)
        skips = sum(c.status == "skip" for c in self.checks)
        warns = sum(c.status == "warn" for c in self.checks)
        lines.append(
            f"{'PASSED' if self.passed else 'FAILED'}: {len(self.checks) - fails - skips - warns} passed, "
            f"{fails} failed, " + (f"{warns} warned, " if warns else "") + f"{skips} skipped"
        )
        return "\n".join(lines)
