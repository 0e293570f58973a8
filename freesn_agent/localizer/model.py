"""Run-time localizer: ONNX inference (onnxruntime only, never torch) + post-processing.

    loc = Localizer.load()                      # the shipped models/localizer.onnx, 1 thread
    det = loc.locate(readings_42x3_T, dead_mask=None)
    det.p_n (n, 3) unit vectors in the node frame, det.score (n,) existence C_k

The model file carries its metadata as JSON in the ONNX ``metadata_props`` under the key
:data:`META_KEY` (normalisation, grid digest, training-set description, seed, metrics, a sha256 of
the weights); ``models/localizer.json`` next to it repeats that and adds the sha256 of the ONNX
file.  Loading refuses, with a message saying why: a model for a different grid (digest), a
feature layout it does not know, or a sidecar whose hash does not match the file.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort
from numpy.typing import ArrayLike, NDArray

from ..errors import ConfigError
from ..grid import grid
from .features import N_FEATURES, Normalisation, check_mask, check_readings, features
from .postprocess import DEFAULT_MIN_ANGLE, DEFAULT_THRESHOLD, Detections, decode

META_KEY = "freesn_localizer"
META_FORMAT = 1
FEATURE_LAYOUT = "vertex-frame-asinh9+alive3+type2"

#: the shipped model; ``FREESN_LOCALIZER_MODEL`` overrides it
DEFAULT_MODEL = Path(__file__).resolve().parents[2] / "models" / "localizer.onnx"


def default_model_path() -> Path:
    env = os.environ.get("FREESN_LOCALIZER_MODEL")
    return Path(env) if env else DEFAULT_MODEL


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


def read_metadata(path: str | Path) -> dict[str, Any]:
    """The JSON metadata stored in the ONNX file's ``metadata_props`` (via onnxruntime)."""
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    try:
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        raise ConfigError(f"{path}: cannot load ONNX model: {exc}") from None
    return _meta_of(sess, str(path))


def _meta_of(sess: ort.InferenceSession, source: str) -> dict[str, Any]:
    props = sess.get_modelmeta().custom_metadata_map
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

    session: ort.InferenceSession
    meta: dict[str, Any]
    norm: Normalisation
    path: Path
    threshold: float = DEFAULT_THRESHOLD
    min_angle: float = DEFAULT_MIN_ANGLE

    @classmethod
    def load(
        cls,
        path: str | Path | None = None,
        threads: int = 1,
        threshold: float = DEFAULT_THRESHOLD,
        min_angle_deg: float = 55.0,
        check_sidecar: bool = True,
    ) -> Localizer:
        """Load ``path`` (default: the shipped model) with ``threads`` intra-op threads.

        ``threshold`` on C_k (paper: 0.9), ``min_angle_deg`` for NMS (paper: 55°).  When a sidecar
        ``<path>.json`` exists and ``check_sidecar``, its ``onnx_sha256`` must match the file.
        """
        p = Path(path) if path is not None else default_model_path()
        if not p.is_file():
            raise ConfigError(f"localizer model {p} not found (train one: freesn train localizer)")
        if threads < 1:
            raise ConfigError(f"threads must be >= 1, got {threads}")
        if not 0.0 < threshold < 1.0:
            raise ConfigError(f"threshold must lie in (0, 1), got {threshold}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        try:
            sess = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own exception types
            raise ConfigError(f"{p}: cannot load ONNX model: {exc}") from None
        meta = _meta_of(sess, str(p))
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
        inputs = sess.get_inputs()
        if len(inputs) != 1 or inputs[0].shape[-2:] != [80, N_FEATURES]:
            raise ConfigError(f"{p}: model input {inputs[0].shape} is not (B, 80, {N_FEATURES})")
        return cls(
            session=sess,
            meta=meta,
            norm=Normalisation.from_dict(meta["normalisation"]),
            path=p,
            threshold=threshold,
            min_angle=float(np.deg2rad(min_angle_deg)),
        )

    @property
    def input_name(self) -> str:
        return str(self.session.get_inputs()[0].name)

    def raw(self, readings: ArrayLike, dead_mask: ArrayLike | None = None) -> NDArray[np.float32]:
        """Network output ``(B, 80, 4)`` = ``[C_k, μ_k]`` for readings ``(B, 42, 3)``."""
        r = check_readings(readings, batch=True)
        m = check_mask(dead_mask, r.shape[0])
        x, _ = features(r, m, self.norm)
        out: NDArray[np.float32] = self.session.run(None, {self.input_name: x})[0]
        return out

    def locate(self, readings: ArrayLike, dead_mask: ArrayLike | None = None) -> Detections:
        """Magnet arrays in one frame.

        ``readings`` ``(42, 3)`` tesla in the sensor frames (NaN = no value); ``dead_mask``
        ``(42,)`` bool, True = sensor dead/clipped per the HAL.  Raises ConfigError on bad shapes.
        """
        r = check_readings(readings, batch=False)
        m = check_mask(dead_mask, 1)
        x, _ = features(r, m, self.norm)
        out = self.session.run(None, {self.input_name: x})[0][0]
        return decode(out, self.threshold, self.min_angle)

    def locate_batch(
        self, readings: ArrayLike, dead_mask: ArrayLike | None = None
    ) -> list[Detections]:
        """:meth:`locate` for ``(B, 42, 3)`` readings and ``(B, 42)`` / ``(42,)`` masks."""
        out = self.raw(readings, dead_mask)
        return [decode(o, self.threshold, self.min_angle) for o in out]
