"""How every command ends badly: one red line on stderr, exit status 2 for bad input and 1 for
a service that failed while it ran (so a container's restart policy sees it); and how a long
one shows its progress."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Protocol

from rich.console import Console
from rich.progress import BarColumn, Progress, TaskProgressColumn, TextColumn, TimeRemainingColumn

EXIT_FAILED, EXIT_BAD_INPUT = 1, 2


class Service(Protocol):
    """A bus service's loop: ``serve()`` runs until the service is stopped; ``counts`` says
    what it did."""

    counts: dict[str, int]

    def serve(self) -> None: ...


def error(console: Console, message: object) -> int:
    """Print ``error: message`` on ``console`` and return :data:`EXIT_BAD_INPUT`."""
    _say(console, message)
    return EXIT_BAD_INPUT


def failed(console: Console, message: object) -> int:
    """Print ``error: message`` for a service that failed while it ran; return
    :data:`EXIT_FAILED`."""
    _say(console, message)
    return EXIT_FAILED


def _say(console: Console, message: object) -> None:
    console.print(f"[red]error:[/red] {message}", highlight=False, soft_wrap=True)


def serve_until_stopped(console: Console, name: str, what: str, service: Service) -> int:
    """Run ``service`` until it is stopped, then print ``name: <counts>`` and return 0; a
    crash is a failure (:data:`EXIT_FAILED`: the caller's stack then takes its token away)."""
    try:
        service.serve()
    except Exception as exc:  # a bug: the service must not linger as if it served
        return failed(console, f"{name}: the {what} stopped: {type(exc).__name__}: {exc}")
    console.print(f"{name}: " + ", ".join(f"{v} {k}" for k, v in service.counts.items()))
    return 0


@contextlib.contextmanager
def progress_bar(console: Console, description: str) -> Iterator[Callable[[int, int], None]]:
    """A progress bar on ``console`` while the block works, gone when it is done; yields the
    ``on_progress(done, total)`` to give the work."""
    columns = (TextColumn(description), BarColumn(), TaskProgressColumn(), TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as progress:
        task = progress.add_task(description, total=None)
        yield lambda done, total: progress.update(task, completed=done, total=total)
