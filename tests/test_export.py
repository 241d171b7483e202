"""ONNX export: a checked opset-13 graph with a static input, its metadata stating how to feed it,
and ONNX Runtime equal to PyTorch within 1e-3 mm on simulator frames decoded from its H.264 video."""

from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
from deploy_helpers import INPUT, decode_clip, make_model_folder
from typer.testing import CliRunner

from tipsense.cli import app
from tipsense.errors import InputError, TipsenseError
from tipsense.preprocess import RESIZE_NAME
from tipsense.estimator import TipEstimator
from tipsense.export import OPSET, export_onnx


@pytest.fixture(scope="module")
def real_frames(tiny_study):
    """Frames rendered by the simulator, as the camera path gives them: decoded from its H.264."""
    frames = decode_clip(tiny_study / "s000" / "cam0.mp4")
    return frames[:: max(1, len(frames) // 12)][:12]


@pytest.fixture(scope="module")
def run(tmp_path_factory, real_frames):
    return make_model_folder(tmp_path_factory.mktemp("exp") / "run", np.stack(real_frames), arch="simplecnn")


@pytest.fixture(scope="module")
def onnx_file(run, tmp_path_factory):
    return export_onnx(run, tmp_path_factory.mktemp("onnx") / "finger.onnx")


def test_graph_is_checked_static_opset13_with_metadata(onnx_file, run):
    proto = onnx.load(str(onnx_file))
    onnx.checker.check_model(proto, full_check=True)
    assert [o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")] == [OPSET]
    assert 11 <= OPSET <= 13  # what TensorRT 8.2 (JetPack 4.6) parses
    (inp,) = proto.graph.input
    dims = [d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert dims == [1, 3, INPUT[1], INPUT[0]] and all(d.dim_param == "" for d in inp.type.tensor_type.shape.dim)
    assert inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    (out,) = proto.graph.output
    assert [d.dim_value for d in out.type.tensor_type.shape.dim] == [1, 3]
    props = {p.key: p.value for p in proto.metadata_props}
    assert props["tipsense.camera"] == "cam0"
    assert (props["tipsense.input_width"], props["tipsense.input_height"]) == (str(INPUT[0]), str(INPUT[1]))
    assert props["tipsense.resize"] == RESIZE_NAME
    assert props["tipsense.units"] == "mm"
    assert "0..255" in props["tipsense.input"] and "NCHW" in props["tipsense.input"]
    assert json.loads(props["tipsense.model_json"])["architecture"] == "simplecnn"
    # Only plain ops TensorRT 8.2 has: no training-mode BatchNorm, no dynamic shape ops.
    ops = {n.op_type for n in proto.graph.node}
    assert ops <= {"Conv", "Relu", "MaxPool", "Flatten", "Gemm", "Div", "Sub", "Mul", "Add", "Reshape", "Constant"}, ops


def test_onnxruntime_equals_pytorch_on_real_frames(onnx_file, run, real_frames):
    with TipEstimator.load(run, backend="torch") as pt, TipEstimator.load(onnx_file) as rt:
        assert rt.backend == "onnxruntime" and rt.input_size == INPUT
        ref = pt.estimate_batch(real_frames)
        got = rt.estimate_batch(real_frames)
        np.testing.assert_allclose(got, ref, atol=1e-3, rtol=0)
        one = rt.estimate(real_frames[3])
        np.testing.assert_allclose(one.xyz, ref[3], atol=1e-3, rtol=0)
    assert np.ptp(ref, axis=0).max() > 1e-2  # the frames really differ in output


def test_cli_export_and_clear_errors(run, tmp_path):
    target = tmp_path / "out" / "m.onnx"
    r = CliRunner().invoke(app, ["export", str(run), "--onnx", str(target)])
    assert r.exit_code == 0, r.output
    assert target.is_file() and "NCHW" in r.output
    onnx.checker.check_model(onnx.load(str(target)))

    # A bad model folder: non-zero exit, a message naming the file, the old output untouched.
    broken = tmp_path / "broken"
    shutil.copytree(run, broken)
    (broken / "model.safetensors").write_bytes(b"not weights")
    before = target.read_bytes()
    r = CliRunner().invoke(app, ["export", str(broken), "--onnx", str(target)])
    assert r.exit_code != 0
    assert "model.safetensors" in r.output
    assert target.read_bytes() == before
    assert sorted(p.name for p in target.parent.iterdir()) == ["m.onnx"]  # no temp file left

    r = CliRunner().invoke(app, ["export", str(tmp_path / "nope"), "--onnx", str(tmp_path / "x.onnx")])
    assert r.exit_code != 0 and "not a model folder" in r.output
    with pytest.raises(TipsenseError, match=".onnx"):
        export_onnx(run, tmp_path / "model.bin")


def test_loading_foreign_or_broken_onnx_is_a_clear_error(onnx_file, tmp_path):
    bad = tmp_path / "garbage.onnx"
    bad.write_bytes(b"\x00\x01 definitely not protobuf" * 10)
    with pytest.raises(InputError, match="garbage.onnx"):
        TipEstimator.load(bad)
    foreign = tmp_path / "foreign.onnx"
    proto = onnx.load(str(onnx_file))
    del proto.metadata_props[:]
    onnx.save(proto, str(foreign))
    with pytest.raises(InputError, match="not a tipsense export"):
        TipEstimator.load(foreign)
    with pytest.raises(TipsenseError, match="onnxruntime"):
        TipEstimator.load(onnx_file, backend="torch")
