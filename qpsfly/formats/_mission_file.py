"""Helpers shared by the mission-file formats (WPL, QGroundControl .plan)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from qpsfly.fileio import write_text_atomic
from qpsfly.plan import Plan
from qpsfly.protocol.mission_items import MissionCodecError, MissionItem, plan_to_items


def items_of(plan_or_items: Plan | Sequence[MissionItem], kw: dict) -> list[MissionItem]:
    if isinstance(plan_or_items, Plan):
        return plan_to_items(plan_or_items, **kw)
    if kw:
        raise MissionCodecError(f"options {sorted(kw)} only apply when writing a Plan")
    items = list(plan_or_items)
    for i, it in enumerate(items):
        if not isinstance(it, MissionItem):
            raise MissionCodecError(f"item {i} is a {type(it).__name__}, not a MissionItem")
    return items


def write_mission_file(path: Path, text: str) -> None:
    write_text_atomic(path, text, MissionCodecError, "mission file")


def read_mission_text(path: Path, what: str) -> str:
    try:
        return path.read_text()
    except FileNotFoundError:
        raise MissionCodecError(f"{path}: {what} file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise MissionCodecError(f"{path}: cannot read {what} file ({exc})") from None


def check_sequence(items: list[MissionItem], where: str) -> None:
    if not items:
        raise MissionCodecError(f"{where}: no mission items")
    for i, it in enumerate(items):
        if it.seq != i:
            raise MissionCodecError(f"{where}: item {i} has seq {it.seq} (expected {i})")
