"""Kernels chosen by the CPU (service/vpr/cpu.py): the rules, the override and its errors, and every
path of every operation forced on this machine: batch codes, integer logits and votes bit-identical to
the single-frame kernels; training paths (threads, fp32 and bf16) as the rules promise."""
from __future__ import annotations

import itertools

import numpy as np
import pytest

from service.vpr import _kernels, cpu, votes
from service.vpr.drosonet import DrosoEnsemble, TrainSchedule

COMBOS = list(itertools.product(cpu.PATHS["projection"], cpu.PATHS["logits"]))


def info(*flags: str) -> cpu.CpuInfo:
    return cpu.CpuInfo(model="test", flags=frozenset(flags), torch_capability="AVX2", cores=2)


def test_rules_take_the_native_instructions_only():
    assert cpu.default_paths(info("avx2", "fma")) == {"train": "fp32", "projection": "gather", "logits": "gather"}
    assert cpu.default_paths(info("avx2", "avx512f", "avx512_vnni"))["logits"] == "int_mm"
    assert cpu.default_paths(info("avx2", "amx_int8", "amx_bf16"))["logits"] == "int_mm"
    assert cpu.default_paths(info("avx2", "avx512_bf16"))["train"] == "bf16"
    assert cpu.default_paths(info("avx2", "avx512f"))["train"] == "fp32"  # AVX-512 without bf16


def test_cpu_flags_are_read_from_cpuinfo(tmp_path):
    text = ("processor\t: 0\nmodel name\t: Some CPU 9000\nflags\t\t: fpu sse2 avx2 fma avx512_vnni\n\n"
            "processor\t: 1\nmodel name\t: Some CPU 9000\nflags\t\t: fpu\n")
    (tmp_path / "cpuinfo").write_text(text)
    model, flags = cpu._read_cpuinfo(str(tmp_path / "cpuinfo"))
    assert model == "Some CPU 9000" and {"avx2", "fma", "avx512_vnni"} <= flags
    assert cpu._read_cpuinfo(str(tmp_path / "missing")) == ("", set())
    here = cpu.describe()
    assert set(here["kernels"]) == set(cpu.PATHS) and here["cpu"]["cores"] >= 1
    assert all(f in cpu.FLAGS for f in here["cpu"]["flags"])


def test_override_is_checked():
    assert cpu.parse_paths("") == {}
    assert cpu.parse_paths(" logits=fp32 , train=bf16") == {"logits": "fp32", "train": "bf16"}
    for bad, words in (("logits", "expected op=path"), ("speed=fast", "expected op=path"),
                       ("logits=avx", "logits has the paths"), ("train=int_mm", "train has the paths")):
        with pytest.raises(ValueError, match=words) as err:
            cpu.parse_paths(bad)
        assert "\n" not in str(err.value) and cpu.ENV in str(err.value)
    with pytest.raises(ValueError, match="unknown kernel path"):
        with cpu.forced(logits="avx"):
            pass
    chosen = cpu.path("logits")
    with cpu.forced(logits="fp32" if chosen != "fp32" else "gather"):
        assert cpu.path("logits") != chosen
    assert cpu.path("logits") == chosen


@pytest.fixture(scope="module", params=[False, True], ids=["plain", "centred"])
def ensemble(request):
    """An int8 ensemble over 3 slots and 600 places (enough for the vote's candidate shortcut)."""
    rng = np.random.default_rng(11)
    x = rng.integers(0, 256, (600, 3, 2048), dtype=np.uint8)
    ens = DrosoEnsemble(np.array([0, 0, 1, 2, 2]), n_slots=3, hidden=64, seed=5, centering=request.param)
    ens.fit(x, TrainSchedule(epochs=3, lr=1e-2))
    queries = rng.integers(0, 256, (35, 3, 2048), dtype=np.uint8)  # 35: two full lane blocks and a part
    queries[3] = queries[2]  # a repeated query
    queries[4] = 0  # an all-black one: ties everywhere
    return ens, queries


def single_codes(ens, xq):
    f = _kernels.project(xq, ens.region_of_net, ens.idx, ens.center, np.empty((ens.n_nets, ens.hidden), np.float32))
    return _kernels.binarize(f, ens.n_active, np.empty((ens.n_nets, ens.hidden), np.uint8)).astype(np.int8)


@pytest.mark.parametrize("projection,logits", COMBOS)
def test_every_batch_path_equals_the_single_frame_kernels(ensemble, projection, logits):
    ens, queries = ensemble
    codes = np.stack([single_codes(ens, xq) for xq in queries])
    logits_1 = np.stack([ens.logits(xq) for xq in queries])
    for k, temperature in ((20, 0.5), (7, 1.0), (200, 0.5)):  # candidates, and the full pass (k > 32)
        votes_1 = np.stack([ens.topk_votes(xq, k, temperature) for xq in queries])
        with cpu.forced(projection=projection, logits=logits):
            assert np.array_equal(ens.topk_votes_batch(queries, k, temperature), votes_1), (k, temperature)
    with cpu.forced(projection=projection, logits=logits):
        assert np.array_equal(ens.codes_batch(queries).numpy(), codes)
        assert np.array_equal(ens.codes_batch(queries, nets=[4, 1]).numpy(), codes[:, [4, 1]])
        assert np.array_equal(ens.logits_batch(queries), logits_1)
        for n in (1, 16, 17):
            assert np.array_equal(ens.topk_votes_batch(queries[:n], 20, 0.5),
                                  np.stack([ens.topk_votes(xq, 20, 0.5) for xq in queries[:n]]))


@pytest.mark.parametrize("projection,logits", COMBOS)
def test_fused_rank_votes_equal_numpys_on_every_path(ensemble, projection, logits):
    """The rank votes (borda, reciprocal: the default) fused per net, alone and in batches on every
    kernel path, equal service.vpr.votes.rank_vote of the exact integer logits bit for bit, with
    the candidates shortcut (small k) and the full pass (k > 32), ties included (the repeated and
    the all-black queries); a bad rule is refused in one line."""
    ens, queries = ensemble
    a = np.stack([ens.int_logits_batch(xq[None]).numpy()[0] for xq in queries])
    for rule, k, offset in (("reciprocal", 50, 5.0), ("reciprocal", 20, 0.0), ("borda", 7, 0.0),
                            ("borda", 200, 0.0), ("reciprocal", 600, 1.5)):
        want = votes.rank_vote(a, rule, k, offset)
        single = np.stack([ens.rank_votes(xq, k, rule, offset) for xq in queries])
        assert np.array_equal(single, want), (rule, k)
        with cpu.forced(projection=projection, logits=logits):
            assert np.array_equal(ens.rank_votes_batch(queries, k, rule, offset), want), (rule, k)
            for n in (1, 16, 17):
                assert np.array_equal(ens.rank_votes_batch(queries[:n], k, rule, offset), want[:n]), (rule, k, n)
    with pytest.raises(ValueError, match="a rank vote is borda or reciprocal, got 'softmax'"):
        ens.rank_votes(queries[0], 20, "softmax")


def test_rank_vote_kernel_with_heavy_ties():
    """Integer logits with few distinct values (ties at and above the k-th), both branches of the
    kernel: equal to NumPy's rank vote."""
    rng = np.random.default_rng(8)
    for n in (50, 600):
        a = rng.integers(-3, 4, (4, 6, n)).astype(np.int16)
        a[0, 0] = 7  # one net all equal
        for rule, k in (("borda", 5), ("reciprocal", 30), ("borda", n)):
            out = np.empty((4, n))
            code = _kernels.BORDA if rule == "borda" else _kernels.RECIPROCAL
            got = _kernels.int_votes_batch(a, np.ones(6, np.float32), k, code, 2.0, out)
            assert np.array_equal(got, votes.rank_vote(a, rule, k, 2.0)), (n, rule, k)


def test_single_frame_vote_equals_the_full_pass(ensemble):
    """The candidates of the vote (group maxima) change nothing: the same sums as adding every place."""
    ens, queries = ensemble
    a = ens.int_logits_batch(queries).numpy()
    scale = ens._vote_scale(0.5)
    got = _kernels.int_topk_vote_batch(a, scale, 20, np.empty((len(a), ens.n_places)))
    want = np.zeros_like(got)
    for q, t in itertools.product(range(len(a)), range(ens.n_nets)):
        row = a[q, t].astype(np.float32) * scale[t]
        e = _kernels.exp_below(row, np.float32(a[q, t].max()) * scale[t], np.empty_like(row))
        z = np.float32(0.0)
        for v in [e[i::16][: len(e) // 16].astype(np.float32) for i in range(16)]:
            lane = np.float32(0.0)
            for value in v:
                lane = np.float32(lane + value)
            z = np.float32(z + lane)
        for value in e[len(e) - len(e) % 16:]:
            z = np.float32(z + value)
        keep = a[q, t] >= np.sort(a[q, t])[-20]
        want[q] += np.where(keep, (e / z).astype(np.float64), 0.0)
    assert np.array_equal(got, want)


def test_training_weights_do_not_depend_on_the_thread_count():
    rng = np.random.default_rng(3)
    x = rng.integers(0, 256, (40, 2, 2048), dtype=np.uint8)
    ens = DrosoEnsemble([0, 0, 1, 1, 1], 2, hidden=32, seed=4)
    for schedule in (TrainSchedule(epochs=4, lr=1e-2), TrainSchedule(epochs=2, lr=1e-2, batch_size=16)):
        one = ens.train_weights(x, schedule, threads=1)
        assert np.array_equal(ens.train_weights(x, schedule, threads=2), one)
        assert np.array_equal(ens.train_weights(x, schedule, threads=3), one)


def test_bf16_training_path_learns_the_same_references():
    rng = np.random.default_rng(5)
    x = rng.integers(0, 256, (60, 2, 2048), dtype=np.uint8)
    fitted = {}
    for path in cpu.PATHS["train"]:
        with cpu.forced(train=path):
            fitted[path] = DrosoEnsemble([0, 0, 1, 1], 2, hidden=64, seed=2).fit(x, TrainSchedule(epochs=20, lr=1e-2))
    assert not np.array_equal(fitted["fp32"].wq, fitted["bf16"].wq)  # a different path, really taken
    explicit = DrosoEnsemble([0, 0, 1, 1], 2, hidden=64, seed=2)  # as a cluster's driver passes it
    w = explicit.train_weights(x, TrainSchedule(epochs=20, lr=1e-2), train_path="bf16")
    explicit.set_weights(w)
    assert np.array_equal(explicit.wq, fitted["bf16"].wq)
    with pytest.raises(ValueError, match="train_path must be one of fp32, bf16"):
        explicit.train_weights(x, TrainSchedule(epochs=1), train_path="fp16")
    for ens in fitted.values():
        assert ens.loss_history[-1] < 0.3 * ens.loss_history[0]
        assert np.mean(ens.logits_batch(x).sum(axis=1).argmax(axis=1) == np.arange(len(x))) == 1.0
