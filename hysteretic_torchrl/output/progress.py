"""Progress on stderr: tqdm bars, and one-line notices that keep the bars intact."""

from __future__ import annotations

import sys

PROGRESS_FORMAT = (
    "{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}{postfix}]"
)


def announce(line: str) -> None:
    """A line on stderr above the progress bars (tqdm's write keeps a bar intact)."""
    from tqdm.auto import tqdm

    tqdm.write(line, file=sys.stderr)


def progress_bar(total: int, desc: str, enabled: bool = True):
    """A tqdm bar on stderr (a silent stand-in when ``enabled`` is False)."""
    from tqdm.auto import tqdm

    return tqdm(
        total=total,
        desc=desc,
        disable=not enabled,
        bar_format=PROGRESS_FORMAT,
        mininterval=0.5,
        leave=True,
    )
