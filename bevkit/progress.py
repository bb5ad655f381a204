"""Progress bars (tqdm) that stay quiet when asked to, or when output is not a terminal."""
from __future__ import annotations

from tqdm.auto import tqdm


def progress_bar(total: int, desc: str, unit: str = "it", initial: int = 0, enabled: bool = True) -> tqdm:
    return tqdm(total=total, initial=initial, desc=desc, unit=unit, dynamic_ncols=True,
                disable=(not enabled) or None,  # None: tqdm hides itself off a terminal
                smoothing=0.1)
