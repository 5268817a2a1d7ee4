"""Batched DrosoNet ensembles: T fruit-fly networks evaluated as one tensor operation.

Thesis ch. 3.1.1 (Fig. 3.1, DrosoNet), ch. 3.1.2 (Eq. 3.1-3.6, voting), ch. 4 (Eq. 4.1-4.4,
RegionDrosoNet). One DrosoNet maps a 64x32 grayscale image ``x`` (2048 values) to place scores:

1. ``F = x H``: ``H`` is a fixed random binary 2048 x h matrix, ``fan_in`` = 10% of each column is 1
   (205 of 2048), never trained;
2. ``O = 1[F >= the n_active-th largest F]``: the top 50% (96 of h = 192) become 1 (ties stay in);
3. ``s = W O``: ``W`` (h -> N, no bias) is the only learned part, one output per place.

An ensemble holds T such nets; net ``t`` reads input slot ``region_of_net[t]`` (one slot, the whole
image, for DrosoNet and Voting; 41 region slots for RegionDrosoNet).

Decisions where the thesis is silent (``docs/design.md``, "Where the thesis is silent"), each measured on
Nordland (the grids are in ``benchmarks/results/``):

- **Input scale.** ``x`` is the uint8 area-resized image (0..255). The top-50% threshold is invariant
  to positive scaling, so this equals the thesis's [0, 1] input, and keeps ``F`` an exact integer.
- **Centring** (the fly's first step, skipped by FlyNet): optional; ``F = (x - mu) H`` with ``mu``
  the per-pixel mean of the map's reference inputs of that slot, computed as ``x H - mu H``.
- **H from a seed.** Columns are drawn by our own counter-based hash (splitmix64), not NumPy's
  generator, so a model file stores only the seed and the indices are identical on every NumPy version;
  the manifest also stores a checksum of the indices, verified on load.
- **Training.** Cross-entropy, Adam, one image per place; each net is trained independently (the loss
  is the sum over nets of each net's mean loss). ``TrainSchedule.thesis()`` is the thesis's schedule
  (lr 1e-3, 200 epochs; full batch as FlyNet, the thesis not giving a batch size). The default,
  ``DEFAULT_SCHEDULE`` (lr 1e-2, 60 full-batch epochs) was chosen on the Nordland tuning block
  (places 0..999, winter vs summer, tolerance 1) by ``benchmarks/tuning/schedule.py``
  (``results/tuning/schedule.json``; rule: the largest mean R@1 over three votes, within 0.005 of it
  the fewest epochs): lr 1e-2 x 60 epochs 0.489, x 120 epochs 0.493, the thesis's 1e-3 x 200 0.478.
  Full batches: mini-batches of 32 take about 5x longer for the same accuracy (Adam updates all of W
  at every step).
  The thesis's schedule is under-trained (Adam moves a weight by about lr per step: 200 x 1e-3).
- **8-bit weights** (ch. 3.1.1, "dynamic quantization"): per-net symmetric int8 ``W``
  (one scale per net, like PyTorch's per-tensor dynamic quantization). Inference uses the int8 values
  directly with exact int32 accumulation; logits are ``scale * (Wq O)``.

One query is scored by compiled gathers over the sparse H and sums of the active rows of the int8 W
(:mod:`service.vpr._kernels`); a batch by the kernel paths :mod:`service.vpr.cpu` chooses for the CPU
(16 queries per gather, :mod:`service.vpr._batch_kernels`, or dense GEMMs where the CPU has fast int8
products). Integer arithmetic throughout, so every path gives bit-identical codes, logits and votes.
"""
from __future__ import annotations

import contextlib
import hashlib
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from typing import Callable

import numpy as np
import torch

from . import _batch_kernels, _kernels, cpu

INPUT_DIM = 2048  # 64 x 32
_M64 = np.uint64(0xFFFFFFFFFFFFFFFF)

Progress = Callable[[float, str], None]


def _splitmix64(z: np.ndarray) -> np.ndarray:
    """SplitMix64 finaliser on uint64 arrays (wrapping arithmetic): a stable, seedable hash."""
    with np.errstate(over="ignore"):
        z = z + np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        return z ^ (z >> np.uint64(31))


def projection_indices(seed: int, n_nets: int, hidden: int, fan_in: int, input_dim: int = INPUT_DIM) -> np.ndarray:
    """(T, h, fan_in) uint16: for each net and column of H, the sorted rows that are 1.

    Column j of net t takes the ``fan_in`` rows with the smallest hash keys
    ``splitmix64(splitmix64(splitmix64(seed) + t) + j * input_dim + i)``: a uniform random subset.
    """
    if not 0 < fan_in <= input_dim:
        raise ValueError(f"fan_in must be in 1..{input_dim}, got {fan_in}")
    base = _splitmix64(np.array([seed], dtype=np.uint64) & _M64)
    counters = np.arange(hidden * input_dim, dtype=np.uint64).reshape(hidden, input_dim)
    out = np.empty((n_nets, hidden, fan_in), dtype=np.uint16)
    for t in range(n_nets):
        with np.errstate(over="ignore"):
            net_key = _splitmix64(base + np.uint64(t))
            keys = _splitmix64(net_key + counters)
        chosen = np.argpartition(keys, fan_in - 1, axis=1)[:, :fan_in]
        out[t] = np.sort(chosen, axis=1)
    return out


@contextlib.contextmanager
def _torch_threads(n: int):
    """Run a block with torch's intra-op pool at ``n`` threads, then restore the previous setting."""
    previous = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def indices_digest(idx: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(idx).tobytes()).hexdigest()[:16]


@dataclass(frozen=True)
class TrainSchedule:
    """How W is learned: Adam on cross-entropy, ``epochs`` passes, mini-batches of ``batch_size``
    places (``None`` = the full map in one batch, FlyNet's choice)."""

    epochs: int = 200
    lr: float = 1e-3
    batch_size: int | None = None

    def __post_init__(self) -> None:
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be a positive number, got {self.lr}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 or None, got {self.batch_size}")

    @classmethod
    def thesis(cls) -> "TrainSchedule":
        """Thesis ch. 3.2.1 / 4.3.4: Adam, lr 0.001, 200 epochs (full batch, as FlyNet)."""
        return cls(epochs=200, lr=1e-3, batch_size=None)

    def to_dict(self) -> dict:
        return asdict(self)


#: measured on real data to beat the thesis's schedule in a fraction of its time (module docstring)
DEFAULT_SCHEDULE = TrainSchedule(epochs=60, lr=1e-2, batch_size=None)


class _NetStep:
    """One net's gradient for a batch of rows, into ``w.grad[t]``; returns the summed loss. The codes
    stay int8 (binary) and each chunk of rows is converted into a per-thread float buffer, as are its
    logits; the chunks keep the logits within ``rows_per_chunk * N`` values."""

    def __init__(self, codes: torch.Tensor, w: torch.Tensor, rows_per_chunk: int, bf16: bool) -> None:
        self.codes, self.w, self.rows_per_chunk, self.bf16 = codes, w, rows_per_chunk, bf16
        self.local = threading.local()

    def _buffers(self, rows: int) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
        """This thread's (codes, logits, exp) buffers for ``rows`` rows."""
        buf = getattr(self.local, "buf", None)
        if buf is None or buf[0].shape[0] < rows:
            h, n = self.w.shape[1], self.w.shape[2]
            dtype = torch.bfloat16 if self.bf16 else torch.float32
            buf = (torch.empty((rows, h), dtype=dtype), torch.empty((rows, n), dtype=torch.float32),
                   np.empty(n, np.float32))
            self.local.buf = buf
        return buf[0][:rows], buf[1][:rows], buf[2]

    def __call__(self, t: int, rows: torch.Tensor) -> float:
        n = self.w.shape[2]
        full = len(rows) == n
        grad = self.w.grad[t]  # type: ignore[index]
        grad.zero_()
        wt = self.w.detach()[t]
        if self.bf16:
            wt = wt.to(torch.bfloat16)
        loss = 0.0
        for c0 in range(0, len(rows), self.rows_per_chunk):
            sub = rows[c0:c0 + self.rows_per_chunk]
            c, logits, e = self._buffers(len(sub))
            c.copy_(self.codes[t, c0:c0 + len(sub)] if full else self.codes[t].index_select(0, sub))
            if self.bf16:  # bf16 operands, float32 accumulation (codes are exact in bf16)
                logits.copy_(torch.mm(c, wt))
            else:
                torch.mm(c, wt, out=logits)
            loss += _batch_kernels.softmax_grad(logits.numpy(), sub.numpy(), 1.0 / len(rows), e)
            if self.bf16:
                grad += torch.mm(c.T, logits.to(torch.bfloat16)).to(torch.float32)
            else:
                grad.addmm_(c.T, logits)  # C^T dL/dlogits
        return loss


class DrosoEnsemble:
    """T DrosoNets over P input slots; ``fit`` learns W, ``logits``/``logits_batch`` score queries."""

    def __init__(
        self,
        region_of_net: np.ndarray | list[int],
        n_slots: int,
        hidden: int = 192,
        fan_in: int = 205,
        n_active: int | None = None,
        seed: int = 0,
        quantize: bool = True,
        centering: bool = False,
    ) -> None:
        self.region_of_net = np.asarray(region_of_net, dtype=np.int64)
        self.n_nets = int(self.region_of_net.shape[0])
        self.n_slots = int(n_slots)
        self.hidden = int(hidden)
        self.fan_in = int(fan_in)
        self.n_active = int(n_active if n_active is not None else hidden // 2)
        self.seed = int(seed)
        self.quantize = bool(quantize)
        self.centering = bool(centering)
        if self.n_nets < 1 or self.n_slots < 1:
            raise ValueError("an ensemble needs at least one net and one input slot")
        if self.region_of_net.min() < 0 or self.region_of_net.max() >= self.n_slots:
            raise ValueError("region_of_net refers to a slot outside 0..n_slots-1")
        if not 0 < self.n_active <= self.hidden:
            raise ValueError(f"n_active must be in 1..hidden, got {self.n_active}")
        if self.quantize and self.hidden > 258:
            raise ValueError("int8 inference accumulates in int16: hidden must be <= 258 when quantize=True")
        self.idx = projection_indices(self.seed, self.n_nets, self.hidden, self.fan_in)
        self.mu = np.zeros((self.n_slots, INPUT_DIM), dtype=np.float16)
        self.center = np.zeros((self.n_nets, self.hidden), dtype=np.float32)
        self.w: np.ndarray | None = None  # float (T, h, N) when not quantized
        self.wq: np.ndarray | None = None  # int8 (T, h, N) when quantized
        self.scale: np.ndarray | None = None  # float32 (T,)
        self.loss_history: list[float] = []
        self._dense_h: dict[int, tuple[np.ndarray, torch.Tensor]] | None = None

    # -- codes -----------------------------------------------------------------------------------
    @property
    def n_places(self) -> int:
        weights = self.wq if self.quantize else self.w
        if weights is None:
            raise RuntimeError("ensemble is not trained")
        return int(weights.shape[2])

    def _check_inputs(self, x: np.ndarray, batched: bool) -> np.ndarray:
        shape = (self.n_slots, INPUT_DIM)
        if x.dtype != np.uint8 or x.shape[-2:] != shape or x.ndim != (3 if batched else 2):
            want = ("(Q, " if batched else "(") + f"{shape[0]}, {shape[1]}) uint8"
            raise ValueError(f"inputs must be {want}, got {x.shape} {x.dtype}")
        return np.ascontiguousarray(x)

    def _set_center(self) -> None:
        """center[t, j] = sum of mu over column j of net t's H (so F = xH - center)."""
        mu = self.mu.astype(np.float32)
        self.center = np.ascontiguousarray(
            np.take_along_axis(
                mu[self.region_of_net][:, None, :], self.idx.astype(np.int64).reshape(self.n_nets, 1, -1), axis=2
            ).reshape(self.n_nets, self.hidden, self.fan_in).sum(axis=2, dtype=np.float64).astype(np.float32)
        )

    def _slot_products(self, x: np.ndarray, wanted: np.ndarray, dense_path: str):
        """For each input slot holding a wanted net: (slot's nets, (Q, len * h) int32 F + offset, offset),
        by dense GEMMs over the slot's H. ``int_mm``: int8 GEMMs of x - 128 (fits int8; each column of
        H has exactly fan_in ones, so the product is ``x H - 128 * fan_in``); ``fp32``: float GEMMs of x,
        exact (every sum is an integer <= fan_in * 255 < 2**24)."""
        if dense_path == "int_mm":
            # (P, Q, 2048) int8: uint8 v -> v - 128 bitwise, one contiguous (Q, 2048) matrix per slot
            xs = torch.from_numpy(np.ascontiguousarray((x.view(np.int8) ^ np.int8(-128)).transpose(1, 0, 2)))
        else:
            xs = torch.from_numpy(np.ascontiguousarray(x.transpose(1, 0, 2))).to(torch.float32)
        for slot, (slot_nets, dense) in self._dense_slots().items():
            if wanted[slot_nets].any():
                if dense_path == "int_mm":
                    yield slot_nets, torch._int_mm(xs[slot], dense), 128 * self.fan_in
                else:
                    yield slot_nets, torch.mm(xs[slot], dense.to(torch.float32)).to(torch.int32), 0

    def _dense_slots(self) -> dict[int, tuple[np.ndarray, torch.Tensor]]:
        """Per input slot: its nets and their H side by side as a dense int8 (2048, n*h) matrix."""
        if self._dense_h is None:
            slots: dict[int, tuple[np.ndarray, torch.Tensor]] = {}
            for slot in np.unique(self.region_of_net):
                nets = np.flatnonzero(self.region_of_net == slot)
                dense = np.zeros((INPUT_DIM, len(nets) * self.hidden), dtype=np.int8)
                for i, t in enumerate(nets):
                    cols = np.repeat(np.arange(self.hidden) + i * self.hidden, self.fan_in)
                    dense[self.idx[t].reshape(-1).astype(np.int64), cols] = 1
                slots[int(slot)] = (nets, torch.from_numpy(dense))
            self._dense_h = slots
        return self._dense_h

    def _centered(self) -> bool:
        """Whether F subtracts a centre (else F is the integer sum and codes are found on integers)."""
        return self.centering

    def codes_batch(self, x: np.ndarray, nets: np.ndarray | None = None) -> torch.Tensor:
        """(Q, T', h) int8 binary codes O (top n_active of F, ties kept) of ``nets`` (default: all),
        identical to the single-query kernels' codes on every projection path (:mod:`service.vpr.cpu`):
        ``gather`` sums each unit's fan_in pixels for 16 queries at once; ``int_mm`` and ``fp32`` run a
        dense GEMM per slot and binarise its integer sums."""
        x = self._check_inputs(x, batched=True)
        nets = np.arange(self.n_nets) if nets is None else np.asarray(nets, np.int64)
        out = np.zeros((x.shape[0], len(nets), self.hidden), dtype=np.int8)
        dense_path = cpu.path("projection")
        if dense_path == "gather":
            _batch_kernels.codes(_batch_kernels.lane_blocks(x), x.shape[0], self.region_of_net, self.idx,
                                 self.center, self._centered(), self.n_active, nets, out)
            return torch.from_numpy(out)
        wanted = np.zeros(self.n_nets, dtype=bool)
        wanted[nets] = True
        full = np.zeros((x.shape[0], self.n_nets, self.hidden), dtype=np.int8)
        for slot_nets, f, offset in self._slot_products(x, wanted, dense_path):
            _kernels.binarize_products(f.numpy(), offset, slot_nets, self.center, self.n_active, full)
        out[:] = full[:, nets]
        return torch.from_numpy(out)

    # -- training --------------------------------------------------------------------------------
    def fit(
        self,
        x: np.ndarray,
        schedule: TrainSchedule | None = None,
        progress: Progress | None = None,
        chunk: int = 1024,
    ) -> "DrosoEnsemble":
        """Learn W from one input per place: ``x`` is (N, P, 2048) uint8, place n = row n."""
        self.set_weights(self.train_weights(x, schedule, progress=progress, chunk=chunk))
        return self

    def train_weights(
        self,
        x: np.ndarray,
        schedule: TrainSchedule | None = None,
        nets: np.ndarray | list[int] | None = None,
        progress: Progress | None = None,
        chunk: int = 1024,
        threads: int | None = None,
        train_path: str | None = None,
    ) -> np.ndarray:
        """Train the float W of ``nets`` (default: all) and return it, (len(nets), h, N) float32.

        Each net's result depends only on the seed, its own index and its inputs: its initial
        weights come from a generator seeded by ``(seed, net)`` and no step mixes nets (Adam and
        the loss gradient are per net). Training a slice of the nets therefore gives exactly the
        rows that training all of them gives, which lets a cluster train one map's nets in
        independent tasks (:mod:`service.jobs.ray_executor`) and :meth:`set_weights` merge them.

        ``threads``: how many nets train at once (default: every core). Each net's GEMMs run on one
        thread, so the weights do not depend on the count. They do depend on the GEMMs' path,
        ``train_path`` (``fp32`` or ``bf16``; None: the CPU's choice, :mod:`service.vpr.cpu`): both reach
        the same accuracy, but a cluster's tasks must share one path to give one model.
        """
        schedule = schedule or DEFAULT_SCHEDULE
        x = self._check_inputs(x, batched=True)
        nets = np.arange(self.n_nets) if nets is None else np.asarray(nets, dtype=np.int64)
        if nets.ndim != 1 or nets.size == 0 or nets.min() < 0 or nets.max() >= self.n_nets:
            raise ValueError(f"nets must be a non-empty list of net indices in 0..{self.n_nets - 1}")
        if x.shape[0] < 2:
            raise ValueError("training needs at least 2 places")
        if self.centering:
            self.mu = x.mean(axis=0, dtype=np.float64).astype(np.float16)
            self._set_center()
        if threads is not None and threads < 1:
            raise ValueError(f"threads must be >= 1, got {threads}")
        train_path = cpu.path("train") if train_path is None else train_path
        if train_path not in cpu.PATHS["train"]:
            raise ValueError(f"train_path must be one of {', '.join(cpu.PATHS['train'])}, got {train_path!r}")
        with _torch_threads(1):  # one GEMM per net and thread: the threads are over nets
            return self._train(x, schedule, nets, progress, chunk, threads or os.cpu_count() or 1, train_path)

    def initial_weights(self, net: int, n_places: int) -> torch.Tensor:
        """Net ``net``'s initial W, (h, N) float32: ``torch.nn.Linear``'s default uniform initialisation,
        from a generator seeded by ``splitmix64(splitmix64(seed) + net)``."""
        key = _splitmix64(_splitmix64(np.array([self.seed], dtype=np.uint64) & _M64) + np.uint64(net))
        gen = torch.Generator().manual_seed(int(key[0] >> np.uint64(1)))  # manual_seed takes < 2**63
        bound = 1.0 / math.sqrt(self.hidden)
        return (torch.rand((self.hidden, n_places), generator=gen) * 2 - 1) * bound

    def _train(self, x: np.ndarray, schedule: TrainSchedule, nets: np.ndarray, progress: Progress | None,
               chunk: int, threads: int, train_path: str) -> np.ndarray:
        """Adam on the summed per-net mean cross-entropy. Each step runs net by net, nets spread over
        ``threads`` threads: logits = C W (one GEMM, on the ``train`` path of :mod:`service.vpr.cpu`),
        softmax and gradient in place (:func:`service.vpr._batch_kernels.softmax_grad`), then
        dL/dW = C^T G (a second GEMM), in chunks of rows whose logits (~1 MB) stay in cache."""
        n = x.shape[0]
        codes = torch.cat([self.codes_batch(x[i:i + chunk], nets=nets) for i in range(0, n, chunk)])
        codes = codes.permute(1, 0, 2).contiguous()  # (T', N, h) int8, binary
        n_nets = len(nets)
        w = torch.stack([self.initial_weights(int(t), n) for t in nets])
        w.grad = torch.zeros_like(w)
        opt = torch.optim.Adam([w], lr=schedule.lr, fused=True)
        batch = schedule.batch_size or n
        order_gen = torch.Generator().manual_seed(self.seed)  # the mini-batch order, shared by all nets
        rows_per_chunk = max(1, min(batch, (1 << 18) // n))  # ~1 MB of logits: they stay in cache
        step = _NetStep(codes, w, rows_per_chunk, bf16=train_path == "bf16")
        self.loss_history = []  # per epoch: the mean over these nets of each net's mean cross-entropy
        workers = max(1, min(threads, n_nets))
        groups = [list(range(i, n_nets, workers)) for i in range(workers)]
        with ThreadPoolExecutor(max_workers=workers) as pool:
            for epoch in range(schedule.epochs):
                order = torch.randperm(n, generator=order_gen) if batch < n else torch.arange(n)
                epoch_loss = 0.0
                for start in range(0, n, batch):
                    rows = order[start:start + batch]
                    losses = list(pool.map(lambda g: sum(step(t, rows) for t in g), groups))
                    epoch_loss += sum(losses) / n_nets / n
                    with _torch_threads(threads):
                        opt.step()
                self.loss_history.append(epoch_loss)
                if progress is not None:
                    progress((epoch + 1) / schedule.epochs,
                             f"epoch {epoch + 1}/{schedule.epochs} loss {epoch_loss:.4f}")
        return w.detach().numpy()

    def set_weights(self, w: np.ndarray) -> None:
        """Install trained float W, (T, h, N): kept as is, or quantised to int8 (one scale per net)."""
        w = np.asarray(w)
        if w.ndim != 3 or w.shape[:2] != (self.n_nets, self.hidden) or w.shape[2] < 2:
            raise ValueError(f"weights must be ({self.n_nets}, {self.hidden}, N >= 2), got {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError("weights hold non-finite values")
        self._set_weights(w)

    def _set_weights(self, w: np.ndarray) -> None:
        w = np.ascontiguousarray(w, dtype=np.float32)
        if self.quantize:
            scale = np.abs(w).reshape(self.n_nets, -1).max(axis=1) / 127.0
            scale = np.where(scale > 0, scale, 1.0).astype(np.float32)
            self.wq = np.clip(np.rint(w / scale[:, None, None]), -127, 127).astype(np.int8)
            self.scale = scale
            self.w = None
        else:
            self.w = w

    # -- inference -------------------------------------------------------------------------------
    def logits(self, x: np.ndarray) -> np.ndarray:
        """(T, N) float32 logits ``W O`` of one input (P, 2048) uint8."""
        x = self._check_inputs(x, batched=False)
        f = _kernels.project(x, self.region_of_net, self.idx, self.center,
                             np.empty((self.n_nets, self.hidden), np.float32))
        o = _kernels.binarize(f, self.n_active, np.empty((self.n_nets, self.hidden), np.uint8))
        out = np.empty((self.n_nets, self.n_places), np.float32)
        if self.quantize:
            return _kernels.int8_logits(o, self.wq, self.scale, out)
        return _kernels.float_logits(o, self.w, out)

    def _int_logits_of_codes(self, o: np.ndarray, logits_path: str) -> np.ndarray:
        """(Q, T, N) int16 ``Wq O`` of known codes o (Q, T, h) int8, on a ``logits`` path: ``gather`` sums
        the active int8 rows; ``int_mm`` (int8 GEMMs, int32 accumulation) and ``fp32`` (exact: |Wq O| <=
        h * 127 < 2**24) multiply every row. |value| <= h * 127 < 2**15: exact in int16."""
        q = o.shape[0]
        out = np.empty((q, self.n_nets, self.n_places), dtype=np.int16)
        if logits_path == "gather":
            return _batch_kernels.int_logits_of_codes(o, self.wq, out)
        o_t = torch.from_numpy(np.ascontiguousarray(o.transpose(1, 0, 2)))  # (T, Q, h): one matrix per net
        wq = torch.from_numpy(self.wq)
        res = torch.from_numpy(out)
        for t in range(self.n_nets):
            if logits_path == "int_mm":
                res[:, t] = torch._int_mm(o_t[t], wq[t])
            else:
                res[:, t] = torch.mm(o_t[t].to(torch.float32), wq[t].to(torch.float32)).to(torch.int16)
        return out

    def int_logits_batch(self, x: np.ndarray) -> torch.Tensor:
        """(Q, T, N) int16 ``Wq O`` of a batch, exact, on the CPU's paths (:mod:`service.vpr.cpu`); the
        logits are these times ``scale``. Only for quantised ensembles."""
        if not self.quantize:
            raise RuntimeError("integer logits need an int8 (quantised) ensemble")
        x = self._check_inputs(x, batched=True)
        paths = cpu.paths()
        if paths["projection"] == "gather" and paths["logits"] == "gather":
            out = np.empty((x.shape[0], self.n_nets, self.n_places), dtype=np.int16)
            _batch_kernels.int_logits(_batch_kernels.lane_blocks(x), x.shape[0], self.region_of_net, self.idx,
                                      self.center, self._centered(), self.n_active, self.wq, out)
            return torch.from_numpy(out)
        return torch.from_numpy(self._int_logits_of_codes(self.codes_batch(x).numpy(), paths["logits"]))

    def logits_batch(self, x: np.ndarray) -> np.ndarray:
        """(Q, T, N) float32 logits of a batch (Q, P, 2048) uint8; equal to :meth:`logits` per query."""
        if self.quantize:
            a = self.int_logits_batch(x)
            return (a.to(torch.float32) * torch.from_numpy(self.scale)[None, :, None]).numpy()
        # Float weights (FlyNet, small): the single-query kernel per query, so both paths agree exactly.
        o = self.codes_batch(x)
        codes = o.numpy().view(np.uint8)
        res = np.empty((o.shape[0], self.n_nets, self.n_places), np.float32)
        for i in range(o.shape[0]):
            _kernels.float_logits(codes[i], self.w, res[i])
        return res

    def topk_votes(self, x: np.ndarray, k: int, temperature: float = 1.0) -> np.ndarray:
        """(N,) float64 top-K softmax vote of every net (Eq. 4.3-4.4) for one input (P, 2048) uint8,
        int8 ensembles only: the whole chain fused per net (:func:`service.vpr._kernels.region_votes`).
        ``temperature`` divides the logits before the softmax (1 = the thesis)."""
        if not self.quantize:
            raise RuntimeError("the fused vote needs an int8 (quantised) ensemble")
        x = self._check_inputs(x, batched=False)
        out = np.empty(self.n_places, np.float64)
        return _kernels.region_votes(x, self.region_of_net, self.idx, self.center, self._centered(), self.n_active,
                                     self.wq, self._vote_scale(temperature), int(k), _kernels.SOFTMAX, 0.0, out)

    def _vote_scale(self, temperature: float) -> np.ndarray:
        """The int8 logits' per-net factors divided by the vote temperature (float32, as the kernels read)."""
        if self.scale is None:
            raise RuntimeError("the vote needs a trained int8 ensemble")
        if temperature == 1.0:
            return self.scale
        return (self.scale / np.float32(temperature)).astype(np.float32)

    def topk_votes_batch(self, x: np.ndarray, k: int, temperature: float = 1.0) -> np.ndarray:
        """(Q, N) float64: :meth:`topk_votes` of each input of a batch, bit-identical per query, on the
        CPU's paths (:mod:`service.vpr.cpu`; with ``gather`` for both, every stage fused per net)."""
        if not self.quantize:
            raise RuntimeError("the fused vote needs an int8 (quantised) ensemble")
        x = self._check_inputs(x, batched=True)
        if x.shape[0] == 1:  # one query: the single-frame kernel (a batch pays for 16 lanes of gathers)
            return self.topk_votes(x[0], k, temperature)[None]
        scale = self._vote_scale(temperature)
        out = np.empty((x.shape[0], self.n_places), np.float64)
        paths = cpu.paths()
        if paths["projection"] == "gather" and paths["logits"] == "gather":
            return _batch_kernels.votes(_batch_kernels.lane_blocks(x), x.shape[0], self.region_of_net, self.idx,
                                        self.center, self._centered(), self.n_active, self.wq, scale, int(k),
                                        _kernels.SOFTMAX, 0.0, out)
        o = self.codes_batch(x).numpy()
        if paths["logits"] == "gather":
            return _batch_kernels.votes_from_codes(o, self.wq, scale, int(k), out)
        return _kernels.int_topk_vote_batch(self._int_logits_of_codes(o, paths["logits"]), scale, int(k), out)

    def rank_votes(self, x: np.ndarray, k: int, rule: str, offset: float = 0.0) -> np.ndarray:
        """(N,) float64 rank vote (``rule`` borda or reciprocal, :mod:`service.vpr.votes`) of one input,
        every stage fused per net (:func:`service.vpr._kernels.region_votes`); equal bit for bit
        to ``votes.rank_vote`` of the exact integer logits. int8 ensembles only."""
        x = self._check_inputs(x, batched=False)
        code = self._rank_rule(rule)
        out = np.empty(self.n_places, np.float64)
        return _kernels.region_votes(x, self.region_of_net, self.idx, self.center, self._centered(), self.n_active,
                                     self.wq, self.scale, int(k), code, float(offset), out)

    def rank_votes_batch(self, x: np.ndarray, k: int, rule: str, offset: float = 0.0) -> np.ndarray:
        """(Q, N) float64: :meth:`rank_votes` of each input of a batch, bit-identical per query, on the
        CPU's paths (:mod:`service.vpr.cpu`; with ``gather`` for both, every stage fused per net)."""
        x = self._check_inputs(x, batched=True)
        code = self._rank_rule(rule)
        if x.shape[0] == 1:
            return self.rank_votes(x[0], k, rule, offset)[None]
        out = np.empty((x.shape[0], self.n_places), np.float64)
        paths = cpu.paths()
        if paths["projection"] == "gather" and paths["logits"] == "gather":
            return _batch_kernels.votes(_batch_kernels.lane_blocks(x), x.shape[0], self.region_of_net, self.idx,
                                        self.center, self._centered(), self.n_active, self.wq, self.scale, int(k),
                                        code, float(offset), out)
        a = self.int_logits_batch(x).numpy()
        return _kernels.int_votes_batch(a, self.scale, int(k), code, float(offset), out)

    def _rank_rule(self, rule: str) -> int:
        """The kernels' code of a rank ``rule`` (:data:`service.vpr._kernels.BORDA` or RECIPROCAL), once
        the ensemble is checked to run the fused rank vote."""
        if not self.quantize or self.wq is None:
            raise RuntimeError("the fused rank vote needs a trained int8 (quantised) ensemble")
        if rule not in ("borda", "reciprocal"):
            raise ValueError(f"a rank vote is borda or reciprocal, got {rule!r}")
        return _kernels.BORDA if rule == "borda" else _kernels.RECIPROCAL

    # -- persistence -----------------------------------------------------------------------------
    def config(self) -> dict:
        return {
            "region_of_net": self.region_of_net.tolist(), "n_slots": self.n_slots, "hidden": self.hidden,
            "fan_in": self.fan_in, "n_active": self.n_active, "seed": self.seed,
            "quantize": self.quantize, "centering": self.centering,
        }

    def arrays(self) -> dict[str, np.ndarray]:
        weights = {"wq": self.wq, "scale": self.scale} if self.quantize else {"w": self.w}
        if any(v is None for v in weights.values()):
            raise RuntimeError("the ensemble is not trained: nothing to save")
        out: dict[str, np.ndarray] = {k: v for k, v in weights.items() if v is not None}
        if self.centering:
            out["mu"] = self.mu
        return out

    def load_arrays(self, arrays: dict[str, np.ndarray], n_places: int) -> None:
        """Restore trained state, checking every array's dtype and shape."""
        t, h = self.n_nets, self.hidden

        def get(name, shape, dtype):
            arr = arrays.get(name)
            if arr is None:
                raise ValueError(f"model state lacks the array '{name}'")
            if arr.dtype != np.dtype(dtype) or arr.shape != shape:
                raise ValueError(f"array '{name}' is {arr.shape} {arr.dtype}, expected {shape} {np.dtype(dtype)}")
            return np.ascontiguousarray(arr)

        if self.centering:
            self.mu = get("mu", (self.n_slots, INPUT_DIM), np.float16)
            self._set_center()
        if self.quantize:
            self.wq = get("wq", (t, h, n_places), np.int8)
            self.scale = get("scale", (t,), np.float32)
            if not np.all(np.isfinite(self.scale)) or np.any(self.scale <= 0):
                raise ValueError("array 'scale' holds non-positive or non-finite values")
        else:
            self.w = get("w", (t, h, n_places), np.float32)
            if not np.all(np.isfinite(self.w)):
                raise ValueError("array 'w' holds non-finite values")
