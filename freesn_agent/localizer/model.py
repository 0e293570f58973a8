"""Run-time localizer: inference (onnxruntime or numpy, never torch) + post-processing.

    loc = Localizer.load()                      # the shipped models/localizer.onnx, 1 thread
    det = loc.locate(readings_42x3_T, dead_mask=None)
    det.p_n (n, 3) unit vectors in the node frame, det.score (n,) existence C_k

**Backends** (``backend=``, agent config ``[localizer] backend``): ``"onnxruntime"`` runs the file
with onnxruntime (one intra-op thread by default); ``"numpy"`` runs the same file with
:mod:`.numpy_backend` (numpy only: for 32-bit ARM, where onnxruntime has no wheel); ``"auto"``
(default) takes onnxruntime when it is installed and numpy otherwise.  Both read the same
``.onnx`` file, check the same metadata and sidecar hash, and agree to 1e-5
(``tests/test_localizer_backends.py``).  onnxruntime is imported only when it is used.

**Refinement** (``refiner=``, :mod:`.refine`): an optional physics stage after NMS that refits each
detection on a shipped response model and keeps the network's answer when the fit does not hold;
``search=`` (:mod:`.residual`) then looks for arrays the network missed in the field the refined
arrays leave over; ``strut_tables=`` (:mod:`.strut_tables`) refines an identified strut's array
with that strut's calibrated table (the node tells the localizer its tracks' identities with
:meth:`Localizer.identify`).

**Close pairs** (``pairs=``, :mod:`.pairs`): without the refiner, a frame with two detections
closer than ``pair_deg`` (65°) gets a joint physics fit of its arrays, and the arrays of such a
pair take the fitted ``p_n`` where the fit holds — against the network's error along the line
between two close arrays (issue 13).  Off in :meth:`Localizer.load` (the lab measures the network
alone through it); on in the node agent (``[localizer] pair_refit``, default true:
:func:`.options.load_localizer`, :func:`.options.with_pairs`).

The model file carries its metadata as JSON in the ONNX ``metadata_props`` under the key
:data:`META_KEY` (normalisation, grid digest, training-set description, seed, metrics, a sha256 of
the weights); ``models/localizer.json`` next to it repeats that and adds the sha256 of the ONNX
file.  Loading refuses, with a message saying why: a model for a different grid (digest), a
feature layout it does not know, or a sidecar whose hash does not match the file.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError
from ..grid import grid
from .features import N_FEATURES, Normalisation, check_mask, check_readings, features
from .pairs import PairRefit
from .postprocess import DEFAULT_MIN_ANGLE, DEFAULT_THRESHOLD, Detections, decode

F64 = NDArray[np.float64]

META_KEY = "freesn_localizer"
META_FORMAT = 1
FEATURE_LAYOUT = "vertex-frame-asinh9+alive3+type2"

#: the shipped model; ``FREESN_LOCALIZER_MODEL`` overrides it
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "localizer.onnx"


def default_model_path() -> Path:
    """``$FREESN_LOCALIZER_MODEL``, else the shipped model: package data of the agent,
    ``freesn_agent/models/localizer.onnx`` (in the wheel; in a checkout ``models/`` links there,
    so ``freesn train localizer`` writes where the agent loads from)."""
    env = os.environ.get("FREESN_LOCALIZER_MODEL")
    return Path(env) if env else Path(__file__).resolve().parents[1] / "models" / "localizer.onnx"


def sidecar_path(path: str | Path) -> Path:
    return Path(path).with_suffix(".json")


def file_sha256(path: str | Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def check_metadata(meta: dict[str, Any], source: str) -> None:
    """Raise :class:`ConfigError` when ``meta`` does not describe a model this code can run."""
    if meta.get("format") != META_FORMAT:
        raise ConfigError(f"{source}: metadata format {meta.get('format')!r} != {META_FORMAT}")
    digest = grid().digest()
    if meta.get("grid_digest") != digest:
        raise ConfigError(
            f"{source}: model was trained for grid {meta.get('grid_digest')!r} "
            f"({meta.get('grid_version')}), this runtime's grid is {digest!r}: retrain the model "
            "(freesn train localizer) for this sensor layout"
        )
    if meta.get("feature_layout") != FEATURE_LAYOUT or meta.get("n_features") != N_FEATURES:
        raise ConfigError(
            f"{source}: feature layout {meta.get('feature_layout')!r}/{meta.get('n_features')} "
            f"differs from this runtime's {FEATURE_LAYOUT!r}/{N_FEATURES}"
        )
    if "normalisation" not in meta:
        raise ConfigError(f"{source}: metadata has no 'normalisation'")
    Normalisation.from_dict(meta["normalisation"])


BACKENDS = ("auto", "onnxruntime", "numpy")


def have_onnxruntime() -> bool:
    """Whether onnxruntime can be imported (installed and loadable on this platform)."""
    try:
        import onnxruntime  # noqa: F401
    except Exception:  # not installed, or a wheel whose native library does not load here
        return False
    return True


def resolve_backend(backend: str) -> str:
    """``"auto"`` → ``"onnxruntime"`` if installed else ``"numpy"``; ConfigError if unknown or
    if onnxruntime is asked for and missing."""
    if backend not in BACKENDS:
        raise ConfigError(f"localizer backend {backend!r} is not one of {', '.join(BACKENDS)}")
    if backend == "auto":
        return "onnxruntime" if have_onnxruntime() else "numpy"
    if backend == "onnxruntime" and not have_onnxruntime():
        raise ConfigError(
            'localizer backend "onnxruntime": onnxruntime is not installed (no wheel for this '
            'platform?); use backend = "numpy" or "auto"'
        )
    return backend


class Engine(Protocol):
    """What a backend offers: the network on features ``(B, 80, 14)`` → ``(B, 80, 4)``."""

    name: str
    input_shape: list[Any]
    metadata: dict[str, str]  # the file's metadata_props

    def run(self, x: NDArray[np.float32]) -> NDArray[np.float32]: ...


class OrtEngine:
    """onnxruntime session (CPU provider, sequential, ``threads`` intra-op threads)."""

    name = "onnxruntime"

    def __init__(self, path: Path, threads: int) -> None:
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ConfigError(f"{path}: cannot load ONNX model: {exc}") from None
        inp = self.session.get_inputs()
        if len(inp) != 1:
            raise ConfigError(f"{path}: model has {len(inp)} inputs, expected 1")
        self.input_name = str(inp[0].name)
        self.input_shape: list[Any] = list(inp[0].shape)
        props = self.session.get_modelmeta().custom_metadata_map
        self.metadata: dict[str, str] = dict(props)

    def run(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        out: NDArray[np.float32] = self.session.run(None, {self.input_name: x})[0]
        return out


class NumpyEngine:
    """The same graph run by :mod:`.numpy_backend` (numpy only)."""

    name = "numpy"

    def __init__(self, path: Path) -> None:
        from .numpy_backend import load_graph

        try:
            self.graph, self.metadata = load_graph(path.read_bytes())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{path}: cannot load ONNX model (numpy backend): {exc}") from None
        self.input_shape = self.graph.input_shape

    def run(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        return self.graph.run(x)


def open_engine(path: Path, backend: str = "auto", threads: int = 1) -> Engine:
    """The inference engine for ``path`` on ``backend`` (:func:`resolve_backend`)."""
    name = resolve_backend(backend)
    if name == "onnxruntime":
        return OrtEngine(path, threads)
    return NumpyEngine(path)


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The JSON metadata stored in the ONNX file's ``metadata_props`` (no onnxruntime needed)."""
    from .onnx_proto import parse_model

    try:
        props = parse_model(Path(path).read_bytes()).metadata
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{path}: cannot load ONNX model: {exc}") from None
    return _meta_of(props, str(path))


def _meta_of(props: dict[str, str], source: str) -> dict[str, Any]:
    if META_KEY not in props:
        raise ConfigError(f"{source}: no '{META_KEY}' metadata; not a FreeSN localizer model")
    try:
        meta: dict[str, Any] = json.loads(props[META_KEY])
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{source}: metadata is not JSON: {exc}") from None
    return meta


@dataclass
class Localizer:
    """A loaded localizer model.  Build with :meth:`load`."""

    engine: Engine
    meta: dict[str, Any]
    norm: Normalisation
    path: Path
    threshold: float = DEFAULT_THRESHOLD
    min_angle: float = DEFAULT_MIN_ANGLE
    refiner: Any = None  # a .refine.Refiner, or None: the network's answer as it is
    search: Any = None  # a .residual.ResidualSearch (needs the refiner), or None
    strut_tables: Any = None  # a .strut_tables.StrutTables, or None: the refiner's model
    identities: tuple[Any, ...] = ()  # (p_n (3,), strut_id, side) of identified tracks
    pairs: PairRefit | None = None  # close-pair refit (.pairs) when there is no refiner

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        threads: int = 1,
        threshold: float = DEFAULT_THRESHOLD,
        min_angle_deg: float = math.degrees(DEFAULT_MIN_ANGLE),
        check_sidecar: bool = True,
        backend: str = "auto",
        refiner: Any = None,
        search: Any = None,
        strut_tables: Any = None,
        pair_deg: float = 0.0,
    ) -> Localizer:
        """Load ``path`` (default: the shipped model) on ``backend`` with ``threads`` threads.

        ``threshold`` on C_k (paper: 0.9), ``min_angle_deg`` for NMS (45°; the paper's 55°:
        :mod:`.postprocess` says why not).  When a sidecar ``<path>.json`` exists and
        ``check_sidecar``, its ``onnx_sha256`` must match the file.
        ``threads`` applies to onnxruntime (numpy: set ``OPENBLAS_NUM_THREADS``).
        ``pair_deg`` > 0: refit arrays closer than this (deg) when there is no ``refiner``
        (:mod:`.pairs`, 65° the agent's; the shipped response model, loaded on first use);
        0 (default): the network alone.
        """
        p = Path(path) if path is not None else default_model_path()
        if not p.is_file():
            raise ConfigError(f"localizer model {p} not found (train one: freesn train localizer)")
        if threads < 1:
            raise ConfigError(f"threads must be >= 1, got {threads}")
        if not 0.0 < threshold < 1.0:
            raise ConfigError(f"threshold must lie in (0, 1), got {threshold}")
        engine = open_engine(p, backend, threads)
        meta = _meta_of(engine.metadata, str(p))
        check_metadata(meta, str(p))
        side = sidecar_path(p)
        if check_sidecar and side.is_file():
            try:
                sc = json.loads(side.read_text())
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{side}: not JSON: {exc}") from None
            want = sc.get("onnx_sha256")
            if want is not None and want != file_sha256(p):
                raise ConfigError(
                    f"{side}: onnx_sha256 {want[:12]}… does not match {p.name}: the sidecar "
                    "describes a different model file"
                )
        shape = engine.input_shape
        if len(shape) != 3 or list(shape[-2:]) != [80, N_FEATURES]:
            raise ConfigError(f"{p}: model input {shape} is not (B, 80, {N_FEATURES})")
        return cls(
            engine=engine,
            meta=meta,
            norm=Normalisation.from_dict(meta["normalisation"]),
            path=p,
            threshold=threshold,
            min_angle=float(np.deg2rad(min_angle_deg)),
            refiner=refiner,
            search=search,
            strut_tables=strut_tables,
            pairs=PairRefit(pair_deg=pair_deg) if pair_deg > 0.0 and refiner is None else None,
        )

    @property
    def backend(self) -> str:
        return self.engine.name

    def raw(self, readings: ArrayLike, dead_mask: ArrayLike | None = None) -> NDArray[np.float32]:
        """Network output ``(B, 80, 4)`` = ``[C_k, μ_k]`` for readings ``(B, 42, 3)``."""
        r = check_readings(readings, batch=True)
        m = check_mask(dead_mask, r.shape[0])
        x, _ = features(r, m, self.norm)
        return self.engine.run(x)

    def locate(self, readings: ArrayLike, dead_mask: ArrayLike | None = None) -> Detections:
        """Magnet arrays in one frame.

        ``readings`` ``(42, 3)`` tesla in the sensor frames (NaN = no value); ``dead_mask``
        ``(42,)`` bool, True = sensor dead/clipped per the HAL.  Raises ConfigError on bad shapes.
        """
        r = check_readings(readings, batch=False)
        m = check_mask(dead_mask, 1)
        x, alive = features(r, m, self.norm)
        det = decode(self.engine.run(x)[0], self.threshold, self.min_angle)
        return self._refine(r[0], alive[0], det)

    def detect(self, readings: F64, dead: NDArray[np.bool_]) -> Detections:
        """Network + post-processing of one frame ``(42, 3)`` without refinement (the residual
        search's proposals; inputs already checked)."""
        x, _ = features(readings[None], dead[None], self.norm)
        return decode(self.engine.run(x)[0], self.threshold, self.min_angle)

    def identify(self, identities: Any) -> None:
        """The node's identified tracks, ``[(p_n (3,), strut_id, side)]``, for the next frames'
        per-strut refinement tables (``strut_tables``; nominal for the others)."""
        self.identities = tuple(identities)

    def _refine(self, r: F64, alive: NDArray[np.bool_], det: Detections) -> Detections:
        if self.refiner is None:
            return det if self.pairs is None or len(det) < 2 else self.pairs.apply(r, alive, det)
        if len(det) == 0:
            return det
        models = None
        if self.strut_tables is not None and self.identities:
            models = self.strut_tables.models_for(det.p_n, self.identities)
        out: Detections = self.refiner.refine(r, alive, det, models)
        if self.search is not None:
            out = self.search.extend(self.detect, r, alive, det, out, models)[0]
        return out

    def locate_batch(
        self, readings: ArrayLike, dead_mask: ArrayLike | None = None
    ) -> list[Detections]:
        """:meth:`locate` for ``(B, 42, 3)`` readings and ``(B, 42)`` / ``(42,)`` masks."""
        r = check_readings(readings, batch=True)
        m = check_mask(dead_mask, r.shape[0])
        x, alive = features(r, m, self.norm)
        out = self.engine.run(x)
        dets = [decode(o, self.threshold, self.min_angle) for o in out]
        return [self._refine(r[i], alive[i], d) for i, d in enumerate(dets)]
