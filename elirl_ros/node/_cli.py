"""Output helpers shared by the ``record`` and ``replay`` executables (no ROS imports)."""

import json
from typing import Callable, Mapping, Optional


def event_printer(json_lines: bool) -> Callable[..., None]:
    """
    Return ``say(event, text, **fields)``, the executables' one output channel.

    With ``json_lines`` every call prints one JSON object ``{"event": event,
    **fields}``; otherwise it prints ``text`` (nothing when ``text`` is None or
    empty). Lines are flushed at once, so a parent process can follow them.
    """
    def say(event: str, text: Optional[str], **fields) -> None:
        if json_lines:
            print(json.dumps({'event': event, **fields}), flush=True)
        elif text:
            print(text, flush=True)
    return say


def counts_text(head: str, counts: Mapping[str, int]) -> str:
    """Return ``head`` followed by one ``topic  count`` line per topic."""
    return '\n'.join([head] + [f'  {t:40} {n:6d}' for t, n in counts.items()])
