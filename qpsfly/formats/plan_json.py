"""``plan.json``: the project's own plan file (layout: :meth:`qpsfly.plan.Plan.to_dict`)."""

from __future__ import annotations

import json
from pathlib import Path

from qpsfly.fileio import write_text_atomic
from qpsfly.plan import Plan, PlanError

__all__ = ["read_plan", "write_plan"]


def write_plan(plan: Plan, path: str | Path) -> None:
    """Write plan.json atomically (a partial file never replaces a good one)."""
    write_text_atomic(path, json.dumps(plan.to_dict(), indent=2, allow_nan=False) + "\n",
                      PlanError, "plan")


def read_plan(path: str | Path) -> Plan:
    """Read plan.json; a one-line :class:`PlanError` on any problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise PlanError(f"{path}: plan file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise PlanError(f"{path}: cannot read plan ({exc})") from None
    except json.JSONDecodeError as exc:
        raise PlanError(f"{path}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(data, dict):
        raise PlanError(f"{path}: plan must be a JSON object")
    return Plan.from_dict(data, where=str(path))
