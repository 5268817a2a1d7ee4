"""CNN descriptors: a user-supplied ONNX or TorchScript network maps an image to a global descriptor.

Thesis ch. 2.1.2 and 5.3 (learnt global descriptors as A-MuSIC's techniques: NetVLAD, CALC,
HybridNet, AMOSNet need weights that cannot be downloaded here, so the service takes them as a model
file); thesis ch. 2.1.1 (learned global descriptors); the cosine-similarity matching of VPR-Bench's
CNN techniques (Zaffar et al., IJCV 2021).

Pre-processing (one image -> one (1, C, H, W) float32 NCHW tensor):

- resized to ``input_size`` = (width, height): area interpolation when shrinking, bilinear when
  enlarging;
- ``channels = 1``: grayscale; ``channels = 3``: RGB order (images arrive as OpenCV BGR and are
  converted, since nearly every published network was trained on RGB);
- scaled to [0, 1], then ``(x - mean[c]) / std[c]`` (``mean``/``std``: one value or one per channel).

The network's output for a batch of B images must be (B, D) or flatten to it (e.g. (B, D, 1, 1)).
Descriptors are L2-normalised; the similarity is their dot product (cosine).

Model validation at construction: the file must exist, be a TorchScript archive (a zip, loaded with
``torch.jit.load``) or an ONNX graph (loaded with ONNX Runtime), accept a (1, C, H, W) float32 input
and return a single (1, D)-flattenable output with D >= 1 and finite values. Batched inference is
used when a batch of 2 also works (otherwise images are run one at a time). Every failure raises
:class:`CNNModelError` (a ValueError) naming the file and the reason.

Integrity: the model file is read once, its SHA-256 computed from those bytes and the network loaded
from the same bytes (no window for the file to change in between). ``params()`` records the checksum;
constructing with ``sha256=...`` (which is what loading a saved map does) refuses a model file whose
checksum differs *before* deserialising it. The fitted state stores the reference descriptors
(float32, (N, D)) and the digest again as 32 bytes inside the checksummed tensor file, compared on load.

Security note: TorchScript archives are deserialised by torch's restricted loader and ONNX graphs by
ONNX Runtime; both execute the graph the user supplied. Only load model files you trust.
"""
from __future__ import annotations

import hashlib
import io
import os
import warnings
import zipfile
from typing import Any, Sequence

import cv2
import numpy as np

from ..images import ImageInput, check_image, resize_gray
from .base import REQUIRED, Param, Technique, as_similarity, require

FORMATS = ("torchscript", "onnx")


class CNNModelError(ValueError):
    """A CNN model file that cannot be used: missing, unreadable, of an unknown format, or misbehaving."""


def _as_channel_values(values: Any, channels: int, what: str) -> tuple[float, ...]:
    if isinstance(values, (int, float)):
        values = [values]
    try:
        vals = tuple(float(v) for v in values)
    except TypeError as exc:
        raise ValueError(f"cnn: {what} must be a number or a list of numbers") from exc
    if len(vals) == 1:
        vals = vals * channels
    if len(vals) != channels:
        raise ValueError(f"cnn: {what} needs 1 or {channels} values, got {len(vals)}")
    if not all(np.isfinite(vals)):
        raise ValueError(f"cnn: {what} values must be finite")
    return vals


class _TorchScriptRunner:
    def __init__(self, blob: bytes, path: str) -> None:
        import torch

        self._torch = torch
        try:
            with warnings.catch_warnings():
                # torch >= 2.9 deprecates TorchScript in favour of torch.export; it still loads
                warnings.simplefilter("ignore", DeprecationWarning)
                self._module = torch.jit.load(io.BytesIO(blob), map_location="cpu")
        except Exception as exc:
            raise CNNModelError(f"{path}: not a loadable TorchScript model ({type(exc).__name__}: {exc})") from exc
        self._module.eval()

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        torch = self._torch
        with torch.inference_mode():
            out = self._module(torch.from_numpy(batch))
        if isinstance(out, (tuple, list)):
            if len(out) != 1:
                raise CNNModelError(f"the model returned {len(out)} outputs, expected one descriptor")
            out = out[0]
        if not isinstance(out, torch.Tensor):
            raise CNNModelError(f"the model returned a {type(out).__name__}, expected a tensor")
        return out.detach().to(torch.float32).numpy()


class _OnnxRunner:
    def __init__(self, blob: bytes, path: str) -> None:
        try:
            import onnxruntime as ort
        except ImportError as exc:  # optional dependency (pyproject extra "onnx")
            raise CNNModelError(f"{path}: ONNX models need onnxruntime (pip install vprloc[onnx])") from exc
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1  # frames are small; the service parallelises across requests
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            self._session = ort.InferenceSession(blob, sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as exc:
            raise CNNModelError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from exc
        inputs = self._session.get_inputs()
        if len(inputs) != 1:
            raise CNNModelError(f"{path}: the ONNX model has {len(inputs)} inputs, expected exactly one image input")
        self._input = inputs[0].name
        if len(self._session.get_outputs()) != 1:
            raise CNNModelError(
                f"{path}: the ONNX model has {len(self._session.get_outputs())} outputs, expected one descriptor"
            )

    def __call__(self, batch: np.ndarray) -> np.ndarray:
        (out,) = self._session.run(None, {self._input: batch})
        return np.asarray(out, dtype=np.float32)


def _read_model(path: str) -> bytes:
    if not os.path.exists(path):
        raise CNNModelError(f"{path}: model file does not exist")
    if not os.path.isfile(path):
        raise CNNModelError(f"{path}: model path is not a regular file")
    try:
        with open(path, "rb") as fh:
            blob = fh.read()
    except OSError as exc:
        raise CNNModelError(f"{path}: cannot read the model file ({exc.strerror})") from exc
    if not blob:
        raise CNNModelError(f"{path}: model file is empty")
    return blob


def _open_model(blob: bytes, path: str) -> tuple[str, Any]:
    """(format, runner): a zip archive is tried as TorchScript, anything else as ONNX."""
    if zipfile.is_zipfile(io.BytesIO(blob)):
        return "torchscript", _TorchScriptRunner(blob, path)
    try:
        return "onnx", _OnnxRunner(blob, path)
    except CNNModelError as exc:
        raise CNNModelError(
            f"{path}: neither a TorchScript archive nor a loadable ONNX model ({exc})"
        ) from exc


def _check_input_size(value: list) -> None:
    if any(isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 4096 for v in value):
        raise ValueError(f"input_size must be [width, height], each 1..4096, got {value!r}")


def _check_channels(value: int) -> None:
    if value not in (1, 3):
        raise ValueError(f"channels must be 1 or 3, got {value!r}")


def _check_channel_stat(value: Any, name: str) -> None:
    values = value if isinstance(value, (list, tuple)) else [value]
    if not 1 <= len(values) <= 3 or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in values):
        raise ValueError(f"{name} must be a number or a list of 1 to 3 numbers, got {value!r}")


class CNNDescriptor(Technique):
    """Global descriptors from a user-supplied ONNX/TorchScript network; cosine similarity."""

    name = "cnn"
    needs_user_file = True
    fit_weight = 5.0
    params_spec = {
        "model_path": Param(REQUIRED, str, 1, 4096),
        "input_size": Param([224, 224], list, 2, 2, check=lambda v: _check_input_size(v)),
        "channels": Param(3, int, 1, 3, check=lambda v: _check_channels(v)),
        "mean": Param(0.0, object, check=lambda v: _check_channel_stat(v, "mean")),
        "std": Param(1.0, object, check=lambda v: _check_channel_stat(v, "std")),
        "sha256": Param(None, str, 64, 64, optional=True),
    }
    input = ImageInput(color=True, size=(224, 224), exact=True)

    def input_spec(self) -> ImageInput:
        # exact: a user's network was trained on full decodes; nothing is known about its tolerance
        return ImageInput(color=self.channels == 3, size=self.input_size, exact=True)

    def __init__(
        self,
        model_path: str,
        input_size: Sequence[int] = (224, 224),
        channels: int = 3,
        mean: float | Sequence[float] = 0.0,
        std: float | Sequence[float] = 1.0,
        sha256: str | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(model_path, (str, os.PathLike)) or not str(model_path):
            raise ValueError("cnn: model_path must be a file path")
        try:
            w, h = (int(v) for v in input_size)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"cnn: input_size must be (width, height), got {input_size!r}") from exc
        if w < 1 or h < 1 or w * h > 4096 * 4096:
            raise ValueError(f"cnn: input_size {w}x{h} is out of range")
        if channels not in (1, 3):
            raise ValueError(f"cnn: channels must be 1 or 3, got {channels!r}")
        self.model_path = os.path.abspath(os.fspath(model_path))
        self.input_size = (w, h)
        self.channels = int(channels)
        self.mean = _as_channel_values(mean, self.channels, "mean")
        self.std = _as_channel_values(std, self.channels, "std")
        if any(s == 0 for s in self.std):
            raise ValueError("cnn: std values must be non-zero")
        blob = _read_model(self.model_path)
        self.sha256 = hashlib.sha256(blob).hexdigest()
        if sha256 is not None and sha256 != self.sha256:
            raise CNNModelError(
                f"{self.model_path}: model file has changed since the map was built "
                f"(sha256 {self.sha256[:12]}..., the map records {str(sha256)[:12]}...)"
            )
        self.format, self._run = _open_model(blob, self.model_path)
        self.dim, self._batchable = self._validate()
        self._refs: np.ndarray | None = None  # (N, D) float32, rows L2-normalised

    # -- model checks --------------------------------------------------------------------------
    def _infer(self, batch: np.ndarray) -> np.ndarray:
        try:
            out = self._run(batch)
        except CNNModelError:
            raise
        except Exception as exc:
            w, h = self.input_size
            raise CNNModelError(
                f"{self.model_path}: the model failed on a ({batch.shape[0]}, {self.channels}, {h}, {w}) float32 input "
                f"({type(exc).__name__}: {str(exc).strip()[:300]})"
            ) from exc
        if out.ndim < 1 or out.shape[0] != batch.shape[0]:
            raise CNNModelError(
                f"{self.model_path}: output shape {tuple(out.shape)} for a batch of {batch.shape[0]}; "
                f"expected ({batch.shape[0]}, D) or a shape that flattens to it"
            )
        return out.reshape(batch.shape[0], -1)

    def _validate(self) -> tuple[int, bool]:
        w, h = self.input_size
        probe = np.random.default_rng(0).standard_normal((2, self.channels, h, w)).astype(np.float32)
        one = self._infer(probe[:1])
        dim = one.shape[1]
        if dim < 1:
            raise CNNModelError(f"{self.model_path}: the model returns an empty descriptor")
        if not np.all(np.isfinite(one)):
            raise CNNModelError(f"{self.model_path}: the model returns non-finite values")
        try:
            two = self._infer(probe)
            batchable = two.shape == (2, dim) and np.allclose(two[0], one[0], rtol=1e-3, atol=1e-5)
        except CNNModelError:
            batchable = False
        return dim, batchable

    # -- encoding ------------------------------------------------------------------------------
    def preprocess(self, image: np.ndarray) -> np.ndarray:
        """(C, H, W) float32 network input of one image."""
        image = check_image(image)
        if self.channels == 1:
            x = resize_gray(image, self.input_size)[None]
        else:
            if image.ndim == 2:
                image = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
            elif image.shape[2] == 4:
                image = cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
            ih, iw = image.shape[:2]
            interp = cv2.INTER_AREA if iw >= self.input_size[0] and ih >= self.input_size[1] else cv2.INTER_LINEAR
            x = cv2.cvtColor(cv2.resize(image, self.input_size, interpolation=interp), cv2.COLOR_BGR2RGB)
            x = x.transpose(2, 0, 1)
        x = x.astype(np.float32) * np.float32(1.0 / 255.0)
        mean = np.asarray(self.mean, dtype=np.float32)[:, None, None]
        std = np.asarray(self.std, dtype=np.float32)[:, None, None]
        return (x - mean) / std

    def describe_batch(self, images: Sequence[np.ndarray], batch_size: int = 32) -> np.ndarray:
        """(Q, D) float32 raw network descriptors."""
        out = np.empty((len(images), self.dim), dtype=np.float32)
        step = batch_size if self._batchable else 1
        for i in range(0, len(images), step):
            batch = np.stack([self.preprocess(im) for im in images[i:i + step]])
            desc = self._infer(batch)
            if desc.shape[1] != self.dim:
                raise CNNModelError(f"{self.model_path}: descriptor size changed from {self.dim} to {desc.shape[1]}")
            out[i:i + step] = desc
        return out

    def encode_batch(self, images: Sequence[np.ndarray]) -> np.ndarray:
        """(Q, D) float32 L2-normalised descriptors."""
        desc = self.describe_batch(images)
        norms = np.linalg.norm(desc, axis=1, keepdims=True)
        return np.divide(desc, norms, out=np.zeros_like(desc), where=norms > 0)

    # -- fitting and matching ------------------------------------------------------------------
    def _fit(self, references: list[np.ndarray], progress) -> None:
        chunks = []
        for i in range(0, len(references), 64):
            chunks.append(self.encode_batch(references[i:i + 64]))
            if progress is not None:
                progress(min(i + 64, len(references)) / len(references),
                         f"{min(i + 64, len(references))}/{len(references)} references")
        self._refs = np.concatenate(chunks)

    def match_batch(self, encoded: Any) -> np.ndarray:
        """(Q, N) cosine similarities."""
        if self._refs is None:
            self.n_places  # raises NotFittedError
        q = np.asarray(encoded)
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise ValueError(f"cnn: encoded queries must have shape (Q, {self.dim}), got {q.shape}")
        assert self._refs is not None
        return as_similarity(q.astype(np.float32, copy=False) @ self._refs.T)

    # -- persistence ---------------------------------------------------------------------------
    def params(self) -> dict[str, Any]:
        return {
            "model_path": self.model_path,
            "input_size": list(self.input_size),
            "channels": self.channels,
            "mean": list(self.mean),
            "std": list(self.std),
            "sha256": self.sha256,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        """``descriptors`` (N, D) float32; ``model_sha256`` (32,) uint8, the digest of the model file."""
        if self._refs is None:
            self.n_places  # raises NotFittedError
        assert self._refs is not None
        return {"descriptors": self._refs, "model_sha256": np.frombuffer(bytes.fromhex(self.sha256), dtype=np.uint8)}

    def _load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        digest = require(arrays, "model_sha256", (32,), np.uint8).tobytes().hex()
        if digest != self.sha256:
            raise CNNModelError(
                f"{self.model_path}: model file has changed since the map was built "
                f"(sha256 {self.sha256[:12]}..., the map records {digest[:12]}...)"
            )
        self._refs = require(arrays, "descriptors", (n_places, self.dim), np.float32)
