"""What `sloshplan batch` shows while it runs: a rich bar on a terminal, plain lines otherwise."""

from __future__ import annotations

import logging
from typing import Any, Callable, Mapping

logger = logging.getLogger(__name__)


def _describe(row: Mapping[str, Any]) -> str:
    """'name: status ...' for one finished scene."""
    parts = [f"{row['scene']}: {row['status']}"]
    if row.get("t_end_s") is not None:
        parts.append(f"t_end {row['t_end_s']:.4f} s")
    if row.get("wall_s") is not None and row["status"] != "skipped":
        parts.append(f"wall {row['wall_s']:.1f} s")
    if row.get("message") and row["status"] not in ("planned", "skipped"):
        parts.append(f"({row['message']})")
    return " ".join(parts)


class PlainProgress:
    """One line per finished scene, e.g. for logs and CI (`echo` defaults to print)."""

    def __init__(self, echo: Callable[[str], None] = print) -> None:
        self.echo = echo

    def start(self, total: int, to_plan: int, label: str) -> None:
        self.echo(f"batch: {total} scene file(s), {to_plan} to plan, on {label}")

    def row(self, row: Mapping[str, Any], counts: Mapping[str, int]) -> None:
        self.echo(f"[{counts['done']}/{counts['total']}] {_describe(row)}")

    def stop(self) -> None:
        pass


class RichProgress:
    """A progress bar: scenes done / failed / running, elapsed and ETA; a line per finished scene."""

    def __init__(self, console: Any) -> None:
        from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn,
                                   TimeElapsedColumn, TimeRemainingColumn)

        self.console = console
        self.progress = Progress(
            TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
            TextColumn("[green]{task.fields[ok]} ok[/] [red]{task.fields[failed]} failed[/] "
                       "[cyan]{task.fields[running]} running[/]"),
            TimeElapsedColumn(), TextColumn("ETA"), TimeRemainingColumn(),
            console=console, transient=False)
        self.task: Any = None

    def start(self, total: int, to_plan: int, label: str) -> None:
        self.console.print(f"batch: {total} scene file(s), {to_plan} to plan, on {label}", highlight=False)
        self.progress.start()
        self.task = self.progress.add_task("scenes", total=total, ok=0, failed=0, running=0)

    def row(self, row: Mapping[str, Any], counts: Mapping[str, int]) -> None:
        from rich.markup import escape

        color = "green" if row["status"] in ("planned", "skipped") else "red"
        self.progress.console.print(f"  [{color}]{escape(_describe(row))}[/]", highlight=False)
        self.progress.update(self.task, completed=counts["done"], ok=counts["ok"], failed=counts["failed"],
                             running=counts["running"])

    def stop(self) -> None:
        self.progress.stop()
