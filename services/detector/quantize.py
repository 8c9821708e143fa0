"""INT8 post-training quantisation of the detector's ONNX export, calibrated on simulator frames.

See docs/decisions.md, "The detector's INT8 quantisation keeps YOLOv8's head in float".
"""

from __future__ import annotations

import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from services.detector.model import preprocess

HEAD = "/model.22/"  # the Detect module in an ultralytics YOLOv8 export
HEAD_CONVOLUTIONS = ("/cv2.", "/cv3.")


def head_nodes_kept_in_float(model) -> list[str]:
    """The Detect head's nodes after its convolution branches: decoding, DFL and the concatenations.

    They are left in float: the head's last nodes concatenate box coordinates (0 to the input's
    size in px) and class scores (0 to 1) into one tensor, which one int8 scale cannot hold. Only
    the head's per-scale convolution branches (``cv2``: boxes, ``cv3``: classes) are quantised.
    """
    return [
        n.name for n in model.graph.node if HEAD in n.name and not any(c in n.name for c in HEAD_CONVOLUTIONS)
    ]


def quantize_detector(
    onnx_in: str | Path, onnx_out: str | Path, images_bgr: Iterable[np.ndarray], imgsz: int
) -> Path:
    """``onnx_in`` (float) as an int8 model at ``onnx_out``, calibrated on ``images_bgr``.

    onnxruntime's static quantisation: QDQ, per-channel int8 weights, uint8 activations, the head's
    last nodes in float (:func:`head_nodes_kept_in_float`). Its calibration (``bronchovo export``)
    sees frames of training trees only, half of them with the clinical artefacts, so that no
    evaluation seed is seen.
    """
    import onnx
    from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
    from onnxruntime.quantization.shape_inference import quant_pre_process

    inputs = [preprocess(image, imgsz) for image in images_bgr]
    if not inputs:
        raise ValueError("no calibration images")

    class Calibration(CalibrationDataReader):
        def __init__(self, name: str) -> None:
            self._batches = iter([{name: x} for x in inputs])

        def get_next(self):
            return next(self._batches, None)

    onnx_out = Path(onnx_out)
    onnx_out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        prepared = Path(tmp) / "prepared.onnx"
        quant_pre_process(str(onnx_in), str(prepared))
        model = onnx.load(str(prepared))
        quantize_static(
            str(prepared),
            str(onnx_out),
            Calibration(model.graph.input[0].name),
            quant_format=QuantFormat.QDQ,
            per_channel=True,
            activation_type=QuantType.QUInt8,
            weight_type=QuantType.QInt8,
            nodes_to_exclude=head_nodes_kept_in_float(model),
        )
    return onnx_out
