"""Per-strut response tables for the refinement: an identified strut's own, calibrated field.

The shipped response model (``models/response.npz``) is the *nominal* array; every real strut
differs a little (magnet remanence and placement, the height offset of its lifter: the lab's
``freesn_sim.variation.StrutVariation``), and on the evaluation frames refining with the strut's
own table halves the error (``models/localizer.json``: hybrid 0.10° vs hybrid_nominal 0.33° with
one array).  Once the node has identified a track (paper Sec. III-C: the decoded bits, or the
coordinator's assignment) it knows which strut and side the array belongs to, and
:class:`StrutTables` gives the refinement that strut's table when one was calibrated, the nominal
one (None) otherwise.

Files: a directory of response files (:class:`~.response_model.ResponseModel`, usually unfolded:
a real strut is not symmetric) named ``strut-<id>-<lower|upper>.npz``; the agent looks in
``<state directory>/struts/`` (:func:`.options.strut_tables_dir`).  A table is read the first
time its strut is seen and kept; a missing file is remembered as missing (no file system call
per frame).  A file that does not load is one :class:`~freesn_agent.errors.ConfigError`.

A node whose shell was self-calibrated (:mod:`.shell_cal`) gives its ``correction`` — its own
table minus the nominal one, ``(n_gap, n_theta, n_phi, 3)`` T — and it is added to every table
read from the directory (tables given in ``tables`` are used as they are): a strut's variation
and the node's shell are nearly independent corrections of the nominal field.  A strut whose
array moved in its holder is re-calibrated by :mod:`.array_cal` (its table rewritten).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..ids import Side
from .response_model import ResponseModel

F64 = NDArray[np.float64]

#: a detection belongs to an identified track when it lies within this angle of it (the tracker
#: follows arrays frame to frame at 20 Hz; arrays are ≥ 55° apart)
MATCH_DEG = 10.0


def table_name(strut_id: int, side: Side | int) -> str:
    """File name of one strut side's table: ``strut-<id>-<lower|upper>.npz``."""
    return f"strut-{int(strut_id)}-{Side(int(side)).name.lower()}.npz"


class StrutTables:
    """Calibrated tables by ``(strut_id, side)``: from ``directory`` (module docstring) and/or
    given in ``tables``."""

    def __init__(
        self,
        directory: str | Path | None = None,
        tables: dict[tuple[int, int], ResponseModel] | None = None,
        match_deg: float = MATCH_DEG,
        correction: NDArray[np.float32] | None = None,
    ) -> None:
        self.directory = Path(directory) if directory is not None else None
        self.correction = correction
        self._cache: dict[tuple[int, int], ResponseModel | None] = {
            (int(k[0]), int(k[1])): v for k, v in (tables or {}).items()
        }
        self._cos = math.cos(math.radians(match_deg))

    def get(self, strut_id: int, side: Side | int) -> ResponseModel | None:
        """The table of one strut side, or None when it was not calibrated."""
        key = (int(strut_id), int(side))
        if key not in self._cache:
            path = None if self.directory is None else self.directory / table_name(*key)
            m = ResponseModel.load(path) if path is not None and path.is_file() else None
            if m is not None and self.correction is not None:
                m = _corrected(m, self.correction, path)
            self._cache[key] = m
        return self._cache[key]

    def models_for(
        self, p_n: F64, identities: Iterable[tuple[Any, int | None, Any]]
    ) -> list[ResponseModel | None] | None:
        """Per detection ``p_n (n, 3)``: the table of the identified track within
        :data:`MATCH_DEG` (nearest), or None; None overall when no detection has one.
        ``identities``: ``(p_n (3,), strut_id, side)`` of the node's tracks."""
        ids = [(np.asarray(p, dtype=np.float64), s, sd) for p, s, sd in identities]
        ids = [x for x in ids if x[1] is not None and x[2] is not None]
        if not ids or len(p_n) == 0:
            return None
        P = np.stack([x[0] for x in ids])
        cos = p_n @ P.T  # (n, m)
        j = np.argmax(cos, axis=1)
        out: list[ResponseModel | None] = []
        for i, jj in enumerate(j.tolist()):
            if cos[i, jj] < self._cos:
                out.append(None)
                continue
            _, sid, side = ids[jj]
            out.append(self.get(int(sid), int(side)))
        return out if any(m is not None for m in out) else None


def _corrected(m: ResponseModel, corr: NDArray[np.float32], path: Any) -> ResponseModel:
    """``m`` plus the node's shell correction (module docstring), unfolded."""
    if corr.shape != m.values.shape:
        from ..errors import ConfigError

        raise ConfigError(
            f"{path}: table shape {m.values.shape} differs from the node's shell correction "
            f"{corr.shape}"
        )
    return m.with_values(m.values + corr, meta={**m.meta, "node_shell_correction": True})
