"""Export a model folder to a self-contained ONNX file for the robot (ONNX Runtime, TensorRT).

The graph takes one float32 NCHW RGB image with pixel values in [0, 255] at the model's input
size (static shape, batch 1) and returns the tip position in mm: normalisation and target
de-scaling are folded in, so the robot only resizes and transposes. Opset 13, which TensorRT 8.2
(JetPack 4.6, the Jetson Nano's last) parses. Everything else a user needs — camera, input size,
resize method, units, the full model.json — is in the file's ``metadata_props``.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from .errors import InputError, TipsenseError
from .fsutil import atomic_file
from .preprocess import RESIZE_NAME, normalize

OPSET = 13
ONNX_SCHEMA = "tipsense.onnx/1"
INPUT_NAME = "image"
OUTPUT_NAME = "position_mm"


class Deployable(nn.Module):
    """The network wrapped so that pixels [0, 255] go in and millimetres come out."""

    def __init__(self, model: nn.Module, meta: dict[str, Any]):
        super().__init__()
        self.model = model
        norm = meta.get("normalization") or {}
        self.mean, self.std = norm.get("mean"), norm.get("std")
        targets = meta["targets"]
        t_mean = targets.get("mean") or [0.0] * len(targets["names"])
        t_std = targets.get("std") or [1.0] * len(targets["names"])
        self.register_buffer("t_mean", torch.tensor(t_mean, dtype=torch.float32).view(1, -1))
        self.register_buffer("t_std", torch.tensor(t_std, dtype=torch.float32).view(1, -1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # The same two steps as tipsense.preprocess.to_unit_float + normalize, minus the permute.
        x = normalize(x / 255.0, self.mean, self.std)
        return self.model(x) * self.t_std + self.t_mean


def metadata_props(meta: dict[str, Any]) -> dict[str, str]:
    """The key/value pairs stored in the ONNX file: how to feed it and what comes out."""
    inp = meta["input"]
    return {
        "tipsense.schema": ONNX_SCHEMA,
        "tipsense.architecture": str(meta["architecture"]),
        "tipsense.camera": str(inp.get("camera", "cam0")),
        "tipsense.input_width": str(inp["width"]),
        "tipsense.input_height": str(inp["height"]),
        "tipsense.input": f"{INPUT_NAME}: float32 NCHW [1, 3, {inp['height']}, {inp['width']}], RGB, values 0..255",
        "tipsense.resize": str(inp.get("resize", RESIZE_NAME)),
        "tipsense.normalization": "folded into the graph (x / 255 - mean) / std",
        "tipsense.output": f"{OUTPUT_NAME}: float32 [1, {len(meta['targets']['names'])}] "
        + ",".join(meta["targets"]["names"]),
        "tipsense.units": str(meta["targets"].get("units", "mm")),
        "tipsense.model_json": json.dumps(meta),
    }


def onnx_bytes(model: nn.Module, meta: dict[str, Any]) -> bytes:
    """Trace ``model`` (eval mode) with its metadata into ONNX bytes, metadata_props included."""
    import onnx

    wrapper = Deployable(model, meta).eval()
    inp = meta["input"]
    dummy = torch.zeros(1, 3, int(inp["height"]), int(inp["width"]), dtype=torch.float32)
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # normalize() builds its mean/std tensors from lists: constants in the graph, as intended.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            wrapper,
            (dummy,),
            buf,
            dynamo=False,  # the TorchScript exporter gives plain opset-13 graphs TensorRT 8.2 reads
            opset_version=OPSET,
            input_names=[INPUT_NAME],
            output_names=[OUTPUT_NAME],
            do_constant_folding=True,
        )
    proto = onnx.load_from_string(buf.getvalue())
    for key, value in metadata_props(meta).items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "tipsense"
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def export_onnx(run: str | Path, onnx_path: str | Path) -> Path:
    """Write ``run``'s model as ONNX to ``onnx_path`` (atomically; an existing file is replaced)."""
    from .models import load_model

    run, onnx_path = Path(run), Path(onnx_path)
    if not run.is_dir():
        raise InputError(run, "not a model folder (expected a folder with model.json + model.safetensors)")
    if onnx_path.suffix.lower() != ".onnx":
        raise TipsenseError(f"{onnx_path}: the output file name must end in .onnx")
    model, meta = load_model(run)
    data = onnx_bytes(model, meta)
    with atomic_file(onnx_path) as tmp:
        tmp.write_bytes(data)
    return onnx_path


def read_onnx_meta(path: str | Path) -> dict[str, Any]:
    """The model.json stored in an exported file's metadata (raises InputError when absent)."""
    import onnx

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "no such ONNX file")
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # onnx raises DecodeError and friends for non-ONNX bytes
        raise InputError(path, f"not a readable ONNX model: {e}") from None
    props = {p.key: p.value for p in proto.metadata_props}
    return meta_from_props(path, props)


def meta_from_props(path: Path, props: dict[str, str]) -> dict[str, Any]:
    if props.get("tipsense.schema") != ONNX_SCHEMA or "tipsense.model_json" not in props:
        raise InputError(path, "not a tipsense export (metadata_props lack tipsense.schema / tipsense.model_json)")
    try:
        return json.loads(props["tipsense.model_json"])
    except json.JSONDecodeError as e:
        raise InputError(path, f"tipsense.model_json metadata is not valid JSON: {e.msg}") from None
