"""Warp building blocks shared by the Warp backends: key hashing, an open-addressing hash set of int64
keys, row gathers and small launch helpers."""

from __future__ import annotations

import concurrent.futures
import functools
from typing import Any

import torch

from unilion.kernels import warp_runtime

wp = warp_runtime.warp()

EMPTY = wp.constant(wp.int64(-1))


@functools.lru_cache(maxsize=512)
def vector(kind: Any, *values: Any) -> Any:
    """A Warp vector launch argument, ``kind(*values)`` (e.g. ``vector(wp.vec3l, x, y, z)``), built once per value:
    a Warp vector costs about 1.4 us of host time to build, and a launch only reads it."""
    return kind(*values)


@wp.func
def hash_slot(key: wp.int64, mask: wp.int64) -> wp.int64:
    """Home slot of ``key`` in a table of ``mask + 1`` (a power of two) slots (murmur3 finaliser)."""
    u = wp.uint64(key)
    u = u ^ (u >> wp.uint64(33))
    u = u * wp.uint64(0xFF51AFD7ED558CCD)
    u = u ^ (u >> wp.uint64(33))
    return wp.int64(u & wp.uint64(mask))


# Bit tables are int32 tensors viewed as uint32 in Warp: bit arithmetic stays unsigned (no overflow).
ONE = wp.constant(wp.uint32(1))


@wp.func
def popcount(word: wp.uint32) -> wp.int32:
    """Set bits of a 32-bit word (SWAR)."""
    v = word - ((word >> ONE) & wp.uint32(0x55555555))
    v = (v & wp.uint32(0x33333333)) + ((v >> wp.uint32(2)) & wp.uint32(0x33333333))
    v = (v + (v >> wp.uint32(4))) & wp.uint32(0x0F0F0F0F)
    return wp.int32((v * wp.uint32(0x01010101)) >> wp.uint32(24))


@wp.kernel
def mark_bits(keys: wp.array(dtype=wp.int64), words: wp.array(dtype=wp.uint32)):
    """Set bit ``key`` of the bitmap for every non-negative key."""
    i = wp.tid()
    key = keys[i]
    if key >= wp.int64(0):
        wp.atomic_or(words, wp.int32(key >> wp.int64(5)), ONE << wp.uint32(key & wp.int64(31)))


@wp.kernel
def word_popcounts(words: wp.array(dtype=wp.uint32), counts: wp.array(dtype=wp.int32)):
    w = wp.tid()
    counts[w] = popcount(words[w])


@wp.func
def write_coords(key: wp.int64, shape_xyz: wp.vec3l, coords: wp.array2d(dtype=wp.int32), i: int):
    """coords[i] = (b, z, y, x) int32 of ``key`` on a grid of shape_xyz = (X, Y, Z)."""
    x = key % shape_xyz[0]
    rest = key / shape_xyz[0]
    y = rest % shape_xyz[1]
    rest = rest / shape_xyz[1]
    coords[i, 3] = wp.int32(x)
    coords[i, 2] = wp.int32(y)
    coords[i, 1] = wp.int32(rest % shape_xyz[2])
    coords[i, 0] = wp.int32(rest / shape_xyz[2])


@wp.func
def emit_set_bits(w: int, words: wp.array(dtype=wp.uint32), offsets: wp.array(dtype=wp.int32),
                  keys_out: wp.array(dtype=wp.int64), shape_xyz: wp.vec3l, coords: wp.array2d(dtype=wp.int32)):
    """Write the index of every set bit of word ``w``, in ascending order, from the word's offset on; also as
    coords on the grid shape_xyz where ``coords`` has rows."""
    word = words[w]
    position = offsets[w]
    while word != wp.uint32(0):
        lowest = word & (~word + ONE)
        key = wp.int64(w) * wp.int64(32) + wp.int64(popcount(lowest - ONE))
        keys_out[position] = key
        if coords.shape[0] > 0:
            write_coords(key, shape_xyz, coords, position)
        position += 1
        word = word ^ lowest


@wp.func
def bit_rank(key: wp.int64, words: wp.array(dtype=wp.uint32), offsets: wp.array(dtype=wp.int32)) -> wp.int64:
    """Number of set bits below bit ``key`` (the rank of ``key`` among the set keys)."""
    w = wp.int32(key >> wp.int64(5))
    below = (ONE << wp.uint32(key & wp.int64(31))) - ONE
    return wp.int64(offsets[w]) + wp.int64(popcount(words[w] & below))


@wp.kernel
def emit_and_rank(keys: wp.array(dtype=wp.int64), words: wp.array(dtype=wp.uint32),
                  offsets: wp.array(dtype=wp.int32), shape_xyz: wp.vec3l, unique: wp.array(dtype=wp.int64),
                  coords: wp.array2d(dtype=wp.int32), inverse: wp.array(dtype=wp.int64),
                  counts: wp.array(dtype=wp.int32)):
    """One launch over max(words, keys) threads: thread t emits word t's set bits into ``unique`` (ascending; and
    ``coords`` on the grid shape_xyz unless it is empty) and ranks key t among them (``inverse``, -1 for a negative
    key; ``counts`` per unique key, zeroed before)."""
    t = wp.tid()
    if t < words.shape[0]:
        emit_set_bits(t, words, offsets, unique, shape_xyz, coords)
    if t < keys.shape[0]:
        key = keys[t]
        if key >= wp.int64(0):
            rank = bit_rank(key, words, offsets)
            inverse[t] = rank
            wp.atomic_add(counts, wp.int32(rank), 1)
        else:
            inverse[t] = wp.int64(-1)


@wp.func
def insert_key(table: wp.array(dtype=wp.int64), mask: wp.int64, key: wp.int64) -> wp.int64:
    """Insert a non-negative ``key`` (linear probing, CAS) into a table with a free slot; returns its slot."""
    slot = wp.int64(-1)
    probe = hash_slot(key, mask)
    while slot < wp.int64(0):
        previous = wp.atomic_cas(table, probe, EMPTY, key)
        if previous == EMPTY or previous == key:
            slot = probe
        else:
            probe = (probe + wp.int64(1)) & mask
    return slot


@wp.kernel
def hash_insert(keys: wp.array(dtype=wp.int64), table: wp.array(dtype=wp.int64), mask: wp.int64,
                slot_of: wp.array(dtype=wp.int64)):
    """Insert every non-negative key (linear probing, CAS); slot_of[i] = its slot, or -1."""
    i = wp.tid()
    key = keys[i]
    slot = wp.int64(-1)
    if key >= wp.int64(0):
        slot = insert_key(table, mask, key)
    slot_of[i] = slot


@wp.kernel
def compact_table(table: wp.array(dtype=wp.int64), counter: wp.array(dtype=wp.int32),
                  keys_out: wp.array(dtype=wp.int64), slots_out: wp.array(dtype=wp.int64)):
    """Write each occupied slot's key and slot index to the next free output position."""
    s = wp.tid()
    key = table[s]
    if key != EMPTY:
        position = wp.atomic_add(counter, 0, 1)
        keys_out[position] = key
        slots_out[position] = wp.int64(s)


@wp.kernel
def rank_slots(sorted_slots: wp.array(dtype=wp.int64), rank_of_slot: wp.array(dtype=wp.int64)):
    r = wp.tid()
    rank_of_slot[sorted_slots[r]] = wp.int64(r)


@wp.kernel
def inverse_and_counts(slot_of: wp.array(dtype=wp.int64), rank_of_slot: wp.array(dtype=wp.int64),
                       inverse: wp.array(dtype=wp.int64), counts: wp.array(dtype=wp.int32)):
    i = wp.tid()
    slot = slot_of[i]
    if slot >= wp.int64(0):
        rank = rank_of_slot[slot]
        inverse[i] = rank
        wp.atomic_add(counts, wp.int32(rank), 1)
    else:
        inverse[i] = wp.int64(-1)


@wp.kernel
def decode_keys(keys: wp.array(dtype=wp.int64), shape_xyz: wp.vec3l, coords: wp.array2d(dtype=wp.int32)):
    """int64 key -> (b, z, y, x) int32 for a grid of shape_xyz = (X, Y, Z)."""
    i = wp.tid()
    write_coords(keys[i], shape_xyz, coords, i)


@wp.func
def coords_key(coords: wp.array2d(dtype=wp.int32), i: int, scale_xyz: wp.vec3l, shape_xyz: wp.vec3l) -> wp.int64:
    """Key of row i's (b, z // sz, y // sy, x // sx) on the grid shape_xyz = (X, Y, Z) (coords are >= 0)."""
    b = wp.int64(coords[i, 0])
    z = wp.int64(coords[i, 1]) / scale_xyz[2]
    y = wp.int64(coords[i, 2]) / scale_xyz[1]
    x = wp.int64(coords[i, 3]) / scale_xyz[0]
    return ((b * shape_xyz[2] + z) * shape_xyz[1] + y) * shape_xyz[0] + x


@wp.kernel
def linear_keys(coords: wp.array2d(dtype=wp.int32), scale_xyz: wp.vec3l, shape_xyz: wp.vec3l,
                keys: wp.array(dtype=wp.int64)):
    """``coords_key`` of every row."""
    i = wp.tid()
    keys[i] = coords_key(coords, i, scale_xyz, shape_xyz)


@wp.kernel
def sum_segment_rows(src: wp.array2d(dtype=Any), starts: wp.array(dtype=Any), order: wp.array(dtype=Any),
                     lanes: int, out: wp.array2d(dtype=Any)):
    """Thread (s, lane): out[s] += src[order[i]] for i in [starts[s], starts[s + 1]), in that order and converted to
    out's type (int32 or int64 indices). Each output row is summed by its own threads: no atomics, the same sums
    on every run."""
    seg, lane = wp.tid()
    first = wp.int32(starts[seg])
    last = wp.int32(starts[seg + 1])
    for c in range(lane, out.shape[1], lanes):
        total = out[seg, c]
        for i in range(first, last):
            total = total + type(total)(src[wp.int32(order[i]), c])
        out[seg, c] = total


def launch(kernel: Any, dim: int, inputs: list[Any], like: torch.Tensor) -> None:
    """Launch on ``like``'s device and current stream (skipped for an empty launch)."""
    if dim == 0:
        return
    warp_runtime.launch(kernel, dim, inputs, like)


_pool: concurrent.futures.ThreadPoolExecutor | None = None


def cpu_pool() -> concurrent.futures.ThreadPoolExecutor:
    """The thread pool (one worker per torch thread) that the Warp backends' concurrent CPU launches share."""
    global _pool
    if _pool is None:
        _pool = concurrent.futures.ThreadPoolExecutor(max_workers=max(1, torch.get_num_threads()),
                                                      thread_name_prefix="unilion-warp")
    return _pool


def launch_concurrently(kernel: Any, launches: list[tuple[Any, list[Any]]], like: torch.Tensor) -> None:
    """Launch ``kernel`` once per (dim, inputs), concurrently on ``cpu_pool`` when there are several."""
    if not launches:
        return
    if len(launches) == 1:
        launch(kernel, *launches[0], like)
        return
    device = warp_runtime.device_of(like)
    kernel = warp_runtime.concrete(kernel, launches[0][1])  # here: the threads would each add it, racing
    wp.load_module(kernel.module, device=device)  # compile once, before the threads race to it
    as_ctype = warp_runtime.as_ctype
    futures = [cpu_pool().submit(wp.launch, kernel, dim=dim, inputs=[as_ctype(a) for a in inputs], device=device)
               for dim, inputs in launches]
    for future in futures:
        future.result()


def launch_sharded(kernel: Any, items: int, lanes: int, inputs: list[Any], like: torch.Tensor,
                   grain: int = 1024) -> None:
    """Launch a per-item kernel (its first input: the offset of the launch's first item) over (items, lanes).

    On the CPU, where Warp runs a launch on one thread (releasing the GIL), the items are cut into contiguous
    shards of at least ``grain`` items, one per torch thread, launched concurrently; such kernels must write
    only their own items' outputs. CUDA takes one launch."""
    shards = 1 if like.device.type == "cuda" else max(1, min(torch.get_num_threads(), items // grain))
    bounds = [items * i // shards for i in range(shards + 1)]
    launch_concurrently(kernel, [((hi - lo, lanes), [lo, *inputs]) for lo, hi in zip(bounds[:-1], bounds[1:])
                                 if hi > lo], like)


@wp.kernel
def group_rows(index: wp.array(dtype=wp.int64), starts: wp.array(dtype=wp.int32), filled: wp.array(dtype=wp.int32),
               order: wp.array(dtype=wp.int32)):
    """Rows grouped by segment (a counting sort): order[starts[s] ...] lists segment s's rows (index >= 0).

    In row order on the CPU (one thread), in atomic order on CUDA."""
    row = wp.tid()
    seg = index[row]
    if seg >= wp.int64(0):
        s = wp.int32(seg)
        order[starts[s] + wp.atomic_add(filled, s, 1)] = row


WARP_SCAN_MIN_CPU = 1 << 19  # CPU: Warp's scan from here on (1.3e6 int32: 1.1 ms against torch's 4.1 ms); below it,
#                              torch's cumsum (1e4: 14 us against 50 us, Warp's wrapper costing more than the scan)


def exclusive_scan(values: torch.Tensor, total: bool = True) -> tuple[torch.Tensor, int | None]:
    """Exclusive prefix sum of int32 ``values`` [n] and the total (a host sync; None when not asked).

    On CUDA, and on the CPU below ``WARP_SCAN_MIN_CPU`` values, torch's cumsum (two ops); Warp's ``array_scan``
    for long CPU arrays. On the H100 machine's host both cost the same for 1e4 values (22.5 vs 24.0 us)."""
    n = values.shape[0]
    if n == 0:
        return torch.empty_like(values), 0 if total else None
    if values.device.type == "cuda" or n < WARP_SCAN_MIN_CPU:
        inclusive = torch.cumsum(values, 0, dtype=torch.int32)
        return inclusive - values, int(inclusive[-1].item()) if total else None
    out = torch.empty_like(values)
    with warp_runtime.on_stream(values):
        wp.utils.array_scan(arr(values), arr(out), inclusive=False)
    return out, int((out[-1] + values[-1]).item()) if total else None


def arr(tensor: torch.Tensor, dtype: Any = None) -> Any:
    return warp_runtime.array(tensor, dtype)


def karg(tensor: torch.Tensor, dtype: Any = None) -> Any:
    """``tensor`` as a launch argument of a kernel with concrete array types (``warp_runtime.kernel_array``)."""
    return warp_runtime.kernel_array(tensor, dtype)


# Device types whose row sums group the rows by a stable sort (the same order on every run): float atomics from
# many threads add in a different order each run. The CPU's one-thread launches add in row order anyway.
SORTED_GROUPING = {"cuda"}


def segment_order(index: torch.Tensor, num_segments: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Rows grouped by segment, ascending within each (a stable sort; rows with a negative index last):
    (order int64 [P], starts int64 [M + 1]), segment s holding order[starts[s]:starts[s + 1]]."""
    keys = torch.where(index >= 0, index, num_segments)
    sorted_keys, order = torch.sort(keys, stable=True)
    starts = torch.searchsorted(sorted_keys, torch.arange(num_segments + 1, device=index.device))
    return order, starts


def sort_pairs(keys: torch.Tensor, values: torch.Tensor, bits: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Stable radix sort of int64 ``keys`` (low ``bits`` bits) with int64 ``values``; returns new tensors."""
    n = keys.shape[0]
    if n == 0:
        return keys.clone(), values.clone()
    # Warp's radix sort needs scratch space of 2n in both arrays.
    key_buffer = torch.empty(2 * n, dtype=torch.int64, device=keys.device)
    value_buffer = torch.empty(2 * n, dtype=torch.int64, device=keys.device)
    key_buffer[:n] = keys
    value_buffer[:n] = values
    with warp_runtime.on_stream(keys):
        wp.utils.radix_sort_pairs(arr(key_buffer), arr(value_buffer), n, 0, bits)
    return key_buffer[:n], value_buffer[:n]


def channel_lanes(tensor: torch.Tensor, channels: int) -> int:
    """Threads per row for row-wise kernels launched as (rows, lanes).

    On the CPU Warp runs one thread, so one lane per row keeps the channel loop inside the kernel
    (a tight loop the compiler can vectorise); on CUDA one lane per channel coalesces memory access.
    """
    return max(1, min(channels, 256)) if tensor.device.type == "cuda" else 1


def row_vectors(tensor: torch.Tensor, vector_bytes: int = 16) -> tuple[Any, int]:
    """View a contiguous float [R, C] tensor as a launch descriptor (``karg``) of [R, C / k] k-vectors, and k.

    Row copies and sums then move ``vector_bytes`` per element (16: vec4 float32 / vec2 float64; more is halved
    down to 16 where C needs it) where C allows, else scalars, which is what makes them memory-bound rather than
    loop-bound on the single-threaded Warp CPU path.
    """
    if _vector_width(tensor, vector_bytes) * tensor.element_size() < 16:
        return karg(tensor), 1
    return vector_rows(tensor, vector_bytes)


def scalar_name(dtype: torch.dtype) -> str:
    """Warp's name of the float scalar a float32 / float64 tensor holds (kernel factories are cached by it)."""
    return "float64" if dtype == torch.float64 else "float32"


def _vector_width(tensor: torch.Tensor, vector_bytes: int) -> int:
    """The widest power of two of at most ``vector_bytes`` bytes of ``tensor``'s elements that divides its C."""
    width = vector_bytes // tensor.element_size()
    while tensor.shape[1] % width:
        width //= 2
    return width


def vector_rows(tensor: torch.Tensor, vector_bytes: int) -> tuple[Any, int]:
    """A contiguous float32 / float64 [R, C] tensor as a launch descriptor of [R, C / w] w-vectors, and w
    (``_vector_width``; 1 at worst), for kernels compiled per width."""
    rows, channels = tensor.shape
    width = _vector_width(tensor, vector_bytes)
    vector = wp.types.vector(length=width, dtype=getattr(wp, scalar_name(tensor.dtype)))
    # the descriptor of the [R, C / w, w] view, built without that view (a torch op's host time)
    return warp_runtime.reinterpreted_array(tensor, (rows, channels // width), vector), width
