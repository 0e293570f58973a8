"""The paper's figures as PNG (``freesn eval localizer|filters|fusion --plot DIR``).

Matplotlib's object API on the Agg canvas (``matplotlib.figure.Figure``; no pyplot, no global
backend state, no display needed).  Every figure carries the numbers of the run it shows twice:
in its title (rounded, for people) and, exactly, as JSON in the PNG's ``freesn:numbers`` text
chunk (:func:`read_numbers`), so a test can check them against the run's JSON.

=========================== ===================================================================
:mod:`.sphere`              Fig. 13: localisation error over the sphere (polar plot)
:mod:`.filters`             Figs. 14 and 15: strut axis trajectories, Euler angles, the still
                            strut's variation while four others move
:mod:`.fusion`              Fig. 16: node marker position trajectories and Euler angles
=========================== ===================================================================
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from freesn_agent.errors import ConfigError

NUMBERS_KEY = "freesn:numbers"


def figure(width_in: float = 10.0, height_in: float = 5.0) -> Any:
    """A new Agg figure (``matplotlib.figure.Figure``), constrained layout."""
    try:
        from matplotlib.figure import Figure
    except ImportError:
        raise ConfigError(
            "--plot needs matplotlib, which is not installed: pip install 'freesn[plot]'"
        ) from None
    return Figure(figsize=(width_in, height_in), dpi=100, layout="constrained")


def out_dir(path: str | os.PathLike[str]) -> Path:
    """``--plot DIR``: created if missing; ``ConfigError`` if it cannot be."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--plot {p}: cannot create the directory ({exc.strerror})") from None
    return p


def save(fig: Any, path: Path, numbers: dict[str, Any]) -> Path:
    """Write ``fig`` as PNG at ``path`` with ``numbers`` (JSON) in its text chunk."""
    fig.savefig(path, format="png", metadata={NUMBERS_KEY: json.dumps(numbers, sort_keys=True)})
    return path


def read_numbers(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``numbers`` a figure was saved with (:func:`save`)."""
    from PIL import Image

    with Image.open(path) as im:
        text: dict[str, str] = getattr(im, "text", {})
    out: dict[str, Any] = json.loads(text[NUMBERS_KEY])
    return out


def fmt(x: float | None, digits: int = 2) -> str:
    """A number for a title: rounded, ``-`` for None/NaN."""
    if x is None or x != x:
        return "-"
    return f"{x:.{digits}f}"
