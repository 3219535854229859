"""The learned controller the closed loop calls (the fixed interface between learn and drive).

``Controller.load(checkpoint)`` reads a ``best.pt``/``last.pt`` of ``slamsteer train``.
``predict(images, commands)`` gives ``dy`` (m, positive LEFT) for uint8 (B, 128, 128, 3) RGB
images made by :func:`slamsteer.labels.observe.observation` and command indices (B,) of
``slamsteer.labels.command.COMMANDS``; ``steering`` gives ``δ = atan(α·dy)`` in radians,
positive LEFT. α comes from the checkpoint (the dataset's dx and wheelbase, or the training
config's alpha) and may be set at run time. The oracle learns the steering itself: its
``steering`` is the network's output and its ``predict`` the dy that gives it, ``tan(δ)/α``.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from slamsteer.errors import UserError
from slamsteer.labels.observe import OBSERVATION_SIZE
from slamsteer.learn.model import SteeringNet, one_hot, to_tensor

#: Batches up to this size run on onnxruntime when it is in use (one image: 0.92 ms against
#: 1.55 ms for eager torch, one thread); larger ones on torch (batch 32: 397 images/s against
#: 286). Both give the same outputs within 1e-5. eval/bench_train.py, load average ~11.
ONNX_MAX_BATCH = 8


class _OnnxGraph(torch.nn.Module):
    """uint8 (B, 128, 128, 3) images and (B, 3) float one-hot commands -> (B,) network output,
    with the normalisation of :func:`to_tensor` inside (the exported graph)."""

    def __init__(self, net: SteeringNet):
        super().__init__()
        self.net = net

    def forward(self, images: torch.Tensor, command_one_hot: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).to(torch.float32) * (1.0 / 127.5) - 1.0
        return self.net(x, command_one_hot)


class Controller:
    """A trained steering network behind the closed loop's interface (module docstring)."""

    def __init__(self, net: SteeringNet, target: str, alpha: float, source: str = ""):
        self.net = net.eval()
        self.target = "steering_rad" if target.endswith("steering_rad") else "dy"
        self.alpha = float(alpha)
        self.source = source
        self.backend = "torch"
        self._session = None

    def use_onnxruntime(self, threads: int = 1) -> Controller:
        """Run batches of up to ``ONNX_MAX_BATCH`` images with onnxruntime on the exported graph
        (equal to torch within 1e-5; faster than eager torch for one image). Returns self."""
        import onnxruntime as ort

        opts = ort.SessionOptions()
        opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
        self._session = ort.InferenceSession(
            self._onnx_bytes(), opts, providers=["CPUExecutionProvider"]
        )
        self.backend = "onnxruntime"
        return self

    @classmethod
    def load(cls, path: str | os.PathLike, backend: str = "auto", threads: int = 1) -> Controller:
        """Controller of a training checkpoint; UserError (one line) for a file that is missing,
        unreadable, not a slamsteer checkpoint, or of another architecture or input size.

        ``backend``: "torch", "onnxruntime" (``threads`` intra-op threads) or "auto"
        (onnxruntime where it is installed)."""
        from slamsteer.learn.trainer import CHECKPOINT_FORMAT

        path = Path(path)
        if not path.is_file():
            raise UserError(f"{path}: no such checkpoint")
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:
            raise UserError(f"{path}: unreadable checkpoint ({exc.__class__.__name__})") from None
        if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
            raise UserError(f"{path}: not a slamsteer steering checkpoint")
        arch = ckpt.get("arch", {})
        net = SteeringNet(sap_hidden=int(arch.get("sap_hidden", 1)))
        if arch != net.arch:
            raise UserError(
                f"{path}: checkpoint of another architecture or input size ({arch}); this "
                f"controller runs {net.arch}"
            )
        try:
            net.load_state_dict(ckpt["model"])
        except (RuntimeError, KeyError) as exc:
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else "no weights"
            raise UserError(f"{path}: weights do not fit the network ({first})") from None
        ctl = cls(net, ckpt["target"], ckpt["alpha"], str(path))
        if backend == "auto":
            import importlib.util

            backend = "onnxruntime" if importlib.util.find_spec("onnxruntime") else "torch"
        if backend == "onnxruntime":
            ctl.use_onnxruntime(threads)
        elif backend != "torch":
            raise ValueError(f"backend {backend!r}: expected torch, onnxruntime or auto")
        return ctl

    def _check(self, images: np.ndarray, commands: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        images = np.asarray(images)
        commands = np.asarray(commands).reshape(-1)
        s = OBSERVATION_SIZE
        if images.dtype != np.uint8 or images.ndim != 4 or images.shape[1:] != (s, s, 3):
            raise ValueError(
                f"Controller: expected uint8 (B, {s}, {s}, 3) images (labels.observe.observation),"
                f" got {images.dtype} {images.shape}"
            )
        if len(commands) != len(images):
            raise ValueError(f"Controller: {len(images)} images but {len(commands)} commands")
        return images, commands

    @torch.inference_mode()
    def output(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """(B,) float64 raw network output (dy in m, or steering in rad for the oracle)."""
        images, commands = self._check(images, commands)
        if self._session is not None and len(images) <= ONNX_MAX_BATCH:
            feed = {
                "images": np.ascontiguousarray(images),
                "command_one_hot": one_hot(commands).numpy(),
            }
            return self._session.run(None, feed)[0].astype(np.float64)
        return self.net(to_tensor(images), one_hot(commands)).double().numpy()

    def predict(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """(B,) float64 dy in metres (positive LEFT); for the oracle tan(δ)/α."""
        out = self.output(images, commands)
        return np.tan(out) / self.alpha if self.target == "steering_rad" else out

    def steering(self, images: np.ndarray, commands: np.ndarray) -> np.ndarray:
        """(B,) float64 steering angle in radians, positive LEFT: atan(α·dy), or the oracle's."""
        out = self.output(images, commands)
        return out if self.target == "steering_rad" else np.arctan(self.alpha * out)

    def _onnx_bytes(self) -> bytes:
        import io
        import warnings

        s = OBSERVATION_SIZE
        example = (torch.zeros(1, s, s, 3, dtype=torch.uint8), torch.zeros(1, 3))
        buffer = io.BytesIO()
        with warnings.catch_warnings():  # the TorchScript exporter is deprecated, still exact
            warnings.simplefilter("ignore", DeprecationWarning)
            torch.onnx.export(
                _OnnxGraph(self.net).eval(),
                example,
                buffer,
                input_names=["images", "command_one_hot"],
                output_names=["output"],
                dynamic_axes={"images": {0: "batch"}, "command_one_hot": {0: "batch"}},
                dynamo=False,
            )
        return buffer.getvalue()

    def export_onnx(self, path: str | os.PathLike) -> Path:
        """Write the network (inputs ``images`` uint8 (B, 128, 128, 3) RGB and
        ``command_one_hot`` float32 (B, 3); output ``output`` (B,) as :meth:`output`; batch
        dynamic) as ONNX, atomically."""
        from slamsteer.io.atomic import write_bytes

        path = Path(path)
        write_bytes(path, self._onnx_bytes())
        return path
