"""Export a model folder to a self-contained ONNX file for the robot (ONNX Runtime, TensorRT).

Two graphs, both opset 13 with static shapes (batch 1), normalisation and target de-scaling folded in:

- the seed's networks (SimpleCNN family): one float32 NCHW RGB image, pixel values 0..255, at the
  model's input size -> ``position_mm`` [1, 3];
- TipNet (sequence models): one live step, ``TipNet.step``. Inputs ``frames`` [1, cameras, H, W]
  grey (uint8, or float32 0..255 with ``float_input=True`` for TensorRT < 8.5, which has no uint8
  inputs), ``servo_deg`` [1, 1] float32 (only when the model was trained with the servo angle; a
  model trained with the servo history takes [1, SERVO_HISTORY_SIZE], the features
  ``tipsense.servo_history.ServoHistory`` gives for the present angle),
  ``state_in`` [1, S] float32 (zeros at a stream's start) and ``valid`` [1] float32 (1: update the
  state with this frame, 0: keep it, e.g. for a flash or an unpaired camera); outputs
  ``position_mm`` [1, 3], ``rotation`` [1, 3, 3] (columns are the tip frame's axes in frame B),
  ``state_out`` [1, S], which the caller feeds back as the next frame's ``state_in``, ``sigma_mm``
  [1, 3] and ``sigma_deg`` [1] (one standard deviation, calibrated) and ``novelty`` [1] (above the
  metadata's ``validity.novelty_limit`` the frame is unfamiliar: not to be trusted, its sigma
  widened; above ``validity.novelty_drop`` the graph did not read it nor update the state; the
  caller's cheap checks, widening, coasting growth and reset are in ``tipsense.data.validity``).

Everything else a user needs — cameras, input size, resize method, units, servo, state size, the
full model.json — is in the file's ``metadata_props``. Opset 13 is what TensorRT 8.2 (JetPack 4.6,
the Jetson Nano's last) parses.
"""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from ..data.preprocess import normalize
from ..errors import InputError, TipsenseError
from ..fsutil import atomic_file
from ..models import load_model
from ..models.sequence_io import is_sequence_meta, sequence_io
from ..prepare.reduce import RESIZE_NAME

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
    if is_sequence_meta(meta):
        return sequence_metadata_props(meta)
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


# ------------------------------------------------------------------------------ TipNet's step graph
FRAMES_NAME, SERVO_NAME, STATE_IN_NAME, VALID_NAME = "frames", "servo_deg", "state_in", "valid"
ROTATION_NAME, STATE_OUT_NAME = "rotation", "state_out"
SIGMA_NAME, SIGMA_DEG_NAME, NOVELTY_NAME = "sigma_mm", "sigma_deg", "novelty"
SEQUENCE_OUTPUTS = [OUTPUT_NAME, ROTATION_NAME, STATE_OUT_NAME, SIGMA_NAME, SIGMA_DEG_NAME, NOVELTY_NAME]


def sequence_metadata_props(meta: dict[str, Any], *, float_input: bool = False) -> dict[str, str]:
    io_ = sequence_io(meta)
    c, h, w, s = len(io_["cameras"]), io_["height"], io_["width"], io_["state_size"]
    dtype = "float32 (values 0..255)" if float_input else "uint8"
    inputs = [f"{FRAMES_NAME}: {dtype} [1, {c}, {h}, {w}] grey, cameras {','.join(io_['cameras'])} in this order"]
    if io_["servo_history"]:
        inputs.append(f"{SERVO_NAME}: float32 [1, {io_['servo_size']}] the servo angle's recent past, "
                      "tipsense.servo_history.ServoHistory.update(t, degrees) for the present frame")
    elif io_["servo"]:
        inputs.append(f"{SERVO_NAME}: float32 [1, 1] present servo angle, degrees")
    inputs += [f"{STATE_IN_NAME}: float32 [1, {s}] (zeros at a stream's start; feed back {STATE_OUT_NAME})",
               f"{VALID_NAME}: float32 [1] (1 updates the state with this frame, 0 keeps it)"]
    return {
        "tipsense.schema": ONNX_SCHEMA,
        "tipsense.architecture": str(meta["architecture"]),
        "tipsense.camera": io_["cameras"][0],
        "tipsense.cameras": ",".join(io_["cameras"]),
        "tipsense.input_width": str(w),
        "tipsense.input_height": str(h),
        "tipsense.input_format": io_["format"],
        "tipsense.input_dtype": "float32" if float_input else "uint8",
        "tipsense.resize": io_["resize"],
        "tipsense.servo_used": "true" if io_["servo"] else "false",
        "tipsense.servo_history": "true" if io_["servo_history"] else "false",
        "tipsense.state_size": str(s),
        "tipsense.input": "; ".join(inputs),
        "tipsense.normalization": "folded into the graph (frames / 255 - mean) / std; servo (deg - mean) / std",
        "tipsense.output": f"{OUTPUT_NAME}: float32 [1, 3] x,y,z mm; {ROTATION_NAME}: float32 [1, 3, 3] rotation "
        f"matrix of the tip in frame B{'' if io_['orientation'] else ' (identity: trained without orientation)'}; "
        f"{STATE_OUT_NAME}: float32 [1, {s}]; {SIGMA_NAME}: float32 [1, 3] one standard deviation of x, y, z, mm; "
        f"{SIGMA_DEG_NAME}: float32 [1] one standard deviation of the orientation, deg; {NOVELTY_NAME}: float32 [1] "
        "distance of the frame's image features from the training frames' (above validity.novelty_limit: "
        "unfamiliar, sigma to be widened by sqrt(novelty / novelty_limit); above validity.novelty_drop: "
        "the graph did not read the frame nor update the state)",
        "tipsense.validity": json.dumps(meta.get("validity") or {}),
        "tipsense.units": str(meta["targets"].get("units", "mm")),
        "tipsense.model_json": json.dumps(meta),
    }


class SequenceStep(nn.Module):
    """``TipNet.step`` with positional inputs, as the graph takes them (servo only when used)."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, frames: torch.Tensor, *rest: torch.Tensor):
        # float32 0..255 frames need nothing more: step's ``.float()`` is then a no-op (no uint8
        # Cast in the graph, which TensorRT < 8.5 could not build).
        servo, state, valid = rest if self.model.use_servo else (None, *rest)
        return self.model.step(frames, servo, state, valid)


def sequence_dummies(meta: dict[str, Any], *, float_input: bool = False) -> dict[str, torch.Tensor]:
    """Zero inputs of the graph's static shapes, by input name, in the graph's order."""
    io_ = sequence_io(meta)
    frames = torch.zeros(1, len(io_["cameras"]), io_["height"], io_["width"],
                         dtype=torch.float32 if float_input else torch.uint8)
    out = {FRAMES_NAME: frames}
    if io_["servo"]:
        out[SERVO_NAME] = torch.zeros(1, io_["servo_size"])
    out[STATE_IN_NAME] = torch.zeros(1, io_["state_size"])
    out[VALID_NAME] = torch.ones(1)
    return out


def _finish(raw: bytes, props: dict[str, str]) -> bytes:
    import onnx  # on demand: only writing or reading an ONNX file needs it

    proto = onnx.load_from_string(raw)
    for key, value in props.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    proto.producer_name = "tipsense"
    onnx.checker.check_model(proto, full_check=True)
    return proto.SerializeToString()


def _trace(wrapper: nn.Module, args: tuple, input_names: list[str], output_names: list[str]) -> bytes:
    buf = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        # Constants built from lists or Python numbers are constants in the graph, as intended.
        warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
        torch.onnx.export(
            wrapper,
            args,
            buf,
            dynamo=False,  # the TorchScript exporter gives plain opset-13 graphs TensorRT 8.2 reads
            opset_version=OPSET,
            input_names=input_names,
            output_names=output_names,
            do_constant_folding=True,
        )
    return buf.getvalue()


def onnx_bytes(model: nn.Module, meta: dict[str, Any], *, float_input: bool = False) -> bytes:
    """Trace ``model`` (eval mode) with its metadata into ONNX bytes, metadata_props included.
    ``float_input`` (TipNet only): frames as float32 0..255 instead of uint8, for TensorRT < 8.5."""
    if is_sequence_meta(meta):
        dummies = sequence_dummies(meta, float_input=float_input)
        raw = _trace(SequenceStep(model).eval(), tuple(dummies.values()), list(dummies), SEQUENCE_OUTPUTS)
        return _finish(raw, sequence_metadata_props(meta, float_input=float_input))
    if float_input:
        raise TipsenseError(f"--float-input applies to TipNet; {meta['architecture']} graphs already take float32")
    inp = meta["input"]
    dummy = torch.zeros(1, 3, int(inp["height"]), int(inp["width"]), dtype=torch.float32)
    raw = _trace(Deployable(model, meta).eval(), (dummy,), [INPUT_NAME], [OUTPUT_NAME])
    return _finish(raw, metadata_props(meta))


def export_onnx(run: str | Path, onnx_path: str | Path, *, float_input: bool = False) -> Path:
    """Write ``run``'s model as ONNX to ``onnx_path`` (atomically; an existing file is replaced)."""
    run, onnx_path = Path(run), Path(onnx_path)
    if not run.is_dir():
        raise InputError(run, "not a model folder (expected a folder with model.json + model.safetensors)")
    if onnx_path.suffix.lower() != ".onnx":
        raise TipsenseError(f"{onnx_path}: the output file name must end in .onnx")
    model, meta = load_model(run)
    try:
        data = onnx_bytes(model, meta, float_input=float_input)
    except InputError as e:  # a model.json whose parts disagree: name the file
        raise InputError(run / "model.json", e.message) from None
    with atomic_file(onnx_path) as tmp:
        tmp.write_bytes(data)
    return onnx_path


def read_onnx_meta(path: str | Path) -> dict[str, Any]:
    """The model.json stored in an exported file's metadata (raises InputError when absent)."""
    import onnx  # on demand: only writing or reading an ONNX file needs it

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
