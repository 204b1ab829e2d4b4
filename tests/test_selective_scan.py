"""selective_scan_fn: Warp and Taichi against the reference, gradients, precisions, stability, argument checks."""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import pytest
import torch

from unilion.autograd.selective_scan import selective_scan_fn
from unilion.kernels import kernel, use_backend

KERNEL_BACKENDS = ["warp", "taichi"]


@dataclass(frozen=True)
class Case:
    length: int
    n: int
    z: bool = True
    D: bool = True
    bias: bool = True
    softplus: bool = True
    groups: int = 0          # 0: B/C as (batch, N, L); else (batch, groups, N, L)
    last: bool = True
    batch: int = 2
    dim: int = 8

    def __str__(self) -> str:
        flags = "".join(f"-{k}" for k in ("z", "D", "bias", "softplus", "last") if getattr(self, k))
        return f"L{self.length}-N{self.n}-g{self.groups}{flags}-b{self.batch}d{self.dim}"


# Every option on and off somewhere, every L and N, L around and beyond the chunk length (64); the long
# sequences keep batch and dim small.
CASES = [
    Case(1, 1, z=False, D=False, bias=False, softplus=False, last=False),
    Case(1, 16, groups=2),
    Case(7, 4),
    Case(7, 16, z=False, bias=False, groups=4, last=False),
    Case(64, 16, D=False, softplus=False, groups=1),
    Case(64, 1, z=False, groups=8),
    Case(130, 16, bias=False, groups=2),
    Case(130, 4, z=False, D=False, softplus=False),
    Case(130, 1, last=False, groups=4),
    Case(130, 16, groups=2, batch=2, dim=64),   # 32 channels per group: CUDA's block-reduced dB/dC
    Case(70, 4, z=False, batch=1, dim=32),      # ... whose warp shuffles also fold lane groups at N < 16
    Case(40, 2, groups=2, batch=1, dim=64),
    Case(2048, 16, batch=1, dim=4),
    Case(2048, 4, z=False, bias=False, groups=2, batch=1, dim=4, last=False),
]


def make_inputs(case: Case, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu",
                seed: int = 0, delta_scale: float = 0.5, delta_shift: float = -1.0) -> dict:
    g = torch.Generator().manual_seed(seed)
    b, d, length, n = case.batch, case.dim, case.length, case.n

    def rand(*shape: int, scale: float = 1.0, shift: float = 0.0) -> torch.Tensor:
        return (torch.randn(*shape, generator=g, dtype=torch.float64) * scale + shift).to(device=device, dtype=dtype)

    bc_shape = (b, n, length) if case.groups == 0 else (b, case.groups, n, length)
    return dict(
        u=rand(b, d, length),
        delta=rand(b, d, length, scale=delta_scale, shift=delta_shift if case.softplus else 0.2),
        A=-(torch.rand(d, n, generator=g, dtype=torch.float64) * 2 + 0.1).to(device=device, dtype=dtype),
        B=rand(*bc_shape), C=rand(*bc_shape),
        D=rand(d) if case.D else None,
        z=rand(b, d, length) if case.z else None,
        delta_bias=rand(d, scale=0.1) if case.bias else None,
    )


def run(inputs: dict, case: Case, backend: str):
    return selective_scan_fn(**inputs, delta_softplus=case.softplus, return_last_state=case.last, backend=backend)


def rel_err(x: torch.Tensor, ref: torch.Tensor) -> float:
    """Max error relative to the largest reference magnitude."""
    scale = ref.abs().max().item()
    return (x.double() - ref.double()).abs().max().item() / (scale if scale > 0 else 1.0)


def outputs_and_grads(inputs: dict, case: Case, backend: str, seed: int = 1):
    leaves = {k: (v.clone().requires_grad_() if v is not None else None) for k, v in inputs.items()}
    result = run(leaves, case, backend)
    out, last = result if case.last else (result, None)
    g = torch.Generator().manual_seed(seed)
    loss = (out * torch.randn(out.shape, generator=g, dtype=out.dtype).to(out.device)).sum()
    if last is not None:
        loss = loss + (last * torch.randn(last.shape, generator=g, dtype=last.dtype).to(last.device)).sum()
    loss.backward()
    grads = {k: v.grad for k, v in leaves.items() if v is not None}
    return out.detach(), None if last is None else last.detach(), grads


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
@pytest.mark.parametrize("case", CASES, ids=str)
def test_forward_matches_reference(backend_name, case, device):
    inputs = make_inputs(case, device=device)
    ref = run({k: None if v is None else v.cpu() for k, v in inputs.items()}, case, "reference")
    got = run(inputs, case, backend_name)
    if case.last:
        (out, last), (ref_out, ref_last) = got, ref
        assert last.shape == (case.batch, case.dim, case.n) and last.dtype == torch.float32
        assert rel_err(last.cpu(), ref_last) < 1e-5
    else:
        out, ref_out = got, ref
    assert isinstance(out, torch.Tensor) and out.shape == (case.batch, case.dim, case.length)
    assert out.device == inputs["u"].device and out.dtype == torch.float32
    assert rel_err(out.cpu(), ref_out) < 1e-5


@pytest.mark.parametrize("case", [Case(1, 16, batch=1, dim=64), Case(130, 16, groups=2, batch=2, dim=64)], ids=str)
def test_b_and_c_off_16_byte_alignment_match_reference(case, device):
    """B and C as views one float past a 16-byte boundary (at L = 1 their transpose is the view itself): the
    CUDA kernels load B / C rows as 16-byte vectors, so the Warp scan must realign them."""
    inputs = make_inputs(case, device=device)
    for name in ("B", "C"):
        padded = torch.cat([inputs[name].new_zeros(1), inputs[name].reshape(-1)])
        inputs[name] = padded[1:].view(inputs[name].shape)
        assert inputs[name].data_ptr() % 16 != 0
    _, _, ref = outputs_and_grads({k: None if v is None else v.cpu() for k, v in inputs.items()}, case, "reference")
    out, _, got = outputs_and_grads(inputs, case, "warp")
    ref_out = run({k: None if v is None else v.cpu() for k, v in inputs.items()}, case, "reference")[0]
    assert rel_err(out.cpu(), ref_out) < 1e-5
    for name in ref:
        assert rel_err(got[name].cpu(), ref[name]) < 5e-5, name


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
@pytest.mark.parametrize("case", [c for c in CASES if c.length > 1 or c.groups], ids=str)
def test_backward_matches_reference_autograd(backend_name, case, device):
    inputs = make_inputs(case, device=device)
    _, _, ref = outputs_and_grads({k: None if v is None else v.cpu() for k, v in inputs.items()}, case, "reference")
    _, _, got = outputs_and_grads(inputs, case, backend_name)
    assert got.keys() == ref.keys()
    for name in ref:
        assert got[name].shape == ref[name].shape, name
        assert rel_err(got[name].cpu(), ref[name]) < 5e-5, name


@pytest.mark.parametrize("chunk,sub,keep_starts,by_state,prefetch,piece", [
    (16, 4, False, False, 1, 0), (32, 2, False, False, 1, 0), (32, 8, False, False, 1, 0), (64, 64, False, False, 1, 0),
    (16, 4, True, False, 1, 0), (32, 2, True, False, 1, 0), (64, 2, True, False, 1, 0), (32, 4, False, False, 1, 0),
    (16, 1, False, True, 1, 0), (8, 1, False, True, 1, 0), (64, 2, True, False, 4, 0), (16, 4, False, False, 3, 0),
    (64, 2, False, False, 8, 4), (32, 4, False, False, 1, 8), (16, 2, False, False, 3, 16), (64, 2, True, False, 8, -2),
    (32, 4, True, False, 1, -3)])
@pytest.mark.parametrize("case", [Case(1, 16, groups=2), Case(130, 16, groups=2, batch=2, dim=64),
                                  Case(150, 4, z=False, D=False, bias=False, softplus=False),
                                  Case(300, 1, last=False, groups=4)], ids=str)
def test_warp_chunk_parallel_schedule_matches_reference(chunk, sub, keep_starts, by_state, prefetch, piece, case):
    """The CUDA schedule (one thread per (chunk, channel), carries across chunks; 64x2 with kept sub-chunk starts
    is the CUDA default, whose shuffles and thread pairs only run on CUDA), run on the CPU. With pieces, the
    forward saves a state every ``piece`` steps, at steps the prefetched output pass reaches mid-group too; a
    negative ``piece`` is -keep_every instead (a kept start every that many sub-chunks)."""
    from unilion.kernels.selective_scan import warp

    plan = warp.Plan(True, chunk, sub, keep_starts=keep_starts, by_state=by_state, prefetch=prefetch,
                     piece=max(piece, 0), keep_every=max(-piece, 1))
    check_plan_against_reference(plan, case, torch.device("cpu"))


@pytest.mark.parametrize("chunk,sub,prefetch,piece", [(64, 2, 8, 4), (32, 4, 1, 8), (16, 2, 3, 8), (64, 2, 8, 32)])
@pytest.mark.parametrize("case", [Case(1, 16, groups=2), Case(130, 16, groups=2, batch=2, dim=64),
                                  Case(150, 4, z=False, D=False, bias=False, softplus=False),
                                  Case(300, 1, last=False, groups=4)], ids=str)
def test_warp_recomputed_piece_states_match_reference(chunk, sub, prefetch, piece, case):
    """``Plan.recompute_pieces``: the forward saves the chunk start states only, the backward recomputes the piece
    states from them (``piece_starts``), including chunks cut short by L and pieces cut short by the chunk's end."""
    from unilion.kernels.selective_scan import warp

    plan = warp.Plan(True, chunk, sub, prefetch=prefetch, piece=piece, recompute_pieces=True)
    check_plan_against_reference(plan, case, torch.device("cpu"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the CUDA-only schedule options need a GPU")
@pytest.mark.parametrize("options", [dict(), dict(shuffle=True), dict(shuffle=True, split=2),
                                     dict(shuffle=True, split=2, keep_starts=True), dict(keep_starts=True),
                                     dict(shuffle=True, split=4, keep_starts=True),
                                     dict(shuffle=True, split=2, keep_starts=True, prefetch=4),
                                     dict(shuffle=True, split=2, keep_starts=True, prefetch=3),
                                     dict(chunk=8, sub=1, by_state=True), dict(shuffle=True, partials=True),
                                     dict(shuffle=True, split=2, keep_starts=True, partials=True),
                                     dict(shuffle=True, split=4, keep_starts=True, partials=True),
                                     dict(shuffle=True, split=2, keep_starts=True, backward_registers=96),
                                     dict(shuffle=True, split=2, piece=4, prefetch=8),
                                     dict(shuffle=True, split=2, piece=16, partials=True, backward_registers=128),
                                     dict(shuffle=True, split=2, piece=4, prefetch=8, recompute_pieces=True),
                                     dict(shuffle=True, split=2, piece=8, recompute_pieces=True,
                                          backward_registers=144),
                                     dict(shuffle=True, split=2, keep_starts=True, keep_every=2, prefetch=8)],
                         ids=str)
@pytest.mark.parametrize("case", [Case(130, 16, groups=2, batch=2, dim=64), Case(70, 4, z=False, batch=1, dim=32),
                                  Case(40, 2, groups=2, batch=1, dim=64), Case(33, 16, batch=1, dim=4)], ids=str)
def test_warp_cuda_schedule_options_match_reference(options, case):
    """The chunk-parallel schedule's CUDA-only options (dB/dC warp shuffles or tile sums, two threads per
    (chunk, channel), kept sub-chunk starts, state by state) against the CPU reference."""
    from unilion.kernels.selective_scan import warp

    options = {"chunk": 32, "sub": 2, **options}
    check_plan_against_reference(warp.Plan(True, options.pop("chunk"), options.pop("sub"), **options), case,
                                 torch.device("cuda"))


@pytest.mark.skipif(not torch.cuda.is_available(), reason="the per-warp dB/dC slices are a CUDA option")
def test_warp_cuda_partials_give_the_same_gradients_every_run():
    """With ``Plan.partials`` no gradient is summed by atomics: two backward runs agree bit for bit."""
    from unilion.kernels.selective_scan import warp

    case = Case(1000, 16, groups=2, batch=2, dim=256)
    x = make_inputs(case, device=torch.device("cuda"), seed=3)
    args = (x["u"], x["delta"], x["A"], x["B"], x["C"], x["D"], x["z"], x["delta_bias"], True)
    plan = dataclasses.replace(warp.Plan.for_device(torch.device("cuda")), partials=True)
    _, _, saved = warp.forward(*args, True, plan)
    grad_out = torch.randn(case.batch, case.dim, case.length, device="cuda")
    first, second = (warp.backward(grad_out, None, *args, saved, plan) for _ in range(2))
    for name, a, b in zip(("du", "ddelta", "dA", "dB", "dC", "dD", "dz", "ddelta_bias"), first, second):
        assert torch.equal(a, b), name


@contextlib.contextmanager
def uninitialised_memory_as_nan() -> Iterator[None]:
    """``torch.empty`` and its kin fill floats with NaN inside (PyTorch's deterministic mode)."""
    previous = torch.are_deterministic_algorithms_enabled(), torch.utils.deterministic.fill_uninitialized_memory
    torch.use_deterministic_algorithms(True)
    torch.utils.deterministic.fill_uninitialized_memory = True
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(previous[0])
        torch.utils.deterministic.fill_uninitialized_memory = previous[1]


def test_uninitialised_memory_as_nan_fills_empty_tensors():
    with uninitialised_memory_as_nan():
        assert torch.empty(4).isnan().all()


@pytest.mark.parametrize("case", [Case(130, 16, groups=2, batch=2, dim=64), Case(7, 4, z=False, D=False, bias=False)],
                         ids=str)
def test_warp_sequential_schedule_writes_every_gradient_entry(case):
    """The CPU's sequential schedule (the default there) against the reference, its outputs allocated as NaN."""
    from unilion.kernels.selective_scan import warp

    check_plan_against_reference(warp.Plan.for_device(torch.device("cpu")), case, torch.device("cpu"))


def check_plan_against_reference(plan, case: Case, device: torch.device) -> None:
    """Forward and backward of the Warp scan under ``plan`` on ``device`` equal the float64 CPU reference."""
    from unilion.kernels.selective_scan import reference, warp

    x = make_inputs(case, dtype=torch.float64, seed=5)
    B, C = (x[k] if case.groups else x[k].unsqueeze(1) for k in ("B", "C"))
    args = (x["u"], x["delta"], x["A"], B.contiguous(), C.contiguous(), x["D"], x["z"], x["delta_bias"],
            case.softplus)
    on_device = tuple(t.to(device) if isinstance(t, torch.Tensor) else t for t in args)
    out, last, saved = warp.forward(*on_device, True, plan)
    ref_out, ref_last, ref_saved = reference.forward(*args, True)
    saves_pieces = plan.parallel and plan.piece and not plan.recompute_pieces
    per_chunk = plan.chunk // plan.piece if saves_pieces else 1  # a state a piece, or a chunk
    expected_states = math.ceil(case.length / plan.chunk) * per_chunk
    assert saved.states.shape == (case.batch, case.dim, expected_states, case.n)
    assert plan.saved_states(case.length) == expected_states
    assert rel_err(out.cpu(), ref_out) < 1e-12 and rel_err(last.cpu(), ref_last) < 1e-12
    g = torch.Generator().manual_seed(9)
    grad_out = torch.randn(out.shape, generator=g, dtype=torch.float64)
    grad_last = torch.randn(last.shape, generator=g, dtype=torch.float64) if case.last else None
    with uninitialised_memory_as_nan():  # an output entry the kernels miss would show as NaN
        got = warp.backward(grad_out.to(device), None if grad_last is None else grad_last.to(device), *on_device,
                            saved, plan)
    ref = reference.backward(grad_out, grad_last, *args, ref_saved)
    for name, a, b in zip(("du", "ddelta", "dA", "dB", "dC", "dD", "dz", "ddelta_bias"), got, ref):
        assert (a is None) == (b is None), name
        if a is not None:
            assert rel_err(a.cpu(), b) < 1e-11, name


def time_major(x: torch.Tensor, gap: int = 0) -> torch.Tensor:
    """x (batch, dim, L) as a transposed (batch, L, dim + gap) tensor's first ``dim`` columns (gap > 0: not
    dense, as mamba's in_proj output split into x | z is)."""
    batch, dim, length = x.shape
    store = torch.full((batch, length, dim + gap), float("nan"), dtype=x.dtype, device=x.device)
    store[..., :dim] = x.transpose(1, 2)
    return store[..., :dim].transpose(1, 2)


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
@pytest.mark.parametrize("case", [Case(130, 16, groups=2, batch=2, dim=64), Case(7, 4, bias=False)], ids=str)
def test_strided_inputs_match_contiguous(backend_name, case, device):
    """u, delta time-major, z a non-dense time-major slice, the output gradient time-major: same results as
    contiguous inputs (the Warp CUDA schedule reads them in place)."""
    inputs = make_inputs(case, device=device)
    out, last, grads = outputs_and_grads(inputs, case, "reference")
    strided = dict(inputs, u=time_major(inputs["u"]), delta=time_major(inputs["delta"]),
                   z=time_major(inputs["z"], gap=5) if case.z else None)
    assert_strided_run_matches(strided, (out, last, grads), case, backend_name, weight_layout=time_major)


def assert_strided_run_matches(strided: dict, expected: tuple, case: Case, backend: str,
                               weight_layout: Callable[[torch.Tensor], torch.Tensor] = lambda w: w) -> None:
    """``strided`` inputs (their strides kept on the leaves) give ``outputs_and_grads``' (out, last, grads) of the
    same values contiguous; the output's weight (the output gradient) laid out by ``weight_layout``."""
    out, last, grads = expected
    leaves = {k: (v.detach().requires_grad_() if v is not None else None) for k, v in strided.items()}
    for name, leaf in leaves.items():
        assert leaf is None or leaf.stride() == strided[name].stride(), name
    result = run(leaves, case, backend)
    got_out, got_last = result if case.last else (result, None)
    assert rel_err(got_out, out) < 1e-5
    if case.last:
        assert rel_err(got_last, last) < 1e-5
    g = torch.Generator().manual_seed(1)  # the seed outputs_and_grads weighs the output with
    weight = torch.randn(got_out.shape, generator=g, dtype=got_out.dtype).to(got_out.device)
    loss = (got_out * weight_layout(weight)).sum()
    if case.last:
        last_weight = torch.randn(got_last.shape, generator=g, dtype=got_last.dtype).to(got_out.device)
        loss = loss + (got_last * last_weight).sum()
    loss.backward()
    for name, ref in grads.items():
        assert rel_err(leaves[name].grad, ref) < 5e-5, name


def rows_major(x: torch.Tensor, gap: int = 0) -> torch.Tensor:
    """B or C (..., N, L) as a transposed (..., L, N + gap) tensor's first N columns (gap 0: time-major, the rows the
    kernels read; gap > 0: not dense, as a split of x_proj's output is)."""
    n = x.shape[-2]
    store = torch.full((*x.shape[:-2], x.shape[-1], n + gap), float("nan"), dtype=x.dtype, device=x.device)
    store[..., :n] = x.transpose(-1, -2)
    return store[..., :n].transpose(-1, -2)


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
@pytest.mark.parametrize("gap", [0, 3])
@pytest.mark.parametrize("case", [Case(130, 16, groups=2, batch=2, dim=64), Case(7, 4, bias=False)], ids=str)
def test_time_major_and_gapped_b_c_match_contiguous(backend_name, gap, case, device):
    """B and C as time-major views (gap 0) or non-dense slices (gap 3): the output and every gradient as with
    contiguous B and C."""
    inputs = make_inputs(case, device=device)
    out, last, grads = outputs_and_grads(inputs, case, "reference")
    strided = dict(inputs, B=rows_major(inputs["B"], gap), C=rows_major(inputs["C"], gap))
    assert_strided_run_matches(strided, (out, last, grads), case, backend_name)


def test_time_major_b_reaches_the_warp_kernels_without_a_copy():
    """A time-major B passes ``selective_scan_fn``'s layout step as is, and the Warp backend's rows of it are its
    own storage; a gapped one is copied once, time-major."""
    from unilion.autograd.selective_scan import _rows_layout
    from unilion.kernels.selective_scan import warp

    B = rows_major(torch.randn(2, 1, 16, 40))
    assert _rows_layout(B) is B
    assert warp._transposed_rows(B).data_ptr() == B.data_ptr()
    gapped = rows_major(torch.randn(2, 1, 16, 40), gap=3)
    copied = _rows_layout(gapped)
    assert torch.equal(copied, gapped) and copied.transpose(-1, -2).is_contiguous()
    contiguous = torch.randn(2, 1, 16, 40)
    assert _rows_layout(contiguous) is contiguous


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
def test_what_the_backward_keeps_goes_through_saved_tensor_hooks(backend_name, device):
    """Everything the Function keeps for its backward (the inputs and the backend's saved tensors: chunk states, and
    the Warp forward's B / C rows) goes through autograd's saved-tensor hooks, so ``save_on_cpu`` and non-reentrant
    checkpointing can offload or drop it: here every saved tensor is packed as a copy, the originals' storage is
    overwritten before the backward, and the gradients still match a plain run."""
    case = Case(130, 4, groups=2, batch=2, dim=8, last=False)
    inputs = make_inputs(case, device=device)
    _, _, want = outputs_and_grads(inputs, case, backend_name)
    packed: list[torch.Tensor] = []

    def pack(t: torch.Tensor) -> torch.Tensor:
        copy = t.detach().clone()
        packed.append(t)
        return copy

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        leaves = {k: (v.clone().requires_grad_() if v is not None else None) for k, v in inputs.items()}
        out = run(leaves, case, backend_name)
    # u, delta, A, B, C, D, z, delta_bias, then the chunk states (and Warp's B / C rows)
    assert len(packed) == {"warp": 11, "taichi": 9}[backend_name]
    for t in packed[8:]:  # the backend's own: overwritten, so a backward reading the originals would be wrong
        t.detach().fill_(float("nan"))
    g = torch.Generator().manual_seed(1)  # the seed outputs_and_grads weighs the output with
    (out * torch.randn(out.shape, generator=g, dtype=out.dtype).to(out.device)).sum().backward()
    for name, ref in want.items():
        assert rel_err(leaves[name].grad, ref) < 1e-6, name


@pytest.mark.parametrize("parallel", [False, True], ids=["sequential", "chunk-parallel"])
def test_warp_b_c_gradients_take_their_inputs_layout(parallel):
    """The Warp backward's dB / dC: the kernels' rows as they are (no copy) for time-major B / C, contiguous for
    contiguous ones; the same values either way. The forward's saved rows of time-major B / C are views of them."""
    from unilion.kernels.selective_scan import warp

    case = Case(70, 4, groups=2, batch=2, dim=8)
    x = make_inputs(case, dtype=torch.float64, seed=4)
    plan = warp.Plan(True, 16, 4) if parallel else warp.Plan(False, 16, 4)
    grad_out = torch.randn(x["u"].shape, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    grads = {}
    for layout in ("contiguous", "time-major"):
        B, C = (x[k].contiguous() if layout == "contiguous" else rows_major(x[k]) for k in ("B", "C"))
        args = (x["u"], x["delta"], x["A"], B, C, x["D"], x["z"], x["delta_bias"], True)
        saved = warp.forward(*args, True, plan)[2]
        if layout == "time-major":
            assert saved.b_rows.data_ptr() == B.data_ptr() and saved.c_rows.data_ptr() == C.data_ptr()
        grads[layout] = warp.backward(grad_out, None, *args, saved, plan)[3:5]
        for grad, given in zip(grads[layout], (B, C)):
            assert grad.shape == given.shape and grad.stride() == given.stride(), layout
    for a, b in zip(grads["contiguous"], grads["time-major"]):
        assert torch.equal(a, b)
    # the chunk states alone (rows left out, or a bare tensor) give the same gradients: the rows are made anew
    for states_only in ((saved.states,), saved.states):
        again = warp.backward(grad_out, None, *args, states_only, plan)[3:5]
        assert all(torch.equal(a, b) for a, b in zip(again, grads["time-major"]))


@pytest.mark.parametrize("case", [Case(130, 16, groups=2, batch=2, dim=64), Case(70, 4, D=False)], ids=str)
def test_warp_chunk_parallel_schedule_reads_strided_arrays_in_place(case):
    """The chunk-parallel schedule on time-major and gapped arrays, run on the CPU: output (laid out as u) and
    gradients (as their inputs) equal those of contiguous arrays."""
    from unilion.kernels.selective_scan import warp

    x = make_inputs(case, dtype=torch.float64, seed=2)
    B, C = (x[k] if case.groups else x[k].unsqueeze(1) for k in ("B", "C"))
    plan = warp.Plan(True, 16, 4)
    g = torch.Generator().manual_seed(3)
    grad_out = torch.randn(x["u"].shape, generator=g, dtype=torch.float64)
    dense = (x["u"], x["delta"], x["A"], B.contiguous(), C.contiguous(), x["D"], x["z"], x["delta_bias"], True)
    strided = (time_major(x["u"]), time_major(x["delta"], gap=3), *dense[2:6],
               time_major(x["z"], gap=7), *dense[7:])
    results = []
    for args, dout in ((dense, grad_out), (strided, time_major(grad_out, gap=2))):
        out, last, saved = warp.forward(*args, True, plan)
        results.append((out, last, *warp.backward(dout, None, *args, saved, plan)))
    assert results[1][0].stride(1) == 1  # time-major, as u
    assert results[1][2].stride(1) == 1 and results[1][3].stride(1) == 1  # du, ddelta
    for name, a, b in zip(("out", "last", "du", "ddelta", "dA", "dB", "dC", "dD", "dz", "ddelta_bias"), *results):
        assert (a is None) == (b is None), name
        if a is not None:
            assert torch.allclose(a, b, rtol=1e-12, atol=1e-12), name


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
def test_backward_float64_matches_reference_across_chunks(backend_name):
    case = Case(150, 4, groups=2, batch=2, dim=4)
    inputs = make_inputs(case, dtype=torch.float64, seed=3)
    _, _, ref = outputs_and_grads(inputs, case, "reference")
    _, _, got = outputs_and_grads(inputs, case, backend_name)
    for name in ref:
        assert got[name].dtype == torch.float64
        assert rel_err(got[name], ref[name]) < 1e-10, name


@pytest.mark.parametrize("case", [Case(5, 2, groups=2, batch=1, dim=2), Case(3, 3, z=False, D=False, bias=False,
                                                                          softplus=False, batch=2, dim=1)], ids=str)
def test_gradcheck_float64(backend, case):
    inputs = make_inputs(case, dtype=torch.float64, seed=5)
    names = [k for k, v in inputs.items() if v is not None]

    def fn(*tensors):
        return run(dict(inputs, **dict(zip(names, tensors))), case, backend)

    tensors = tuple(inputs[k].clone().requires_grad_() for k in names)
    assert torch.autograd.gradcheck(fn, tensors, eps=1e-6, atol=1e-6, rtol=1e-4)


def test_gradcheck_float64_over_a_chunk_boundary():
    case = Case(70, 2, groups=1, batch=1, dim=2)
    inputs = make_inputs(case, dtype=torch.float64, seed=6)
    names = [k for k, v in inputs.items() if v is not None]
    for name in KERNEL_BACKENDS:
        def fn(*tensors):
            return run(dict(inputs, **dict(zip(names, tensors))), case, name)

        tensors = tuple(inputs[k].clone().requires_grad_() for k in names)
        assert torch.autograd.gradcheck(fn, tensors, eps=1e-6, atol=1e-6, rtol=1e-4, fast_mode=True), name


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_close_to_float32(backend, dtype):
    case = Case(130, 16, groups=2)
    inputs = make_inputs(case, dtype=dtype)
    out, last = run(inputs, case, backend)
    assert out.dtype == dtype and last.dtype == torch.float32
    ref_out, ref_last = run({k: None if v is None else v.float() for k, v in inputs.items()}, case, backend)
    assert rel_err(out.float(), ref_out) < 1e-2
    assert rel_err(last, ref_last) < 1e-2
    leaves = {k: (v.clone().requires_grad_() if v is not None else None) for k, v in inputs.items()}
    run(leaves, case, backend)[0].float().sum().backward()
    for name, v in leaves.items():
        if v is not None:
            assert v.grad.dtype == dtype and torch.isfinite(v.grad.float()).all(), name


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
@pytest.mark.parametrize("softplus", [True, False])
def test_long_sequence_with_large_delta_stays_finite(backend_name, softplus):
    case = Case(4096, 16, softplus=softplus, batch=1, dim=4)
    inputs = make_inputs(case, delta_scale=10.0, delta_shift=30.0)
    inputs["delta"] = inputs["delta"].abs()
    out, last, grads = outputs_and_grads(inputs, case, backend_name)
    assert torch.isfinite(out).all() and torch.isfinite(last).all()
    for name, g in grads.items():
        assert torch.isfinite(g).all(), name


@pytest.mark.parametrize("backend_name", KERNEL_BACKENDS)
def test_backward_keeps_only_chunk_states(backend_name):
    case = Case(300, 4, batch=2, dim=3)
    x = make_inputs(case)
    B, C = x["B"].unsqueeze(1), x["C"].unsqueeze(1)
    out, last, saved = kernel("selective_scan", "forward", backend_name)(
        x["u"], x["delta"], x["A"], B, C, x["D"], x["z"], x["delta_bias"], True, True)
    states, *rows = saved
    chunks = states.shape[2]
    assert states.shape == (2, 3, chunks, 4) and chunks == math.ceil(300 / 64)
    # beyond the states, at most B and C again (the rows a backend reads): O(batch * N * L), never per channel
    assert len(rows) <= 2 and all(r.numel() == B.numel() for r in rows)
    _, _, none_saved = kernel("selective_scan", "forward", backend_name)(
        x["u"], x["delta"], x["A"], B, C, x["D"], x["z"], x["delta_bias"], True, False)
    assert none_saved is None


def test_return_convention_and_backend_context():
    case = Case(10, 4, last=False)
    x = make_inputs(case)
    y = selective_scan_fn(x["u"], x["delta"], x["A"], x["B"], x["C"])
    assert isinstance(y, torch.Tensor) and y.shape == x["u"].shape
    y2, last = selective_scan_fn(x["u"], x["delta"], x["A"], x["B"], x["C"], return_last_state=True)
    torch.testing.assert_close(y, y2)
    assert last.shape == (2, 8, 4)
    with use_backend("reference"):
        ref = selective_scan_fn(x["u"], x["delta"], x["A"], x["B"], x["C"])
    assert rel_err(y, ref) < 1e-5
    # the functional form with everything positional, as mamba-ssm callers write it
    full = selective_scan_fn(x["u"], x["delta"], x["A"], x["B"], x["C"], x["D"], x["z"], x["delta_bias"], True,
                             False)
    assert full.shape == x["u"].shape


BAD_ARGUMENTS = [
    ("u", dict(u=torch.zeros(2, 8)), ValueError),
    ("u", dict(u=torch.zeros(2, 8, 10, dtype=torch.int64)), TypeError),
    ("u", dict(u=[[0.0]]), TypeError),
    ("delta", dict(delta=torch.zeros(2, 8, 11)), ValueError),
    ("delta", dict(delta=torch.zeros(2, 8, 10, dtype=torch.int32)), TypeError),
    ("A", dict(A=torch.zeros(7, 4)), ValueError),
    ("A", dict(A=torch.zeros(8, 4, 1)), ValueError),
    ("A", dict(A=torch.zeros(8, 4, dtype=torch.complex64)), TypeError),
    ("A", dict(A=torch.zeros(8, 0)), ValueError),
    ("B", dict(B=torch.zeros(2, 5, 10)), ValueError),
    ("B", dict(B=torch.zeros(2, 3, 4, 10)), ValueError),       # 3 groups do not divide dim 8
    ("B", dict(B=torch.zeros(2, 4, 10, 1, 1)), ValueError),
    ("C", dict(C=torch.zeros(2, 2, 4, 10)), ValueError),       # groups differ from B's
    ("C", dict(C=torch.zeros(2, 4, 9)), ValueError),
    ("D", dict(D=torch.zeros(7)), ValueError),
    ("z", dict(z=torch.zeros(2, 8, 9)), ValueError),
    ("delta_bias", dict(delta_bias=torch.zeros(8, 1)), ValueError),
    ("delta_bias", dict(delta_bias=torch.zeros(8, dtype=torch.int64)), TypeError),
    ("delta_softplus", dict(delta_softplus=1), TypeError),
    ("return_last_state", dict(return_last_state="yes"), TypeError),
    ("B", dict(B=torch.zeros(2, 4, 10, device="meta")), ValueError),  # device differs from u's
    ("backend", dict(backend="cuda-magic"), ValueError),
]


@pytest.mark.parametrize("name,override,error", BAD_ARGUMENTS, ids=[f"{n}-{i}" for i, (n, _, _) in
                                                                  enumerate(BAD_ARGUMENTS)])
def test_bad_arguments_raise_naming_the_argument(name, override, error):
    x = make_inputs(Case(10, 4))
    with pytest.raises(error, match=name):
        selective_scan_fn(**dict(x, **override))


@pytest.mark.parametrize("shape", [(2, 4, 0), (0, 4, 5)])
def test_empty_sequence_or_batch(backend, shape):
    """Empty outputs; the per-channel gradients are zeros (their buffers allocated as NaN: none left unwritten)."""
    b, d, length = shape
    u = torch.randn(b, d, length, requires_grad=True)
    A = (-torch.rand(d, 3)).requires_grad_()
    D, bias = torch.ones(d, requires_grad=True), torch.zeros(d, requires_grad=True)
    with uninitialised_memory_as_nan():
        y, last = selective_scan_fn(u, torch.randn(b, d, length), A, torch.randn(b, 3, length),
                                    torch.randn(b, 3, length), D, torch.randn(b, d, length), bias,
                                    True, True, backend=backend)
        assert y.shape == shape and last.shape == (b, d, 3) and not last.any()
        y.sum().backward()
    assert u.grad.shape == shape
    for name, leaf in (("A", A), ("D", D), ("delta_bias", bias)):
        assert torch.equal(leaf.grad, torch.zeros_like(leaf)), name


def test_backward_register_cap_reaches_the_cuda_kernel():
    """``Plan.backward_registers`` becomes chunk_backward's ``cuda_max_registers`` (checked without a GPU: the
    kernels are built, not compiled); 0 leaves it to the compiler."""
    from unilion.kernels.selective_scan import warp

    def options(registers: int) -> dict:
        plan = dataclasses.replace(warp.Plan.for_device(torch.device("cuda")), backward_registers=registers)
        ks = warp._kernels(16, "float32", True, True, True, plan.chunk, plan.sub, plan.fast_math, True,
                           plan.keep_starts, plan.by_state, plan.shuffle, plan.split, plan.prefetch, plan.partials,
                           plan.backward_registers)
        return ks.chunk_backward.options

    assert options(96).get("cuda_max_registers") == 96
    assert options(0).get("cuda_max_registers") is None


@pytest.mark.parametrize("options,message", [(dict(chunk=64, sub=3), "multiple of sub"),
                                             (dict(split=3), "split must be"), (dict(prefetch=0), "prefetch must"),
                                             (dict(prefetch=17), "prefetch must"),
                                             (dict(backward_registers=16), "backward_registers must"),
                                             (dict(backward_registers=256), "backward_registers must"),
                                             (dict(piece=6), "piece"), (dict(piece=3), "piece"),
                                             (dict(chunk=64, sub=2, piece=64), "piece"),
                                             (dict(piece=4, parallel=False), "piece"),
                                             (dict(piece=4, by_state=True), "piece"),
                                             (dict(keep_every=2), "keep_every"),
                                             (dict(keep_every=9, keep_starts=True), "keep_every"),
                                             (dict(keep_every=2, keep_starts=True, piece=4), "keep_every"),
                                             (dict(recompute_pieces=True), "recompute_pieces")], ids=str)
def test_warp_plan_rejects_bad_schedules(options, message):
    from unilion.kernels.selective_scan import warp

    options = {"chunk": 64, "sub": 2, "parallel": True, **options}
    with pytest.raises(ValueError, match=message):
        warp.Plan(options.pop("parallel"), options.pop("chunk"), options.pop("sub"), **options)


def test_warp_plan_names_and_the_chosen_default():
    """``Plan.from_name`` reads the benches' names (the CUDA default is 64x2fswpe8m128); ``use_plan`` replaces every
    device's default within its block and restores it after."""
    from unilion.kernels.selective_scan import warp

    cpu, cuda = torch.device("cpu"), torch.device("cuda")
    with warp.use_plan(None):  # the built-in defaults, whatever UNILION_SCAN_PLAN says
        assert warp.Plan.from_name("64x2fswpe8m128") == warp.Plan.for_device(cuda)
        assert warp.Plan.from_name("seq") == warp.Plan.for_device(cpu)
    named = warp.Plan.from_name("32x2fswre4m96k8")
    assert (named.chunk, named.sub, named.partials, named.prefetch, named.backward_registers, named.piece) == (
        32, 2, True, 4, 96, 8)
    assert warp.Plan.from_name("64x2sg2").keep_every == 2
    recomputed = warp.Plan.from_name("64x2fswpce8m144k8")
    assert recomputed.recompute_pieces and recomputed.piece == 8 and recomputed.saved_states(4096) == 64
    for bad in ("64x2z", "64", "64x2m128e8"):
        with pytest.raises(ValueError, match="plan name"):
            warp.Plan.from_name(bad)
    before = warp.Plan.for_device(cpu)
    with warp.use_plan(named):
        assert warp.Plan.for_device(cpu) == named == warp.Plan.for_device(cuda)
    assert warp.Plan.for_device(cpu) == before


def test_warp_backward_refuses_states_saved_under_another_plan():
    """A forward under a piece plan saves more states than the default backward reads (and the default forward
    fewer than a piece backward reads): the backward raises instead of misreading them."""
    from unilion.kernels.selective_scan import warp

    case = Case(70, 4, batch=1, dim=4)
    x = make_inputs(case, dtype=torch.float64, seed=5)
    args = (x["u"], x["delta"], x["A"], x["B"].unsqueeze(1).contiguous(), x["C"].unsqueeze(1).contiguous(),
            x["D"], x["z"], x["delta_bias"], case.softplus)
    default, pieces = warp.Plan(True, 64, 2), warp.Plan(True, 64, 2, piece=8)
    grad = torch.ones(1, 4, 70, dtype=torch.float64)
    for forward_plan, backward_plan in ((pieces, default), (default, pieces)):
        saved = warp.forward(*args, True, forward_plan)[2]
        with pytest.raises(ValueError, match="saved: .* same plan"):
            warp.backward(grad, None, *args, saved, backward_plan)
    saved = warp.forward(*args, True, pieces)[2]
    assert warp.backward(grad, None, *args, saved, pieces)[0].shape == (1, 4, 70)


def test_warp_piece_states_are_read_by_their_logical_layout():
    """A piece plan's forward keeps its states as a (batch, dim, states, N) view of piece-major memory (the layout its
    kernels store and load contiguously); the backward reads any tensor of that logical shape: a contiguous copy of
    the states, or states edited in place, give what their values say."""
    from unilion.kernels.selective_scan import warp

    case = Case(130, 4, batch=2, dim=4)
    x = make_inputs(case, dtype=torch.float64, seed=7)
    args = (x["u"], x["delta"], x["A"], x["B"].unsqueeze(1).contiguous(), x["C"].unsqueeze(1).contiguous(),
            x["D"], x["z"], x["delta_bias"], case.softplus)
    plan = warp.Plan(True, 64, 2, piece=8)
    saved = warp.forward(*args, True, plan)[2]
    assert saved.states.shape == (2, 4, plan.saved_states(130), 4) and not saved.states.is_contiguous()
    grad = torch.randn(2, 4, 130, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    as_saved = warp.backward(grad, None, *args, saved, plan)
    copied = warp.backward(grad, None, *args, saved._replace(states=saved.states.contiguous()), plan)
    for a, b in zip(as_saved, copied):
        assert (a is None and b is None) or torch.equal(a, b)
    # one state of channel (1, 2) zeroed: only that channel's ddelta (which reads the states) changes, so rows are
    # not mixed up between channels
    edited = saved.states.clone()
    edited[1, 2, 3] = 0.0
    ddelta = warp.backward(grad, None, *args, saved._replace(states=edited), plan)[1]
    changed = (ddelta != as_saved[1]).any(-1)
    assert changed[1, 2] and changed.sum() == 1


def test_warp_piece_plan_refuses_states_past_int32_before_launch():
    """The piece states are indexed element by element in int32: a call whose states would not fit raises a
    ValueError naming the plan (checked on the shapes alone, before the first launch)."""
    from unilion.kernels.selective_scan import warp

    warp._check_piece_states_fit(37, 256, 1024, 16)  # the first block at piece 4: 155 M elements
    with pytest.raises(ValueError, match="plan: a piece plan"):
        warp._check_piece_states_fit(64, 1024, 2048, 16)
    u = torch.zeros(1, 1, 1)
    with pytest.raises(ValueError, match="plan: a piece plan"):  # through the forward: refused before any launch
        warp.forward(u.expand(2, 2 ** 15, 2 ** 13), u.expand(2, 2 ** 15, 2 ** 13), torch.zeros(2 ** 15, 16),
                     torch.zeros(2, 1, 16, 2 ** 13), torch.zeros(2, 1, 16, 2 ** 13), None, None, None, False, True,
                     warp.Plan(True, 64, 2, piece=4))
