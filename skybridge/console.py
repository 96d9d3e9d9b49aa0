"""How every command ends badly: one red line on stderr, exit status 2 for bad input and 1 for
a service that failed while it ran (so a container's restart policy sees it)."""

from __future__ import annotations

from rich.console import Console

EXIT_FAILED, EXIT_BAD_INPUT = 1, 2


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
