"""numpy backend: runs the localizer's ONNX graph with numpy only (no onnxruntime).

Used where onnxruntime has no wheel (32-bit ARM, the paper's Allwinner H3) or when the agent
config asks for it (``[localizer] backend = "numpy"``).  It reads the very same ``.onnx`` file
(:mod:`.onnx_proto`), so the weights, the metadata and the file hash checked against the sidecar
are the ones onnxruntime would run, and executes the graph node by node:

* at load, every node whose inputs are all constants (``Constant``, initializers, shape
  arithmetic) is evaluated once; the remaining nodes become a flat list of closures over
  pre-resolved constants (weights as C-contiguous arrays, ``Slice`` bounds as Python slices,
  ``Gather`` indices as int64 arrays) writing into a value table;
* one fusion: a graph convolution ``Concat([h, Gather(h, i_1), …, MatMul(A, h)], -1) @ W``
  (the ordered GCN layer of :mod:`freesn_lab.localizer.train`) is computed as
  ``Σ_j T_j(h @ W_j)`` with ``W_j`` the row blocks of ``W`` and ``T_j`` the identity, the row
  gather or the left multiplication by ``A`` — the same sum, one MatMul and one gather instead
  of a gather per block, a concatenation and a MatMul (row gathers and left multiplications act
  on the triangle axis, ``W_j`` on the feature axis, so they commute);
* arithmetic is float32 like onnxruntime's CPU kernels (``tests/test_localizer_backends.py``
  checks the outputs against onnxruntime to 1e-5 on real frames).

Operators: the set the localizer export uses (``Add Concat Constant Gather MatMul ReduceMean Relu
Reshape Sigmoid Slice Sub Unsqueeze``) plus a few neighbours an exporter may emit for the same
network (``Mul Div Identity Squeeze Transpose Gemm Flatten Shape Cast Tanh Softmax Sum``).  A graph
with any other operator is refused at load with its name.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .onnx_proto import Graph, Model, Node, parse_model

Array = NDArray[Any]
Op = Callable[[list[Array], dict[str, Any]], Array]


def _axes(node: Node, ins: list[Array | None], pos: int = 1) -> list[int] | None:
    """``axes`` from the attribute (opset < 13/18) or the constant input ``pos``."""
    if "axes" in node.attrs:
        return [int(a) for a in node.attrs["axes"]]
    if len(ins) > pos and ins[pos] is not None:
        return [int(a) for a in np.asarray(ins[pos]).ravel()]
    return None


def _gemm(x: list[Array], at: dict[str, Any]) -> Array:
    a = x[0].T if at.get("transA", 0) else x[0]
    b = x[1].T if at.get("transB", 0) else x[1]
    y = float(at.get("alpha", 1.0)) * (a @ b)
    if len(x) > 2:
        y = y + float(at.get("beta", 1.0)) * x[2]
    return np.asarray(y, dtype=x[0].dtype)


def _sigmoid(v: Array) -> Array:
    # float32 throughout; exp of large negative arguments overflows to inf harmlessly (→ 0)
    with np.errstate(over="ignore"):
        out: Array = 1.0 / (1.0 + np.exp(-v))
    return out.astype(v.dtype, copy=False)


def _softmax(v: Array, axis: int) -> Array:
    e = np.exp(v - v.max(axis=axis, keepdims=True))
    out: Array = e / e.sum(axis=axis, keepdims=True)
    return out


#: ops whose every input is a run-time tensor (no constant inputs to pre-resolve)
_SIMPLE: dict[str, Op] = {
    "Add": lambda x, a: x[0] + x[1],
    "Sub": lambda x, a: x[0] - x[1],
    "Mul": lambda x, a: x[0] * x[1],
    "Div": lambda x, a: x[0] / x[1],
    "MatMul": lambda x, a: np.matmul(x[0], x[1]),
    "Relu": lambda x, a: np.maximum(x[0], 0.0, dtype=x[0].dtype),
    "Sigmoid": lambda x, a: _sigmoid(x[0]),
    "Tanh": lambda x, a: np.tanh(x[0]),
    "Identity": lambda x, a: x[0],
    "Concat": lambda x, a: np.concatenate(x, axis=int(a["axis"])),
    "Gemm": _gemm,
    "Sum": lambda x, a: np.sum(np.stack(x), axis=0, dtype=x[0].dtype),
    "Transpose": lambda x, a: np.transpose(x[0], a.get("perm")),
    "Softmax": lambda x, a: _softmax(x[0], int(a.get("axis", -1))),
    "Shape": lambda x, a: np.asarray(x[0].shape, dtype=np.int64),
}


def _reshape(x: Array, shape: Array, allowzero: int) -> Array:
    s = [int(v) for v in shape]
    if not allowzero:
        s = [x.shape[i] if v == 0 else v for i, v in enumerate(s)]
    return x.reshape(s)


def _slice(x: Array, starts: Array, ends: Array, axes: Array | None, steps: Array | None) -> Array:
    ax = list(range(len(starts))) if axes is None else [int(a) for a in axes]
    st = [1] * len(ax) if steps is None else [int(s) for s in steps]
    idx: list[slice] = [slice(None)] * x.ndim
    for a, s0, e0, k in zip(ax, starts, ends, st, strict=True):
        e = int(e0)
        # ONNX uses ±INT64_MAX for "to the end"; Python slices clamp any large bound
        idx[a % x.ndim] = slice(int(s0), e, k)
    return x[tuple(idx)]


class NumpyGraph:
    """A compiled ONNX graph: ``run(x)`` → the first output, numpy only."""

    def __init__(self, model: Model) -> None:
        g: Graph = model.graph
        if len(g.inputs) != 1 or not g.outputs:
            raise ValueError(f"graph must have one input and an output, has {len(g.inputs)}")
        self.input_name = g.inputs[0].name
        self.input_shape = list(g.inputs[0].shape)
        self.output_name = g.outputs[0].name
        consts: dict[str, Array] = {k: np.ascontiguousarray(v) for k, v in g.initializers.items()}
        consts[""] = None  # type: ignore[assignment]  # ONNX: an empty name is an absent input
        self._plan: list[Callable[[dict[str, Array]], None]] = []
        self.fused = 0
        nodes = self._fuse_graph_convs(g.nodes, consts, [o.name for o in g.outputs])
        for nd in nodes:
            if nd.domain not in ("", "ai.onnx"):
                raise ValueError(f"node {nd.name or nd.op_type}: domain {nd.domain!r} unsupported")
            if all(i in consts for i in nd.inputs):  # constant folding (incl. Constant nodes)
                vals = [consts[i] for i in nd.inputs]
                out = self._fold(nd, vals)
                consts[nd.outputs[0]] = out
                continue
            self._plan.append(self._compile(nd, consts))
        self._consts = consts

    # ------------------------------------------------------------------ fusion
    def _fuse_graph_convs(
        self, nodes: list[Node], consts: dict[str, Array], outputs: list[str]
    ) -> list[Node]:
        """Replace each graph-convolution pattern (module docstring) by one internal node."""
        users: dict[str, int] = dict.fromkeys(outputs, 1)
        for nd in nodes:
            for i in nd.inputs:
                users[i] = users.get(i, 0) + 1
        producer = {o: nd for nd in nodes for o in nd.outputs}
        drop: set[int] = set()
        fused: dict[int, Node] = {}
        for k, mm in enumerate(nodes):
            if mm.op_type != "MatMul" or mm.inputs[1] not in consts:
                continue
            cat = producer.get(mm.inputs[0])
            if cat is None or cat.op_type != "Concat" or users.get(cat.outputs[0]) != 1:
                continue
            w = consts[mm.inputs[1]]
            terms = self._terms(cat, producer, users, consts)
            if terms is None or w.ndim != 2 or w.shape[0] % len(terms[1]) != 0:
                continue
            x, kinds, parts = terms
            blk = w.shape[0] // len(kinds)
            gather_cols: list[Array] = []
            gather_blocks: list[int] = []
            left: list[tuple[int, Array]] = []
            for j, (kind, val) in enumerate(kinds):
                if kind == "left":
                    left.append((j, val))
                else:
                    gather_cols.append(val)
                    gather_blocks.append(j)
            wcat = np.concatenate([w[j * blk : (j + 1) * blk] for j in range(len(kinds))], axis=1)
            nd = Node("_GraphConvMatMul", [x], list(mm.outputs), name=mm.name)
            nd.attrs = {
                "w": np.ascontiguousarray(wcat.astype(np.float32)),
                "n_blocks": len(kinds),
                "rows": np.stack(gather_cols, axis=1).astype(np.int64),
                "blocks": np.asarray(gather_blocks, dtype=np.int64),
                "left": left,
            }
            fused[k] = nd
            drop.update(id(p) for p in parts)
            drop.add(id(cat))
            self.fused += 1
        return [fused.get(k, nd) for k, nd in enumerate(nodes) if id(nd) not in drop]

    @staticmethod
    def _terms(
        cat: Node, producer: dict[str, Node], users: dict[str, int], consts: dict[str, Array]
    ) -> tuple[str, list[tuple[str, Array]], list[Node]] | None:
        """``(x, [(kind, value)], nodes to drop)`` if every input of the last-axis Concat ``cat``
        is ``x``, a constant row gather of ``x`` or a constant left MatMul of ``x``."""
        if int(cat.attrs.get("axis", 0)) != -1 or not cat.inputs:
            return None
        x = cat.inputs[0]
        if x in consts:
            return None
        n_rows: int | None = None
        kinds: list[tuple[str, Array]] = []
        parts: list[Node] = []
        for name in cat.inputs:
            if name == x:
                kinds.append(("rows", np.empty(0, dtype=np.int64)))  # identity: filled below
                continue
            p = producer.get(name)
            if p is None or users.get(name) != 1:
                return None
            if (
                p.op_type == "Gather"
                and p.inputs[0] == x
                and p.inputs[1] in consts
                and int(p.attrs.get("axis", 0)) in (-2, 1)
                and np.asarray(consts[p.inputs[1]]).ndim == 1
            ):
                idx = np.asarray(consts[p.inputs[1]], dtype=np.int64)
                kinds.append(("rows", idx))
                n_rows = len(idx)
            elif p.op_type == "MatMul" and p.inputs[1] == x and p.inputs[0] in consts:
                a = np.asarray(consts[p.inputs[0]])
                if a.ndim != 2 or a.shape[0] != a.shape[1]:
                    return None
                kinds.append(("left", np.ascontiguousarray(a.astype(np.float32))))
                n_rows = a.shape[0]
            else:
                return None
            parts.append(p)
        if n_rows is None:
            return None
        for j, (kind, val) in enumerate(kinds):
            if kind == "rows" and val.size == 0:
                kinds[j] = ("rows", np.arange(n_rows, dtype=np.int64))
            elif kind == "rows" and (val.min() < 0 or val.max() >= n_rows):
                return None
        return x, kinds, parts

    # ------------------------------------------------------------------ compile
    @staticmethod
    def _fold(nd: Node, vals: list[Array]) -> Array:
        if nd.op_type == "Constant":
            if "value" not in nd.attrs:
                raise ValueError(f"Constant {nd.name}: only 'value' constants are supported")
            out: Array = np.asarray(nd.attrs["value"])
            return out
        run = NumpyGraph._compile(nd, dict(zip(nd.inputs, vals, strict=True)))
        env: dict[str, Array] = {}
        run(env)
        return env[nd.outputs[0]]

    @staticmethod
    def _compile(nd: Node, consts: dict[str, Array]) -> Callable[[dict[str, Array]], None]:
        """A closure ``env -> None`` computing ``nd``'s output into ``env``."""
        op, at, ins, out = nd.op_type, nd.attrs, nd.inputs, nd.outputs[0]
        c = [consts.get(i) if i in consts else None for i in ins]

        def arg(i: int) -> Callable[[dict[str, Array]], Array]:
            name = ins[i]
            if name in consts:
                v = consts[name]
                return lambda env: v
            return lambda env: env[name]

        if op == "_GraphConvMatMul":
            w, nb, rows, blocks = at["w"], at["n_blocks"], at["rows"], at["blocks"]
            left: list[tuple[int, Array]] = at["left"]
            xin = arg(0)

            # gather j of the sum reads row rows[:, j] of block blocks[j] of y: one flat index
            # into y's (triangle, block) rows per term, (terms, triangles)
            flat = np.ascontiguousarray((rows * nb + blocks).T)
            width = w.shape[1] // nb

            def graph_conv(env: dict[str, Array]) -> None:
                h = xin(env)
                y = np.matmul(h, w)
                yb = y.reshape(*y.shape[:-2], -1, width)  # (…, triangle · block, width)
                g = yb.take(flat, axis=-2)  # (…, terms, triangles, width)
                # the terms added one by one (a strided sum over the short terms axis costs
                # 2-3x the adds; the same order, the same float32 numbers)
                acc = g[..., 0, :, :] + g[..., 1, :, :] if len(flat) > 1 else g[..., 0, :, :].copy()
                for t in range(2, len(flat)):
                    acc += g[..., t, :, :]
                if left:
                    y4 = y.reshape(*y.shape[:-1], nb, width)
                    for j, a in left:
                        acc += np.matmul(a, y4[..., j, :])
                env[out] = acc

            return graph_conv
        if op in _SIMPLE:
            fn = _SIMPLE[op]
            getters = [arg(i) for i in range(len(ins)) if ins[i] != ""]
            if op == "MatMul" and ins[1] in consts:  # the weight layers: x @ W
                w, a0 = consts[ins[1]], arg(0)

                def matmul_w(env: dict[str, Array]) -> None:
                    env[out] = np.matmul(a0(env), w)

                return matmul_w
            if op == "Add" and len(getters) == 2 and (ins[0] in consts) != (ins[1] in consts):
                k = 0 if ins[0] in consts else 1  # bias add: constant + tensor
                b, t = consts[ins[k]], arg(1 - k)

                def add_bias(env: dict[str, Array]) -> None:
                    env[out] = t(env) + b

                return add_bias

            def simple(env: dict[str, Array]) -> None:
                env[out] = fn([g(env) for g in getters], at)

            return simple
        if op == "Gather":
            axis = int(at.get("axis", 0))
            data = arg(0)
            if ins[1] in consts:
                idx = np.asarray(consts[ins[1]], dtype=np.int64)

                def gather_c(env: dict[str, Array]) -> None:
                    env[out] = np.take(data(env), idx, axis=axis)

                return gather_c
            index = arg(1)

            def gather(env: dict[str, Array]) -> None:
                env[out] = np.take(data(env), np.asarray(index(env), dtype=np.int64), axis=axis)

            return gather
        if op == "Slice":
            st: Array | None
            en: Array | None
            if "starts" in at:  # opset < 10: bounds as attributes
                st, en = np.asarray(at["starts"]), np.asarray(at["ends"])
                ax = np.asarray(at["axes"]) if "axes" in at else None
                stp = None
            else:
                if not all(i in consts for i in ins[1:] if i):
                    raise ValueError(f"Slice {nd.name}: bounds must be constant")
                st, en = c[1], c[2]
                ax = c[3] if len(c) > 3 else None
                stp = c[4] if len(c) > 4 else None
            if st is None or en is None:
                raise ValueError(f"Slice {nd.name}: starts/ends missing")
            s0, e0 = st, en
            data = arg(0)

            def slice_(env: dict[str, Array]) -> None:
                env[out] = _slice(data(env), s0, e0, ax, stp)

            return slice_
        if op in ("Unsqueeze", "Squeeze", "ReduceMean", "ReduceSum"):
            axes = _axes(nd, c)
            data = arg(0)
            if op == "Unsqueeze":
                if axes is None:
                    raise ValueError(f"Unsqueeze {nd.name}: axes missing")
                ax_u = tuple(axes)

                def unsq(env: dict[str, Array]) -> None:
                    env[out] = np.expand_dims(data(env), ax_u)

                return unsq
            if op == "Squeeze":
                ax_s = None if axes is None else tuple(axes)

                def sq(env: dict[str, Array]) -> None:
                    env[out] = np.squeeze(data(env), ax_s)

                return sq
            keep = bool(at.get("keepdims", 1))
            ax_r = None if axes is None else tuple(axes)
            red = np.mean if op == "ReduceMean" else np.sum

            def reduce(env: dict[str, Array]) -> None:
                x = data(env)
                env[out] = red(x, axis=ax_r, keepdims=keep, dtype=x.dtype)

            return reduce
        if op == "Reshape":
            data, shp = arg(0), arg(1)
            allow = int(at.get("allowzero", 0))

            def reshape(env: dict[str, Array]) -> None:
                env[out] = _reshape(data(env), shp(env), allow)

            return reshape
        if op == "Flatten":
            axis_f = int(at.get("axis", 1))
            data = arg(0)

            def flatten(env: dict[str, Array]) -> None:
                x = data(env)
                env[out] = x.reshape(int(np.prod(x.shape[:axis_f])), -1)

            return flatten
        if op == "Cast":
            from .onnx_proto import DTYPES

            to = DTYPES.get(int(at["to"]))
            if to is None:
                raise ValueError(f"Cast {nd.name}: unsupported target type {at['to']}")
            data = arg(0)

            def cast(env: dict[str, Array]) -> None:
                env[out] = np.asarray(data(env)).astype(to)

            return cast
        raise ValueError(
            f"operator {op!r} (node {nd.name!r}) is not supported by the numpy backend"
        )

    # ------------------------------------------------------------------ run
    def run(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        """The graph's first output for input ``x`` (float32)."""
        env: dict[str, Array] = {self.input_name: np.asarray(x, dtype=np.float32)}
        for step in self._plan:
            step(env)
        res = env[self.output_name] if self.output_name in env else self._consts[self.output_name]
        out: NDArray[np.float32] = np.asarray(res, dtype=np.float32)
        return out


def load_graph(data: bytes) -> tuple[NumpyGraph, dict[str, str]]:
    """``(compiled graph, metadata_props)`` of ONNX file bytes; ValueError if unsupported."""
    model = parse_model(data)
    return NumpyGraph(model), model.metadata
