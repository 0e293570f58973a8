"""Portable inference: the numpy backend equals onnxruntime, Gathers replace the permutation
MatMuls (export and conversion), backend selection and the plain-Python ONNX reader."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import TensorProto, helper, numpy_helper

from freesn_agent.errors import ConfigError
from freesn_agent.localizer import model as model_mod
from freesn_agent.localizer.features import Normalisation, features
from freesn_agent.localizer.model import META_KEY, Localizer, read_metadata, resolve_backend
from freesn_agent.localizer.numpy_backend import load_graph
from freesn_agent.localizer.onnx_proto import parse_model
from freesn_lab.localizer.dataset import generate
from freesn_lab.localizer.evaluate import EVAL_NODES, EVAL_VARIATION_SEED
from freesn_lab.localizer.onnx_graph import REWRITE, convert_file, gather_permutations
from freesn_lab.localizer.train import LocalizerNet, TrainConfig, TrainResult, export_onnx

SHIPPED = Path(__file__).resolve().parents[1] / "models" / "localizer.onnx"


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    d = generate(
        120,
        n_arrays=(1, 5),
        strut_ids=(100, 101),
        seed=31,
        variation_seed=EVAL_VARIATION_SEED,
        n_nodes=EVAL_NODES,
        dead_sensors=1,
    )
    r = d.readings.astype(np.float64)
    return r


def test_numpy_backend_equals_onnxruntime_on_the_shipped_model(frames: np.ndarray) -> None:
    a = Localizer.load(backend="onnxruntime")
    b = Localizer.load(backend="numpy")
    assert a.backend == "onnxruntime" and b.backend == "numpy" and a.meta == b.meta
    dead = ~np.all(np.isfinite(frames), axis=2)
    oa, ob = a.raw(frames, dead), b.raw(frames, dead)
    assert oa.shape == ob.shape == (len(frames), 80, 4) and ob.dtype == np.float32
    assert float(np.abs(oa - ob).max()) <= 1e-5
    for i in range(0, len(frames), 7):  # batch 1, the agent's case, and the decoded detections
        one = b.raw(frames[i : i + 1], dead[i : i + 1])
        assert float(np.abs(one - oa[i : i + 1]).max()) <= 1e-5
        da, db = a.locate(frames[i], dead[i]), b.locate(frames[i], dead[i])
        assert len(da) == len(db)
        np.testing.assert_allclose(db.p_n, da.p_n, atol=1e-5)
    # no field at all and every sensor dead: still finite and equal
    z = np.zeros((2, 42, 3))
    assert (
        float(np.abs(a.raw(z, np.ones((2, 42), bool)) - b.raw(z, np.ones((2, 42), bool))).max())
        <= 1e-5
    )


def test_shipped_model_has_gathers_and_records_its_conversion() -> None:
    m = onnx.load(str(SHIPPED))
    ops = [n.op_type for n in m.graph.node]
    assert ops.count("Gather") >= 12
    assert gather_permutations(m) == 0  # no one-hot MatMul left
    meta = read_metadata(SHIPPED)
    side = json.loads(SHIPPED.with_suffix(".json").read_text())
    assert side["weights_sha256"] == meta["weights_sha256"]
    conv = meta.get("converted")
    if conv is not None:  # a graph trained with MatMuls and rewritten (.onnx_graph) records it
        assert conv["rewrite"] == REWRITE and conv["matmuls_replaced"] == 12
        assert side["converted"] == conv
    else:  # exported with gathers (train.export_onnx, since the second retrain): nothing to undo
        assert "converted" not in side and meta["train_config"]["width"] == 48


def _random_result(width: int = 8, layers: int = 2) -> TrainResult:
    torch.manual_seed(0)
    cfg = TrainConfig(width=width, gcn_layers=layers, epochs=1)
    return TrainResult(LocalizerNet(width, layers), Normalisation(1e-3, 0.5), cfg)


def test_export_writes_gathers_and_both_backends_agree(
    tmp_path: Path, rng: np.random.Generator
) -> None:
    res = _random_result()
    path = tmp_path / "r.onnx"
    export_onnx(res, path, {"dataset": {"source": "test"}})
    m = onnx.load(str(path))
    ops = [n.op_type for n in m.graph.node]
    assert ops.count("Gather") >= 6 and ops.count("MatMul") == 1 + 2 * 2 + 2
    assert not any(
        i.dims == [80, 80] and i.data_type == TensorProto.FLOAT and _one_hot(i)
        for i in m.graph.initializer
    )
    x = features(rng.normal(0, 3e-3, (5, 42, 3)), None, res.norm)[0]
    with torch.no_grad():
        want = res.net(torch.tensor(x)).numpy()
    for backend in ("onnxruntime", "numpy"):
        loc = Localizer.load(path, backend=backend)
        np.testing.assert_allclose(loc.engine.run(x), want, atol=1e-5)


def _one_hot(t: TensorProto) -> bool:
    a = numpy_helper.to_array(t)
    return bool(np.all((a == 0) | (a == 1)) and np.all(a.sum(1) == 1))


def test_conversion_of_a_matmul_graph_is_exact(tmp_path: Path, rng: np.random.Generator) -> None:
    """A legacy graph ``MatMul(P, h)`` (one-hot P) becomes ``Gather(h, idx)``, same output."""
    perm = rng.permutation(80)
    p = np.zeros((80, 80), np.float32)
    p[np.arange(80), perm] = 1.0
    w = rng.normal(size=(6, 4)).astype(np.float32)
    g = helper.make_graph(
        [
            helper.make_node("MatMul", ["P", "x"], ["px"]),
            helper.make_node("MatMul", ["px", "W"], ["out"]),
        ],
        "g",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["batch", 80, 6])],
        [helper.make_tensor_value_info("out", TensorProto.FLOAT, ["batch", 80, 4])],
        [numpy_helper.from_array(p, "P"), numpy_helper.from_array(w, "W")],
    )
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    e = m.metadata_props.add()
    e.key, e.value = META_KEY, json.dumps({"weights_sha256": "x"})
    src = tmp_path / "legacy.onnx"
    onnx.save(m, str(src))
    x = rng.normal(size=(3, 80, 6)).astype(np.float32)
    before = ort.InferenceSession(str(src)).run(None, {"x": x})[0]
    side = convert_file(src, tmp_path / "conv.onnx")
    assert side["converted"]["matmuls_replaced"] == 1
    conv = onnx.load(str(tmp_path / "conv.onnx"))
    assert [n.op_type for n in conv.graph.node] == ["Gather", "MatMul"]
    after = ort.InferenceSession(str(tmp_path / "conv.onnx")).run(None, {"x": x})[0]
    np.testing.assert_array_equal(after, before)
    graph, meta = load_graph((tmp_path / "conv.onnx").read_bytes())
    np.testing.assert_allclose(graph.run(x), before, atol=1e-6)
    assert json.loads(meta[META_KEY])["converted"]["rewrite"] == REWRITE


def test_onnx_reader_matches_onnx_and_refuses_garbage(tmp_path: Path) -> None:
    m = parse_model(SHIPPED.read_bytes())
    ref = onnx.load(str(SHIPPED))
    assert [n.op_type for n in m.graph.nodes] == [n.op_type for n in ref.graph.node]
    for t in ref.graph.initializer:
        np.testing.assert_array_equal(m.graph.initializers[t.name], numpy_helper.to_array(t))
    sess = ort.InferenceSession(str(SHIPPED))
    assert m.metadata == dict(sess.get_modelmeta().custom_metadata_map)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"\x0a\xff\xff\xff\xff\x0f not a model")
    with pytest.raises(ConfigError, match="cannot load"):
        Localizer.load(bad, backend="numpy")
    with pytest.raises(ConfigError, match="cannot load"):
        read_metadata(bad)


def test_backend_selection(monkeypatch: pytest.MonkeyPatch) -> None:
    assert resolve_backend("auto") == "onnxruntime" and resolve_backend("numpy") == "numpy"
    with pytest.raises(ConfigError, match="not one of"):
        resolve_backend("tflite")
    monkeypatch.setattr(model_mod, "have_onnxruntime", lambda: False)
    assert resolve_backend("auto") == "numpy"
    assert Localizer.load().backend == "numpy"
    with pytest.raises(ConfigError, match="not installed"):
        resolve_backend("onnxruntime")


def test_the_localizer_runs_where_onnxruntime_cannot_be_imported() -> None:
    """A fresh interpreter whose import of onnxruntime fails (as on armv7l): ``auto`` → numpy."""
    import subprocess
    import sys

    code = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'onnxruntime': raise ImportError('no wheel')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import numpy as np\n"
        "from freesn_agent.localizer.model import Localizer\n"
        "loc = Localizer.load()\n"
        "d = loc.locate(np.zeros((42, 3)))\n"
        "print(loc.backend, 'onnxruntime' in sys.modules, len(d))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["numpy", "False", "0"]
