"""Training of the GCN localizer (paper Sec. III-B, Eq. 6, Sec. VI-B).  Needs the ``train`` extra.

This is the only module that imports torch; the agent runs the exported ONNX file
(:mod:`.model`).

Network (:class:`LocalizerNet`, seven weight layers, width 64 by default):

1. per-triangle embedding ``Linear(14 → w)`` + ReLU
2.–5. four graph-convolution layers over the 80-triangle graph, each
   ``h ← ReLU([h, P_1 h, P_2 h, P_3 h, Â_v h] W + b) + h`` where ``P_v`` picks the edge
   neighbour across the edge opposite vertex v (``grid().adjacency_edge``; a one-hot 80×80
   matrix, applied as a row gather — ``index_select`` here, ``Gather`` in ONNX, the same numbers
   as the MatMul it replaces with 40 % fewer multiply-adds in all) and ``Â_v`` is the
   row-normalised *vertex* adjacency (triangles sharing a sensor).  Keeping the three edge
   neighbours apart, in the triangle's own vertex order, rather than averaging them as a
   Kipf–Welling GCN does, keeps the direction in which the field grows — which is what locates
   the centre inside T_k.  In our runs the ordered variant reached 0.89° validation RMS (30k
   samples × 12 epochs) against 1.48° for the averaging one (16k × 10; not a controlled
   comparison).  ``aggregation="mean"`` is the averaging variant, ``[h, Â_e h, Â_v h]`` with
   ``Â_e = D^{-1/2}(A_e + I)D^{-1/2}``.
6. ``Linear(w → w)`` + ReLU, 7. ``Linear(w → 4)``: per triangle C_k = sigmoid(·) and the SAC
   μ_k = 1/3 + z − mean(z), which sums to 1 exactly (Eq. 1) and may go slightly negative so that a
   triangle next to the one holding the centre can still point at it (see *labels*).

Loss, Eq. 6: ``λ_coord Σ 1^mag ‖μ − μ̂‖² + Σ 1^mag (C − Ĉ)² + λ_nomag Σ 1^nomag (C − Ĉ)²``
summed over triangles, averaged over the batch; ``λ_coord = 20`` (an SAC error of 0.016 ≈ 0.5°
must still dominate a converged existence term), ``λ_nomag = 0.5`` (79 of 80 triangles are empty;
as YOLO, of which Eq. 6 is the form, down-weights them).

Existence term: the shipped model uses cross-entropy, ``−log C`` for 1^mag and ``−log(1 − C)``
for 1^nomag with the same λ weights, instead of Eq. 6's squared error (``existence_loss="mse"``
keeps Eq. 6 literally).  With the squared error on a sigmoid, C stayed at 0.6–0.8 for the right
triangle after 15 epochs in our runs — below the 0.9 threshold — while cross-entropy passed it
within a few epochs.  This is a deviation from the paper.

Labels: 1^mag is the triangle holding the array centre (``grid().locate``) **and** any triangle the
centre lies within ``border_margin`` (2°) of, with μ̂ the SAC of the centre w.r.t. that triangle
(Eq. 1, slightly negative outside).  This is a deviation from the paper's single-triangle label:
without it a centre on a border gets C ≈ 0.5 in both triangles and is missed at the 0.9
threshold; with it both fire and NMS (55°) keeps one.

Dead sensors: each training sample has, with probability ``p_dead``, 1–3 sensors masked (half of
them drawn from the 6 strongest sensors, the hard case), exactly as :func:`.features.features`
masks them at run time (zero reading + alive flag 0).

Optimiser: Adam, batch 128, learning rate ``lr`` decayed exponentially to ``lr·lr_final_ratio``
over the run (the paper: "Adam, batch size 128, learning rate decay").
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import onnx
import torch
from numpy.typing import NDArray
from torch import nn

from freesn_agent.grid import GRID_VERSION, grid
from freesn_agent.localizer.features import (
    N_FEATURES,
    N_SITES,
    N_TRIANGLES,
    Normalisation,
    _tensors,
)
from freesn_agent.localizer.model import (
    FEATURE_LAYOUT,
    META_FORMAT,
    META_KEY,
    file_sha256,
    sidecar_path,
)
from freesn_agent.localizer.postprocess import DEFAULT_MIN_ANGLE, DEFAULT_THRESHOLD, decode
from freesn_sim.progress import Progress

from .datafile import LocalizerData
from .onnx_graph import gather_permutations

OPSET = 17

F64 = NDArray[np.float64]


@dataclass
class TrainConfig:
    """Hyper-parameters (recorded in the model metadata)."""

    epochs: int = 30
    batch: int = 128
    lr: float = 2e-3
    lr_final_ratio: float = 0.02
    width: int = 64
    gcn_layers: int = 4
    aggregation: str = "ordered"
    lambda_coord: float = 20.0
    lambda_nomag: float = 0.5
    border_margin_deg: float = 2.0
    ignore_margin_deg: float = 6.0
    p_dead: float = 0.3
    existence_loss: str = "bce"  # "mse" = Eq. 6 literally; "bce" = cross-entropy (see docstring)
    b0: float = 1.0e-3
    val_fraction: float = 0.05
    seed: int = 0
    threads: int = 2
    init: str = ""  # fine-tune from this ONNX model ("" = random init)
    select_score_f1_weight: float = 10.0  # selection score = RMS° + this × (1 − F1)


# ---------------------------------------------------------------------------------- network


def _adjacency() -> tuple[F64, F64]:
    g = grid()
    ae = g.edge_adjacency_matrix() + np.eye(N_TRIANGLES)
    d = 1.0 / np.sqrt(ae.sum(1))
    ae = d[:, None] * ae * d[None, :]
    av = g.vertex_adjacency_matrix()
    av = av / av.sum(1, keepdims=True)
    return ae, av


class GraphConv(nn.Module):
    """``h ← ReLU([h, h[P_1], …, h[P_p], A_1 h, …, A_d h] W + b) + h`` (residual): ``p`` edge
    permutations applied as row gathers (``perm (p, 80)`` indices, exported as ONNX ``Gather``)
    and ``d`` dense 80×80 operators ``A_i`` (``dense (d, 80, 80)``, MatMuls)."""

    def __init__(self, width: int, n_ops: int) -> None:
        super().__init__()
        self.lin = nn.Linear((n_ops + 1) * width, width)

    def forward(self, h: torch.Tensor, perm: torch.Tensor, dense: torch.Tensor) -> torch.Tensor:
        parts = [h] + [h.index_select(-2, perm[i]) for i in range(perm.shape[0])]
        parts += [torch.matmul(dense[i], h) for i in range(dense.shape[0])]
        return torch.relu(self.lin(torch.cat(parts, dim=-1))) + h


def graph_operators(aggregation: str) -> F64:
    """``(n, 80, 80)`` operators of :class:`GraphConv`: ``"ordered"`` → P_1, P_2, P_3, Â_v;
    ``"mean"`` → Â_e, Â_v (module docstring)."""
    ae, av = _adjacency()
    if aggregation == "mean":
        return np.stack([ae, av])
    if aggregation != "ordered":
        raise ValueError(f"aggregation must be 'ordered' or 'mean', got {aggregation!r}")
    nb = grid().adjacency_edge
    p = np.zeros((3, N_TRIANGLES, N_TRIANGLES))
    for v in range(3):
        p[v, np.arange(N_TRIANGLES), nb[:, v]] = 1.0
    return np.concatenate([p, av[None]])


def split_operators(ops: F64) -> tuple[NDArray[np.int64], F64]:
    """The leading one-hot permutation operators of ``ops`` as row indices ``(p, 80)`` and the
    rest ``(d, 80, 80)`` (``P h`` = ``h[idx]``: the one-hot MatMul as a gather, same numbers)."""
    n_perm = 0
    for a in ops:
        if not (np.all((a == 0.0) | (a == 1.0)) and np.all(a.sum(axis=1) == 1.0)):
            break
        n_perm += 1
    idx = np.argmax(ops[:n_perm], axis=2).astype(np.int64).reshape(n_perm, N_TRIANGLES)
    return idx, ops[n_perm:]


class LocalizerNet(nn.Module):
    """Features ``(B, 80, 14)`` → ``(B, 80, 4)`` = ``[C_k, μ_k1, μ_k2, μ_k3]``."""

    def __init__(self, width: int = 64, gcn_layers: int = 4, aggregation: str = "ordered") -> None:
        super().__init__()
        ops = graph_operators(aggregation)
        perm, dense = split_operators(ops)
        self.perm: torch.Tensor
        self.dense: torch.Tensor
        self.register_buffer("perm", torch.tensor(perm, dtype=torch.long))
        self.register_buffer("dense", torch.tensor(dense, dtype=torch.float32))
        self.embed = nn.Linear(N_FEATURES, width)
        self.gcn = nn.ModuleList([GraphConv(width, len(ops)) for _ in range(gcn_layers)])
        self.mlp = nn.Linear(width, width)
        self.head = nn.Linear(width, 4)

    def logits(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = torch.relu(self.embed(x))
        for layer in self.gcn:
            h = layer(h, self.perm, self.dense)
        o = self.head(torch.relu(self.mlp(h)))
        z = o[..., 1:]
        mu = z - z.mean(dim=-1, keepdim=True) + 1.0 / 3.0
        return o[..., 0], mu

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        c_logit, mu = self.logits(x)
        return torch.cat([torch.sigmoid(c_logit)[..., None], mu], dim=-1)


def load_onnx_weights(net: LocalizerNet, path: str | Path) -> None:
    """Copy an exported model's weights into ``net`` (same architecture).

    The exporter names the biases after the torch parameters but not the weight matrices (they
    appear transposed as ``onnx::MatMul_*`` inputs); those are taken in graph order — embedding,
    the graph convolutions, the MLP, the head — and the result is checked against onnxruntime
    on random features (max |Δ| ≤ 1e-4, else ``ValueError``).
    """
    from onnx import numpy_helper

    model = onnx.load(str(path))
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    weights = [
        inits[nd.input[1]]
        for nd in model.graph.node
        if nd.op_type == "MatMul" and nd.input[1] in inits and inits[nd.input[1]].ndim == 2
    ]
    gcn: list[GraphConv] = list(net.gcn)  # type: ignore[arg-type]
    lins: list[nn.Linear] = [net.embed, *(g.lin for g in gcn), net.mlp, net.head]
    names = ["embed", *(f"gcn.{i}.lin" for i in range(len(net.gcn))), "mlp", "head"]
    if len(weights) != len(lins):
        raise ValueError(f"{path}: {len(weights)} weight matrices, the net has {len(lins)}")
    with torch.no_grad():
        for lin, name, w in zip(lins, names, weights, strict=True):
            if tuple(w.shape) != tuple(lin.weight.shape[::-1]):
                raise ValueError(f"{path}: {name} has shape {w.shape}, want {lin.weight.shape}")
            lin.weight.copy_(torch.from_numpy(w.T.copy()))
            lin.bias.copy_(torch.from_numpy(inits[f"{name}.bias"].copy()))
    import onnxruntime as ort

    x = np.random.default_rng(0).standard_normal((4, N_TRIANGLES, N_FEATURES)).astype(np.float32)
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    ref = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    with torch.no_grad():
        got = net.eval()(torch.from_numpy(x)).numpy()
    net.train()
    if float(np.max(np.abs(got - ref))) > 1e-4:
        raise ValueError(
            f"{path}: weights copied but outputs differ by {np.max(np.abs(got - ref))}"
        )


# ---------------------------------------------------------------------------------- data


def make_labels(data: LocalizerData, margin_rad: float, ignore_rad: float) -> tuple[F64, F64, F64]:
    """Labels of Eq. 6 for ``data``: existence Ĉ ``(M, 80)`` in {0, 1}, SAC μ̂ ``(M, 80, 3)``, and
    a *coordinate* weight ``(M, 80)`` in {0, 1}.

    Ĉ = 1 for the triangle holding a centre and those it lies within ``margin_rad`` of; in the
    band from ``margin_rad`` to ``ignore_rad`` outside a triangle neither Ĉ = 0 nor Ĉ = 1 is
    enforced (the returned Ĉ is −1 there: no existence loss), but μ̂ is still trained, so that a
    triangle firing next to a border points at the right place and NMS can merge it.
    """
    g = grid()
    m, a = data.p_n.shape[:2]
    c = np.zeros((m, N_TRIANGLES))
    mu = np.zeros((m, N_TRIANGLES, 3))
    wc = np.zeros((m, N_TRIANGLES))
    slots = np.arange(a)[None, :] < data.n_arrays[:, None]
    si, ai = np.nonzero(slots)
    p = data.p_n[si, ai]  # (n, 3)
    if len(p) == 0:
        return c, mu, wc
    margins = np.einsum("nc,kec->nke", p, g.edge_normals).min(-1)  # (n, 80)
    host = g.locate(p)
    pos = margins >= -math.sin(margin_rad)
    pos[np.arange(len(p)), host] = True
    band = (margins >= -math.sin(ignore_rad)) & ~pos
    n_idx, k_idx = np.nonzero(pos | band)
    sac = g.cart_to_sac(p[n_idx], k_idx)
    mu[si[n_idx], k_idx] = sac
    wc[si[n_idx], k_idx] = 1.0
    bn, bk = np.nonzero(band)
    c[si[bn], bk] = -1.0
    pn, pk = np.nonzero(pos)
    c[si[pn], pk] = 1.0
    return c, mu, wc


def feature_scale(readings: NDArray[np.floating], b0: float) -> float:
    """``scale`` making ``asinh(b/b0)`` unit-RMS over the finite training readings."""
    r = np.asarray(readings, dtype=np.float64)
    v = np.arcsinh(r[np.isfinite(r)] / b0)
    return float(1.0 / max(np.sqrt(np.mean(v * v)), 1e-6))


class _Featuriser(nn.Module):
    """Torch twin of :func:`.features.features` (same matrix), with dead-sensor masking."""

    def __init__(self, norm: Normalisation) -> None:
        super().__init__()
        w, tri, onehot = _tensors()
        self.w: torch.Tensor
        self.tri: torch.Tensor
        self.onehot: torch.Tensor
        self.register_buffer("w", torch.tensor(w, dtype=torch.float32))
        self.register_buffer("tri", torch.tensor(tri, dtype=torch.long))
        self.register_buffer("onehot", torch.tensor(onehot, dtype=torch.float32))
        self.inv_b0 = 1.0 / norm.b0
        self.scale = norm.scale

    def forward(self, readings: torch.Tensor, alive: torch.Tensor) -> torch.Tensor:
        b = readings.shape[0]
        r = torch.where(alive[..., None], readings, torch.zeros_like(readings))
        rot = (r.reshape(b, N_SITES * 3) @ self.w).reshape(b, N_TRIANGLES, 9)
        f = torch.asinh(rot * self.inv_b0) * self.scale
        al = alive[:, self.tri].to(torch.float32)
        oh = self.onehot.expand(b, -1, -1)
        return torch.cat([f, al, oh], dim=-1)


def _dead_masks(
    readings: torch.Tensor, finite: torch.Tensor, p_dead: float, gen: torch.Generator
) -> torch.Tensor:
    """Alive mask ``(B, 42)``: ``finite`` with 1–3 sensors dropped in a ``p_dead`` share."""
    b = readings.shape[0]
    alive = finite.clone()
    hit = torch.rand(b, generator=gen) < p_dead
    n_dead = torch.randint(1, 4, (b,), generator=gen)
    mag = torch.nan_to_num(readings.norm(dim=-1), nan=0.0)  # (B, 42)
    strong = mag.argsort(dim=1, descending=True)[:, :6]
    for j in range(3):
        use = hit & (n_dead > j)
        pick_strong = torch.rand(b, generator=gen) < 0.5
        s_idx = strong[torch.arange(b), torch.randint(0, 6, (b,), generator=gen)]
        r_idx = torch.randint(0, N_SITES, (b,), generator=gen)
        idx = torch.where(pick_strong, s_idx, r_idx)
        rows = torch.nonzero(use).flatten()
        alive[rows, idx[rows]] = False
    return alive


def _loss(
    net: LocalizerNet,
    x: torch.Tensor,
    c_t: torch.Tensor,
    mu_t: torch.Tensor,
    w_coord: torch.Tensor,
    cfg: TrainConfig,
    weight: torch.Tensor | None = None,
) -> torch.Tensor:
    """Eq. 6 with 1^mag = (Ĉ = 1), 1^nomag = (Ĉ = 0); the border band (Ĉ = −1) gets only the
    coordinate term (``w_coord``).  ``weight (B,)``: per-sample loss weight (default 1)."""
    c_logit, mu = net.logits(x)
    c = torch.sigmoid(c_logit)
    mag = (c_t > 0.5).to(c.dtype)
    nomag = (c_t == 0.0).to(c.dtype)
    coord = (w_coord * ((mu - mu_t) ** 2).sum(-1)).sum(-1)
    if cfg.existence_loss == "mse":
        obj = (mag * (c - 1.0) ** 2).sum(-1)
        noobj = (nomag * c**2).sum(-1)
    else:
        obj = (mag * nn.functional.softplus(-c_logit)).sum(-1)  # −log C
        noobj = (nomag * nn.functional.softplus(c_logit)).sum(-1)  # −log(1 − C)
    per_sample = cfg.lambda_coord * coord + obj + cfg.lambda_nomag * noobj  # Eq. 6
    return (per_sample if weight is None else weight * per_sample).mean()


# ---------------------------------------------------------------------------------- metrics


def evaluate_outputs(
    out: NDArray[np.floating],
    data: LocalizerData,
    threshold: float = DEFAULT_THRESHOLD,
    min_angle: float = DEFAULT_MIN_ANGLE,
    match_deg: float = 10.0,
) -> dict[str, Any]:
    """Metrics of network outputs ``(M, 80, 4)`` against ``data``'s ground truth.

    Detections are matched to true arrays one-to-one (Hungarian on central angle) within
    ``match_deg``; errors are the central angles of the matched pairs.  Returns rms/p95/max
    (deg), precision, recall, f1 and counts.
    """
    dets = [decode(o, threshold, min_angle) for o in out]
    return match_metrics([d.p_n for d in dets], data, match_deg)


def matched_errors(
    det_p: list[F64], data: LocalizerData, match_deg: float = 10.0
) -> tuple[F64, F64, tuple[int, int, int]]:
    """One-to-one matching of detections ``det_p[i]`` ``(n_i, 3)`` to the true arrays (Hungarian
    on the central angle, a match within ``match_deg``).  Returns the matched true positions
    ``(k, 3)`` (unit vectors, node frame), their central-angle errors ``(k,)`` in degrees and
    ``(tp, fp, fn)``."""
    from scipy.optimize import linear_sum_assignment

    errs: list[float] = []
    where: list[F64] = []
    tp = fp = fn = 0
    lim = math.radians(match_deg)
    for i, p in enumerate(det_p):
        t = data.p_n[i, : int(data.n_arrays[i])]
        if len(p) == 0 or len(t) == 0:
            fp += len(p)
            fn += len(t)
            continue
        ang = np.arccos(np.clip(p @ t.T, -1.0, 1.0))
        r, c = linear_sum_assignment(ang)
        ok = ang[r, c] <= lim
        tp += int(ok.sum())
        fp += len(p) - int(ok.sum())
        fn += len(t) - int(ok.sum())
        errs += list(np.degrees(ang[r, c][ok]))
        where += list(t[c[ok]])
    return np.array(where).reshape(-1, 3), np.array(errs), (tp, fp, fn)


def match_metrics(det_p: list[F64], data: LocalizerData, match_deg: float = 10.0) -> dict[str, Any]:
    """One-to-one matching of detections ``det_p[i]`` ``(n_i, 3)`` to the true arrays."""
    _, e, (tp, fp, fn) = matched_errors(det_p, data, match_deg)
    prec = tp / (tp + fp) if tp + fp else 1.0
    rec = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {
        "rms_deg": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
        "p95_deg": float(np.percentile(e, 95)) if e.size else float("nan"),
        "max_deg": float(e.max()) if e.size else float("nan"),
        "precision": prec,
        "recall": rec,
        "f1": f1,
        "tp": tp,
        "fp": fp,
        "fn": fn,
        "frames": len(det_p),
    }


# ---------------------------------------------------------------------------------- training


@dataclass
class TrainResult:
    net: LocalizerNet
    norm: Normalisation
    config: TrainConfig
    history: list[dict[str, float]] = field(default_factory=list)
    val_metrics: dict[str, Any] = field(default_factory=dict)
    train_seconds: float = 0.0
    n_train: int = 0
    n_val: int = 0
    select_metrics: dict[str, Any] = field(default_factory=dict)
    select_epoch: int = 0


def _predict(
    net: LocalizerNet, feat: _Featuriser, readings: torch.Tensor, alive: torch.Tensor
) -> NDArray[np.float32]:
    net.eval()
    outs = []
    with torch.no_grad():
        for i in range(0, len(readings), 1024):
            outs.append(net(feat(readings[i : i + 1024], alive[i : i + 1024])).numpy())
    net.train()
    return np.concatenate(outs)


def train(
    data: LocalizerData,
    cfg: TrainConfig,
    log: Any = None,
    select: LocalizerData | None = None,
    sample_weight: NDArray[np.floating] | None = None,
) -> TrainResult:
    """Train on ``data`` (shuffled, ``val_fraction`` held out); deterministic for a seed.

    ``cfg.init``: start from that ONNX model's weights and keep its normalisation (fine-tuning).
    ``select``: the held-out selection set (:func:`.randomise.selection_data`); scored after
    every epoch (RMS° + ``cfg.select_score_f1_weight`` × (1 − F1)) and the best epoch's weights
    are returned instead of the last.  ``sample_weight (M,)``: per-sample weight of the loss
    (e.g. nominal frames 1, randomised ones lower, so that the nominal loss stays dominant),
    rescaled to mean 1 over the training samples; default 1.
    """
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    gen = torch.Generator().manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    m = len(data)
    perm = rng.permutation(m)
    n_val = max(1, round(cfg.val_fraction * m)) if m > 1 else 0
    val_idx, tr_idx = np.sort(perm[:n_val]), perm[n_val:]
    tr, va = data.subset(tr_idx), data.subset(val_idx)
    w_all: torch.Tensor | None = None
    if sample_weight is not None:
        sw = np.asarray(sample_weight, dtype=np.float64)
        if sw.shape != (m,) or not np.all(np.isfinite(sw)) or np.any(sw < 0) or sw.sum() <= 0:
            raise ValueError(f"sample_weight must be ({m},), finite, ≥ 0, not all 0")
        sw = sw[tr_idx] / max(float(sw[tr_idx].mean()), 1e-12)
        w_all = torch.tensor(sw, dtype=torch.float32)

    if cfg.init:
        from freesn_agent.localizer.model import read_metadata

        norm = Normalisation.from_dict(read_metadata(cfg.init)["normalisation"])
    else:
        norm = Normalisation(b0=cfg.b0, scale=feature_scale(tr.readings, cfg.b0))
    feat = _Featuriser(norm)
    c_np, mu_np, wc_np = make_labels(
        tr, math.radians(cfg.border_margin_deg), math.radians(cfg.ignore_margin_deg)
    )
    r_all = torch.tensor(np.nan_to_num(tr.readings.astype(np.float32), nan=0.0))
    fin_np = np.all(np.isfinite(tr.readings), axis=-1)
    if tr.dead is not None:
        fin_np &= ~tr.dead
    fin_all = torch.tensor(fin_np)
    c_all = torch.tensor(c_np, dtype=torch.float32)
    mu_all = torch.tensor(mu_np, dtype=torch.float32)
    wc_all = torch.tensor(wc_np, dtype=torch.float32)

    net = LocalizerNet(cfg.width, cfg.gcn_layers, cfg.aggregation)
    if cfg.init:
        load_onnx_weights(net, cfg.init)
    best: tuple[float, int, dict[str, torch.Tensor], dict[str, Any]] | None = None
    if select is not None:
        sm = _val(net, feat, select)
        best = (_score(sm, cfg), 0, {k: v.clone() for k, v in net.state_dict().items()}, sm)
        if log is not None:
            log(json.dumps({"epoch": 0, "select_rms_deg": sm["rms_deg"], "select_f1": sm["f1"]}))
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr)
    n_tr = len(tr)
    steps_per_epoch = max(1, math.ceil(n_tr / cfg.batch))
    total = steps_per_epoch * cfg.epochs
    gamma = cfg.lr_final_ratio ** (1.0 / max(1, total))
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma)
    history: list[dict[str, float]] = []
    t0 = time.perf_counter()
    # a bar with ETA on a terminal, periodic lines otherwise; none when the caller is quiet
    prog = Progress(total, "train", unit="steps") if log is not None else None
    for ep in range(cfg.epochs):
        order = torch.randperm(n_tr, generator=gen)
        tot = 0.0
        for s in range(steps_per_epoch):
            idx = order[s * cfg.batch : (s + 1) * cfg.batch]
            r = r_all[idx]
            alive = _dead_masks(r, fin_all[idx], cfg.p_dead, gen)
            x = feat(r, alive)
            w = None if w_all is None else w_all[idx]
            loss = _loss(net, x, c_all[idx], mu_all[idx], wc_all[idx], cfg, w)
            opt.zero_grad()
            loss.backward()  # type: ignore[no-untyped-call]
            opt.step()
            sched.step()
            tot += float(loss.detach()) * len(idx)
            if prog is not None:
                prog.advance()
        rec: dict[str, float] = {"epoch": ep + 1, "loss": tot / n_tr}
        if select is not None and best is not None:
            sm = _val(net, feat, select)
            rec.update({"select_rms_deg": sm["rms_deg"], "select_f1": sm["f1"]})
            if _score(sm, cfg) < best[0]:
                best = (
                    _score(sm, cfg),
                    ep + 1,
                    {k: v.clone() for k, v in net.state_dict().items()},
                    sm,
                )
        history.append(rec)
        if log is not None and (ep + 1 == cfg.epochs or (ep + 1) % max(1, cfg.epochs // 10) == 0):
            if n_val:
                vm = _val(net, feat, va)
                rec.update({"val_rms_deg": vm["rms_deg"], "val_f1": vm["f1"]})
            rec["elapsed_s"] = round(time.perf_counter() - t0, 1)
            log(json.dumps(rec))
    if prog is not None:
        prog.close()
    if best is not None:
        net.load_state_dict(best[2])
    res = TrainResult(net, norm, cfg, history, train_seconds=time.perf_counter() - t0)
    res.n_train, res.n_val = n_tr, n_val
    if best is not None:
        res.select_epoch, res.select_metrics = best[1], best[3]
    if n_val:
        res.val_metrics = _val(net, feat, va)
    return res


def _score(m: dict[str, Any], cfg: TrainConfig) -> float:
    """Selection score (lower is better): RMS° + weight × (1 − F1); no match at all scores as a
    90° error."""
    rms = float(m["rms_deg"])
    return (90.0 if math.isnan(rms) else rms) + cfg.select_score_f1_weight * (1.0 - float(m["f1"]))


def _val(net: LocalizerNet, feat: _Featuriser, va: LocalizerData) -> dict[str, Any]:
    r = torch.tensor(np.nan_to_num(va.readings.astype(np.float32), nan=0.0))
    fin = np.all(np.isfinite(va.readings), axis=-1)
    if va.dead is not None:
        fin &= ~va.dead
    return evaluate_outputs(_predict(net, feat, r, torch.tensor(fin)), va)


# ---------------------------------------------------------------------------------- export


def export_onnx(res: TrainResult, path: str | Path, extra_meta: dict[str, Any]) -> dict[str, Any]:
    """Write ``path`` (ONNX, opset :data:`OPSET`, dynamic batch) and its sidecar JSON.

    Metadata (JSON under ``metadata_props[META_KEY]``): format, grid digest/version, feature
    layout, normalisation, architecture, training config, ``extra_meta`` (dataset description,
    metrics …), the sha256 of the weights.  The sidecar adds ``onnx_sha256`` of the file.
    Returns the sidecar dict.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    net = res.net.eval()
    x = torch.zeros(1, N_TRIANGLES, N_FEATURES)
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(
        net,
        (x,),
        str(tmp),
        input_names=["features"],
        output_names=["out"],
        dynamic_axes={"features": {0: "batch"}, "out": {0: "batch"}},
        opset_version=OPSET,
        dynamo=False,
    )
    model = onnx.load(str(tmp))
    tmp.unlink()
    # any one-hot MatMul left by the exporter becomes a Gather (onnx_graph; none with this net)
    gather_permutations(model)
    wh = hashlib.sha256()
    for init in sorted(model.graph.initializer, key=lambda t: t.name):
        wh.update(init.name.encode())
        wh.update(init.raw_data)
    meta: dict[str, Any] = {
        "format": META_FORMAT,
        "grid_digest": grid().digest(),
        "grid_version": GRID_VERSION,
        "feature_layout": FEATURE_LAYOUT,
        "n_features": N_FEATURES,
        "normalisation": res.norm.to_dict(),
        "output": "(B, 80, 4): [C_k sigmoid, mu_k1, mu_k2, mu_k3 (sum 1)]",
        "opset": OPSET,
        "architecture": {
            "kind": f"gcn-{res.config.aggregation}-edge+vertex-adjacency",
            "width": res.config.width,
            "gcn_layers": res.config.gcn_layers,
            "weight_layers": res.config.gcn_layers + 3,
            "parameters": int(sum(p.numel() for p in net.parameters())),
        },
        "train_config": asdict(res.config),
        "seed": res.config.seed,
        "train_samples": res.n_train,
        "val_samples": res.n_val,
        "train_seconds": round(res.train_seconds, 1),
        "val_metrics": res.val_metrics,
        **(
            {"select_metrics": res.select_metrics, "select_epoch": res.select_epoch}
            if res.select_metrics
            else {}
        ),
        "torch": torch.__version__,
        "weights_sha256": wh.hexdigest(),
        **extra_meta,
    }
    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta, sort_keys=True)
    model.producer_name = "freesn train localizer"
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    side = dict(meta)
    side["onnx_sha256"] = file_sha256(path)
    side["onnx_bytes"] = path.stat().st_size
    sidecar_path(path).write_text(json.dumps(side, indent=2, sort_keys=True) + "\n")
    return side
