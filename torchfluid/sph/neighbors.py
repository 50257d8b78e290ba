"""Cell-list neighbor search on torch sort/gather/scatter ops, exact against brute force.

Algorithm (one implementation for CPU and CUDA, 2D and 3D):

1. A uniform grid with cell size = search radius (on periodic axes the largest size ``>= radius``
   that tiles the period). Integer cell coordinates, a linear cell key per particle.
2. Source particles sorted by cell key; per-cell start and count from ``bincount``/``cumsum`` (or
   ``searchsorted`` on the sorted keys when the grid is too sparse for a dense cell table).
3. Candidates of a query: the particles of the 27 neighboring cells (9 in 2D). Cells adjacent along
   one non-periodic axis are contiguous in key order, so the 27 cells are read as 9 ranges (3 in
   2D). Candidates are generated in chunks of about ``chunk_size`` (memory stays bounded: 1 M
   particles in 3D fit comfortably in 24 GiB) and filtered by the exact test
   ``|x_i - x_j| < radius`` with the same floating-point arithmetic as :func:`brute_force_pairs`.
   A compiled Verlet-list build on CPU reads each window's candidates as words of hit bits
   instead and fills the rows from them (the fused build): the same rows, bitwise.

Two products:

* :func:`neighbor_pairs` - the pairs ``(i, j)`` between a query set and a source set (or a set and
  itself), sorted by ``i``: the pair list that ``index_add_``/``scatter_reduce`` consume, e.g. for
  fluid-target guidance forces.
* :class:`NeighborList` (after jax-md) - a reusable Verlet list with a skin and a fixed per-particle
  capacity, stored as a dense ``(N, capacity)`` index matrix padded with ``n_source``; rebuilt only
  when a particle moved more than half the skin (:meth:`NeighborList.needs_rebuild`), and never
  silently truncated: an overflow grows the capacity, raises, or sets ``overflowed``.

Periodic axes (open-water scenes) wrap through a :class:`Box`: cell coordinates are taken modulo the
period and displacements use the minimum image.

Example:
    >>> import torch
    >>> x = torch.tensor([[0.0, 0.0], [0.5, 0.0], [2.0, 0.0]])
    >>> i, j = neighbor_pairs(x, radius=1.0, include_self=False)
    >>> sorted(zip(i.tolist(), j.tolist()))
    [(0, 1), (1, 0)]
"""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

import torch
from torch import Tensor

from torchfluid.sph._compile import CompileUnavailable, compile_available, maybe_compile

__all__ = [
    "Box",
    "NeighborList",
    "NeighborListOverflow",
    "brute_force_pairs",
    "build_neighbor_list",
    "fused_build_stage_times",
    "min_periodic_length",
    "minimum_image",
    "neighbor_list_from_pairs",
    "neighbor_pairs",
    "update_neighbor_list",
    "wrap_positions",
]

DEFAULT_CHUNK = 1 << 17  # candidates per chunk (temporaries of about 1 MB: cache friendly)
_QUERY_BLOCK = 1 << 15  # queries whose candidate windows are computed at once
_CELL_SLACK = 1e-5  # cells are this much (relative) larger than the radius: no float edge cases


class NeighborListOverflow(RuntimeError):
    """A neighbor list needs more slots per particle than its capacity (policy ``"raise"``)."""


# --------------------------------------------------------------------------- box / periodic


@dataclass(frozen=True)
class Box:
    """An axis-aligned domain ``[lo, hi)``; axes flagged periodic wrap around.

    Non-periodic axes only bound the domain for the caller (walls are the solver's business): the
    neighbor search works on any positions along them.

    Example:
        >>> box = Box(lo=(0.0, 0.0, -0.2), hi=(1.0, 1.0, 0.1), periodic=(True, True, False))
        >>> box.dim, box.lengths
        (3, (1.0, 1.0, 0.30000000000000004))
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    periodic: tuple[bool, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "lo", tuple(float(v) for v in self.lo))
        object.__setattr__(self, "hi", tuple(float(v) for v in self.hi))
        object.__setattr__(self, "periodic", tuple(bool(v) for v in self.periodic))
        if not (len(self.lo) == len(self.hi) == len(self.periodic)) or len(self.lo) not in (2, 3):
            raise ValueError(
                f"Box lo, hi, periodic must all have length 2 or 3, got "
                f"{len(self.lo)}, {len(self.hi)}, {len(self.periodic)}"
            )
        for k in range(len(self.lo)):
            if not self.hi[k] > self.lo[k]:
                raise ValueError(f"Box needs hi > lo on every axis, got lo={self.lo} hi={self.hi}")

    @classmethod
    def make(
        cls, lo: Sequence[float], hi: Sequence[float], periodic: bool | Sequence[bool] = False
    ) -> Box:
        """A box from ``lo``, ``hi`` and one flag for all axes or a flag per axis."""
        flags = [bool(periodic)] * len(lo) if isinstance(periodic, bool) else list(periodic)
        return cls(tuple(lo), tuple(hi), tuple(flags))

    @property
    def dim(self) -> int:
        return len(self.lo)

    @property
    def lengths(self) -> tuple[float, ...]:
        return tuple(h - lo for lo, h in zip(self.lo, self.hi, strict=True))

    @property
    def any_periodic(self) -> bool:
        return any(self.periodic)

    def period_tensors(self, device: torch.device, dtype: torch.dtype) -> tuple[Tensor, Tensor]:
        """Per-axis period ``L`` (0 on open axes) and its inverse (0 on open axes)."""
        length = [L if p else 0.0 for L, p in zip(self.lengths, self.periodic, strict=True)]
        inv = [1.0 / L if p else 0.0 for L, p in zip(self.lengths, self.periodic, strict=True)]
        return (
            torch.tensor(length, device=device, dtype=dtype),
            torch.tensor(inv, device=device, dtype=dtype),
        )


def min_periodic_length(radius: float) -> float:
    """The shortest periodic axis a search of ``radius`` can wrap: three grid cells, each a
    little wider than the radius.

    >>> min_periodic_length(0.1) > 0.3
    True
    """
    return 3.0 * radius * (1.0 + _CELL_SLACK)


def minimum_image(dx: Tensor, box: Box | None) -> Tensor:
    """Displacements ``dx`` (..., d) mapped to their nearest periodic image (open axes unchanged).

    Example:
        >>> box = Box.make((0.0, 0.0), (1.0, 1.0), periodic=(True, False))
        >>> minimum_image(torch.tensor([[0.9, 0.9]]), box)
        tensor([[-0.1000,  0.9000]])
    """
    if box is None or not box.any_periodic:
        return dx
    length, inv = box.period_tensors(dx.device, dx.dtype)
    return dx - length * torch.round(dx * inv)


def wrap_positions(x: Tensor, box: Box | None) -> Tensor:
    """Positions (N, d) with periodic coordinates wrapped into ``[lo, hi)``; open axes unchanged.

    Example:
        >>> box = Box.make((0.0, 0.0), (1.0, 1.0), periodic=(True, False))
        >>> wrap_positions(torch.tensor([[1.25, 1.5], [-0.25, 0.5]]), box)
        tensor([[0.2500, 1.5000],
                [0.7500, 0.5000]])
    """
    if box is None or not box.any_periodic:
        return x
    lo = torch.tensor(box.lo, device=x.device, dtype=x.dtype)
    length, _ = box.period_tensors(x.device, x.dtype)
    periodic = torch.tensor(box.periodic, device=x.device)
    safe = torch.where(periodic, length, torch.ones_like(length))
    rel = torch.remainder(x - lo, safe)
    rel = torch.where(rel >= safe, rel - safe, rel)  # remainder can round up to the period
    return torch.where(periodic, lo + rel, x)


def _sum_squares(dx: Tensor, axis: int) -> Tensor:
    """``dx_0^2 + dx_1^2 (+ dx_2^2)`` along ``axis`` in a fixed order (bitwise reproducible)."""
    parts = dx.unbind(axis)
    total = parts[0] * parts[0]
    for p in parts[1:]:
        total = total + p * p
    return total


# --------------------------------------------------------------------------- checks


def _check_points(name: str, x: Tensor, dim: int | None = None) -> None:
    if not isinstance(x, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 2 or x.shape[1] not in (2, 3):
        raise ValueError(f"{name} must have shape (N, 2) or (N, 3), got {tuple(x.shape)}")
    if dim is not None and x.shape[1] != dim:
        raise ValueError(f"{name} must have shape (N, {dim}), got {tuple(x.shape)}")
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {x.dtype}")


def _check_common(radius: float, box: Box | None, dim: int) -> None:
    if not (isinstance(radius, (int, float)) and math.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a finite number > 0, got {radius!r}")
    if box is not None and box.dim != dim:
        raise ValueError(f"box has {box.dim} axes but the positions have {dim}")


# --------------------------------------------------------------------------- grid


@dataclass(frozen=True)
class _Grid:
    lo: tuple[float, ...]
    cell: tuple[float, ...]
    n: tuple[int, ...]
    periodic: tuple[bool, ...]
    contiguous_axis: int
    strides: tuple[int, ...]

    @property
    def n_cells(self) -> int:
        return math.prod(self.n)


def _make_grid(points: Sequence[Tensor], radius: float, box: Box | None) -> _Grid:
    dim = points[0].shape[1]
    periodic = box.periodic if box is not None else (False,) * dim
    nonempty = [p for p in points if p.shape[0] > 0]
    stats = (
        torch.stack(
            [
                torch.stack([p.amin(0) for p in nonempty]).amin(0),
                torch.stack([p.amax(0) for p in nonempty]).amax(0),
            ]
        )
        .double()
        .tolist()
    )
    if not all(math.isfinite(v) for row in stats for v in row):
        raise ValueError("positions contain NaN or inf; the neighbor search needs finite positions")
    cell_min = radius * (1.0 + _CELL_SLACK)
    lo, cell, n = [], [], []
    for k in range(dim):
        if periodic[k]:
            assert box is not None
            length = box.hi[k] - box.lo[k]
            count = int(math.floor(length / cell_min))
            if count < 3:  # within float rounding of length < min_periodic_length(radius)
                raise ValueError(
                    f"periodic axis {k} has length {length:g}, shorter than 3 search radii "
                    f"(radius {radius:g}); enlarge the box or disable periodicity on that axis"
                )
            lo.append(box.lo[k])
            cell.append(length / count)
            n.append(count)
        else:
            lo.append(stats[0][k])
            cell.append(cell_min)
            n.append(int(math.floor((stats[1][k] - stats[0][k]) / cell_min)) + 1)
    open_axes = [k for k in range(dim) if not periodic[k]]
    contiguous = open_axes[-1] if open_axes else dim - 1
    order = [k for k in range(dim) if k != contiguous] + [contiguous]
    strides = [0] * dim
    step = 1
    for k in reversed(order):
        strides[k] = step
        step *= n[k]
    if step > 2**62:
        raise ValueError(
            f"positions span {n} cells of size {cell_min:g}: too many for an int64 cell key; "
            "are some positions far outside the domain?"
        )
    return _Grid(tuple(lo), tuple(cell), tuple(n), tuple(periodic), contiguous, tuple(strides))


def _cell_rel(grid: _Grid, x: Tensor) -> tuple[Tensor, Tensor]:
    """Positions in cell units (N, d) float64 (periodic axes wrapped) and the integer cell
    coordinates (N, d), computed in float64 (exact for float32 inputs)."""
    lo = torch.tensor(grid.lo, device=x.device, dtype=torch.float64)
    cell = torch.tensor(grid.cell, device=x.device, dtype=torch.float64)
    n = torch.tensor(grid.n, device=x.device, dtype=torch.long)
    rel = (x.double() - lo) / cell
    if any(grid.periodic):
        periodic = torch.tensor(grid.periodic, device=x.device)
        rel = torch.where(periodic, torch.remainder(rel, n.double()), rel)
    coords = torch.floor(rel).long()
    return rel, torch.minimum(torch.clamp(coords, min=0), n - 1)


def _cell_coords(grid: _Grid, x: Tensor) -> Tensor:
    """Integer cell coordinates (N, d), computed in float64 (exact for float32 inputs)."""
    return _cell_rel(grid, x)[1]


def _keys(grid: _Grid, coords: Tensor) -> Tensor:
    strides = torch.tensor(grid.strides, device=coords.device, dtype=torch.long)
    return (coords * strides).sum(-1)


def _window_offsets(grid: _Grid, dim: int) -> list[list[int]]:
    """Per window: the coordinate offset of its first cell (its others follow along the
    contiguous axis)."""
    c = grid.contiguous_axis
    other = [k for k in range(dim) if k != c]
    firsts = [-1] if not grid.periodic[c] else [-1, 0, 1]
    offsets = []
    for combo in itertools.product((-1, 0, 1), repeat=len(other)):
        for f in firsts:
            off = [0] * dim
            for k, o in zip(other, combo, strict=True):
                off[k] = o
            off[c] = f
            offsets.append(off)
    return offsets


class _CellTable:
    """Start and end (in sorted source order) of any cell key, dense table or searchsorted."""

    def __init__(self, grid: _Grid, sorted_keys: Tensor) -> None:
        self.sorted_keys = sorted_keys
        n_src = sorted_keys.shape[0]
        self.dense = grid.n_cells <= max(8 * n_src, 1 << 16)
        if self.dense:
            counts = torch.bincount(sorted_keys, minlength=grid.n_cells)
            self.end = torch.cumsum(counts, 0)
            self.start = self.end - counts

    def range(self, key_first: Tensor, key_last: Tensor) -> tuple[Tensor, Tensor]:
        if self.dense:
            return self.start.index_select(0, key_first.reshape(-1)).view(
                key_first.shape
            ), self.end.index_select(0, key_last.reshape(-1)).view(key_last.shape)
        start = torch.searchsorted(self.sorted_keys, key_first, right=False)
        end = torch.searchsorted(self.sorted_keys, key_last, right=True)
        return start, end


def _window_keys(
    cq: Tensor,
    relq: Tensor,
    first: Tensor,
    n: Tensor,
    strides: Tensor,
    cell: Tensor,
    reach2: Tensor,
    margin: Tensor,
    periodic: tuple[bool, ...],
    contiguous: int,
) -> tuple[Tensor, Tensor, Tensor]:
    """Keys of the first and last cell (B, R) of the R candidate windows of queries with cell
    coordinates ``cq`` (B, d), and whether each window holds any cell within reach.

    A window is a run of the 27 (9) neighbor cells that is contiguous in key order. It is
    narrowed by a conservative bound: the query's distance to the window's cells across the
    other axes (from the query's position ``relq`` inside its own cell) must be below the radius,
    or the window is empty; along an open contiguous axis only the cells within the remaining
    distance ``sqrt(radius^2 - lateral^2)`` are read (usually 2 of the 3). The bound is widened by
    ``margin`` (float rounding; ``reach2 = (radius + margin)^2``), so no pair within the radius is
    ever cut; the exact radius test runs on what is left. A narrowed window is a sub-run of the
    full one, so the candidates (and the pairs) keep their order.

    A pure function of tensors (the grid's sizes, strides and cell lengths included), so that
    ``torch.compile`` fuses it without recompiling when the grid changes.
    """
    c = contiguous
    span_c = not periodic[c]  # the window spans 3 cells along the contiguous axis
    frac = relq - cq.double()  # (B, d) position inside the own cell, in cell units
    key = torch.zeros((cq.shape[0], first.shape[0]), dtype=torch.long, device=cq.device)
    valid = torch.ones(key.shape, dtype=torch.bool, device=cq.device)
    # smallest squared distance from the query to the window's cells across the axes the
    # window does not span (the faces of the query's own cell), shrunk by the margin
    gap2 = torch.zeros(key.shape, dtype=torch.float64, device=cq.device)
    for k in range(cq.shape[1]):
        if k == c and span_c:
            continue
        off = first[:, k]
        coord = cq[:, k : k + 1] + off
        if periodic[k]:
            coord = torch.remainder(coord, n[k])
        else:
            valid = valid & (coord >= 0) & (coord < n[k])
            coord = torch.minimum(coord.clamp(min=0), n[k] - 1)
        key = key + coord * strides[k]
        fk = frac[:, k : k + 1]
        gap = torch.where(off > 0, 1.0 - fk, torch.where(off < 0, fk, torch.zeros_like(fk)))
        gap = torch.clamp(gap * cell[k] - margin, min=0.0)
        gap2 = gap2 + gap * gap
    valid = valid & (gap2 < reach2)
    if not span_c:
        return key, key, valid
    # cells along the contiguous axis within the remaining distance (of the 3)
    ck = cq[:, c : c + 1]
    dz = (torch.sqrt(torch.clamp(reach2 - gap2, min=0.0)) + margin) / cell[c]
    zq = relq[:, c : c + 1]
    z_lo = torch.maximum(torch.floor(zq - dz).long(), (ck - 1).clamp(min=0))
    z_hi = torch.minimum(torch.floor(zq + dz).long(), torch.minimum(ck + 1, n[c] - 1))
    valid = valid & (z_hi >= z_lo)
    key_first = torch.where(valid, key + z_lo * strides[c], 0)
    key_last = torch.where(valid, key + z_hi * strides[c], 0)
    return key_first, key_last, valid


def _candidate_hits(
    rep: Tensor,
    base: Tensor,
    window_x: Tensor,
    xs_t: Tensor,
    period: Tensor,
    inv_period: Tensor,
    r2: float,
    use_period: bool,
) -> Tensor:
    """Exact radius test of one chunk of candidates (a pure function; optionally compiled).

    ``rep`` maps each candidate to its window, ``base`` is the window start minus the window's first
    candidate slot and ``window_x`` (d, W) the position of the window's query. Returns the hit mask
    only (one byte per candidate); the indices of the hits are rebuilt from it by the caller. The
    arithmetic is that of :func:`brute_force_pairs`.
    """
    js = base.index_select(0, rep)
    js += torch.arange(rep.shape[0], device=rep.device, dtype=base.dtype)
    d2 = None
    for k in range(xs_t.shape[0]):
        dk = window_x[k].index_select(0, rep)
        dk -= xs_t[k].index_select(0, js)
        if use_period:
            dk = dk - period[k] * torch.round(dk * inv_period[k])
        if d2 is None:
            d2 = dk * dk
        else:
            dk *= dk
            d2 += dk
    return d2 < r2


@dataclass(frozen=True)
class _SortedPairs:
    """Pairs grouped by query in increasing sorted-query order.

    ``qs`` is the sorted query position, ``js`` already the original source index.
    """

    qs: Tensor
    js: Tensor
    counts: Tensor  # per sorted query
    q_order: Tensor  # sorted query position -> original query index
    s_order: Tensor  # sorted source position -> original source index


@dataclass(frozen=True)
class _SearchGrid:
    """One search's grid with its sources and queries sorted by cell key (what the radius tests
    read): ``*_order`` map sorted positions to original indices."""

    grid: _Grid
    table: _CellTable
    q_order: Tensor
    s_order: Tensor
    cq: Tensor  # (Nq, d) cell coordinates of the sorted queries
    relq: Tensor  # (Nq, d) float64 positions of the sorted queries in cell units
    xq_t: Tensor  # (d, Nq) sorted query positions
    xs_t: Tensor  # (d, Ns) sorted source positions
    first: Tensor  # (R, d) cell offset of the first cell of each window
    radius: float
    margin: float  # float rounding allowance of the window bounds (not of the exact test)
    period: Tensor
    inv_period: Tensor
    use_period: bool

    def windows(
        self, b0: int, b1: int, keys: Callable[..., Any] = _window_keys
    ) -> tuple[Tensor, Tensor]:
        """Start (in sorted source order) and length (B, R) of the windows of the sorted queries
        ``b0:b1``; ``keys`` is :func:`_window_keys` or its compiled twin."""
        g, device = self.grid, self.cq.device
        key_first, key_last, valid = keys(
            self.cq[b0:b1],
            self.relq[b0:b1],
            self.first,
            torch.tensor(g.n, device=device),
            torch.tensor(g.strides, device=device),
            torch.tensor(g.cell, device=device, dtype=torch.float64),
            torch.tensor((self.radius + self.margin) ** 2, device=device, dtype=torch.float64),
            torch.tensor(self.margin, device=device, dtype=torch.float64),
            g.periodic,
            g.contiguous_axis,
        )
        start, end = self.table.range(key_first, key_last)
        return start, torch.where(valid, (end - start).clamp(min=0), torch.zeros_like(start))


def _inverse_permutation(order: Tensor) -> Tensor:
    """``inv`` with ``inv[order[k]] = k``."""
    inv = torch.empty_like(order)
    inv[order] = torch.arange(order.shape[0], device=order.device)
    return inv


def _search_grid(
    query: Tensor,
    source: Tensor | None,
    radius: float,
    box: Box | None,
    queries_lead: bool = False,
) -> _SearchGrid:
    """Grid, cell table and cell-sorted copies of non-empty ``query`` and ``source`` sets.

    ``queries_lead``: the sources begin with the queries (a Verlet list with static sources), so
    the queries' cell order is the sources' restricted to them (no second sort).
    """
    device = query.device
    same = source is None
    src = query if same else source
    holds_queries = same or queries_lead  # the sources' extent and scale cover the queries
    grid = _make_grid([src] if holds_queries else [query, src], radius, box)
    rel_s, cs = _cell_rel(grid, src)
    ks_sorted, s_order = torch.sort(_keys(grid, cs), stable=True)
    if holds_queries:
        # a stable filter of a stable sort is the stable sort of the subset
        q_order = s_order if same else s_order[s_order < query.shape[0]]
        cq_sorted = cs.index_select(0, q_order)
        relq_sorted = rel_s.index_select(0, q_order)
    else:
        q_order = torch.sort(_keys(grid, _cell_coords(grid, query)), stable=True)[1]
        relq_sorted, cq_sorted = _cell_rel(grid, query.index_select(0, q_order))
    eps = torch.finfo(query.dtype).eps
    scale = float(src.abs().amax())
    if not holds_queries:
        scale = max(scale, float(query.abs().amax()))
    if box is not None:
        scale = max(scale, *(abs(v) for v in box.lo + box.hi))
    xs_t = src.index_select(0, s_order).t().contiguous()
    use_period = box is not None and box.any_periodic
    if use_period:
        period, inv_period = box.period_tensors(device, query.dtype)
    else:
        period = inv_period = torch.zeros(query.shape[1], device=device, dtype=query.dtype)
    return _SearchGrid(
        grid=grid,
        table=_CellTable(grid, ks_sorted),
        q_order=q_order,
        s_order=s_order,
        cq=cq_sorted,
        relq=relq_sorted,
        xq_t=xs_t if same else query.index_select(0, q_order).t().contiguous(),
        xs_t=xs_t,
        first=torch.tensor(_window_offsets(grid, query.shape[1]), device=device),
        radius=radius,
        margin=1e-5 * radius + 64.0 * eps * scale,
        period=period,
        inv_period=inv_period,
        use_period=use_period,
    )


def _search(
    query: Tensor,
    source: Tensor | None,
    radius: float,
    box: Box | None,
    include_self: bool,
    chunk_size: int,
    compile: bool,
    queries_lead: bool = False,
) -> _SortedPairs:
    """All pairs within ``radius``: the windows' candidates, generated in chunks, filtered by the
    exact radius test (``queries_lead``: as :func:`_search_grid`)."""
    device = query.device
    same = source is None
    nq, ns = query.shape[0], (query if same else source).shape[0]
    empty = torch.zeros(0, dtype=torch.long, device=device)
    if nq == 0 or ns == 0:
        return _SortedPairs(
            empty,
            empty,
            torch.zeros(nq, dtype=torch.long, device=device),
            torch.arange(nq, device=device),
            torch.arange(ns, device=device),
        )
    sg = _search_grid(query, source, radius, box, queries_lead)
    xq_t, xs_t, n_win = sg.xq_t, sg.xs_t, sg.first.shape[0]
    r2 = float(radius) ** 2
    # On CPU, inductor's gathers (a scalar loop per vector) made the compiled test slower than
    # eager index_select (64k block: 550-640 ms vs 450-470 ms per build), so it is compiled on
    # accelerators only (on CPU the compiled Verlet list takes the fused path of _fused_rows).
    hit_fn = maybe_compile(_candidate_hits, compile and device.type != "cpu")
    exclude_self = same and not include_self

    out_q: list[Tensor] = []
    out_j: list[Tensor] = []
    for b0 in range(0, nq, _QUERY_BLOCK):
        b1 = min(nq, b0 + _QUERY_BLOCK)
        start, length = sg.windows(b0, b1)
        start, length = start.reshape(-1), length.reshape(-1)
        window_query = torch.arange(b0, b1, device=device).repeat_interleave(n_win)
        ends = torch.cumsum(length, 0)
        total = int(ends[-1])
        if total == 0:
            continue
        n_chunks = max(1, -(-total // chunk_size))
        # chunk boundaries on window indices (a window is never split)
        cuts = torch.searchsorted(
            ends, torch.arange(1, n_chunks, device=device, dtype=ends.dtype) * (total // n_chunks)
        ).tolist()
        bounds = [0] + [c + 1 for c in cuts] + [length.shape[0]]
        for w0, w1 in zip(bounds[:-1], bounds[1:], strict=True):
            if w1 <= w0:
                continue
            cnt = length[w0:w1]
            offs = ends[w0:w1] - cnt
            n_cand = int(ends[w1 - 1] - (ends[w0 - 1] if w0 > 0 else 0))
            if n_cand == 0:
                continue
            rep = torch.repeat_interleave(
                torch.arange(w1 - w0, device=device, dtype=torch.int32), cnt, output_size=n_cand
            )
            base = start[w0:w1] - (offs - offs[0])
            if ns < 2**31 - 1:
                base = base.to(torch.int32)
            wq = window_query[w0:w1]
            hit = hit_fn(
                rep,
                base,
                xq_t.index_select(1, wq),
                xs_t,
                sg.period,
                sg.inv_period,
                r2,
                sg.use_period,
            )
            idx = torch.nonzero(hit).squeeze(1)
            rep_hit = rep.index_select(0, idx)
            qs_hit = wq.index_select(0, rep_hit)
            js_hit = idx + base.index_select(0, rep_hit).long()
            if exclude_self:
                keep = qs_hit != js_hit
                qs_hit, js_hit = qs_hit[keep], js_hit[keep]
            out_q.append(qs_hit)
            out_j.append(js_hit)
    qs = torch.cat(out_q) if out_q else empty
    js = sg.s_order.index_select(0, torch.cat(out_j)) if out_j else empty
    counts = torch.bincount(qs, minlength=nq)
    return _SortedPairs(qs, js, counts, sg.q_order, sg.s_order)


# --------------------------------------------------------------------------- fused Verlet rows

# The compiled Verlet list on CPU (``compile=True``) takes another route to the same rows: the
# CPU code of inductor makes gathers a scalar loop, so the chunked candidates above gain nothing
# from it. Instead, each window's candidates are read as contiguous words of _WORD lanes (vector
# loads) and a word's hits are summed into one float32 of bits; then every slot of the dense
# (N, capacity) matrix finds its word (a count of the row's word offsets), its bit and its
# source. The rows are bitwise those of the chunked search (a test checks it); on the bench's 64k
# list it is 2.5-3.4x (one thread) to 3.8-4.6x (two) faster (docs/BENCHMARKS.md). An eager run
# of these kernels would be slow, so a failed compilation falls back to the chunked search.

_WORD = 24  # candidates per hit word: float32 sums of distinct powers of two are exact to 2^24
_FUSED_MAX_SOURCES = 1 << 24  # source indices pass through float32 words exactly below this


def _hit_words(
    xs_pad: Tensor,
    xq_t: Tensor,
    start: Tensor,
    length: Tensor,
    self_pos: Tensor,
    lanes: Tensor,
    period: Tensor,
    inv_period: Tensor,
    r2: Tensor,
    use_period: bool,
) -> Tensor:
    """(Q, R * W) float32 hit words: bit b of word w of window r is the exact radius test of the
    window's candidate ``_WORD * w + b`` (compiled).

    ``xs_pad`` (d, Ns + W * _WORD) sorted source positions padded with inf, ``xq_t`` (d, Q)
    sorted query positions, ``start``/``length`` (Q, R) the windows, ``self_pos`` (Q,) the sorted
    source position that is the query itself (-1: none excluded), ``lanes`` (W * _WORD,) the
    candidate slots, ``r2`` the squared radius in the positions' dtype. The arithmetic is that of
    :func:`_candidate_hits`.

    The word count W stays a symbolic shape, so that a list whose windows grow reuses the kernel:
    ``lanes`` comes flat, as a size of its own (as (W, _WORD) its W would share the symbol of the
    dimension d whenever they are equal, and d is specialized by the loop below).
    """
    lanes = lanes.view(-1, _WORD)
    slot = start[:, :, None, None] + lanes  # sorted source position of each lane
    valid = (lanes < length[:, :, None, None]) & (slot != self_pos[:, None, None, None])
    d2 = None
    for k in range(xq_t.shape[0]):
        # overlapping rows of the source coordinates: one contiguous vector load per word
        rows = xs_pad[k].unfold(0, _WORD, 1)
        dk = xq_t[k][:, None, None, None] - rows[start[:, :, None] + lanes[None, None, :, 0]]
        if use_period:
            dk = dk - period[k] * torch.round(dk * inv_period[k])
        d2 = dk * dk if d2 is None else d2 + dk * dk
    bits = torch.exp2((lanes - lanes[:, :1]).to(torch.float32))
    return torch.where(valid & (d2 < r2), bits, 0.0).sum(-1).flatten(1)


def _popcount(v: Tensor) -> Tensor:
    """Set bits of each int32 (SWAR)."""
    v = v - ((v >> 1) & 0x55555555)
    v = (v & 0x33333333) + ((v >> 2) & 0x33333333)
    v = (v + (v >> 4)) & 0x0F0F0F0F
    return (v * 0x01010101) >> 24


def _select_bit(m: Tensor, k: Tensor) -> Tensor:
    """Position of the k-th (from 0) set bit of each int32 ``m`` below 2^24 (binary search)."""
    pos = torch.zeros_like(m)
    for width in (16, 8, 4, 2, 1):
        low = m & ((1 << width) - 1)
        c = _popcount(low)
        go = k >= c
        k = torch.where(go, k - c, k)
        m = torch.where(go, m >> width, low)
        pos = torch.where(go, pos + width, pos)
    return pos


def _word_table(words: Tensor, start: Tensor, rank: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Per original query row (``rank``: its sorted position): its words (N, R * W), their hit
    counts (int32) and the sorted source position of each word's first lane (float32)."""
    w = words.index_select(0, rank)
    st = start.index_select(0, rank)
    n, n_windows = st.shape
    per_window = w.shape[1] // n_windows
    first_lane = torch.arange(per_window, device=st.device) * _WORD
    base = (st[:, :, None] + first_lane).reshape(n, n_windows * per_window).to(torch.float32)
    return w, _popcount(w.to(torch.int32)), base


def _fill_slots(
    words: Tensor,
    offsets: Tensor,
    base: Tensor,
    totals: Tensor,
    s_order: Tensor,
    n_source: int,
    slots: Tensor,
) -> Tensor:
    """(N, C) rows: slot t holds the source of the (t - offset)-th hit of the last word whose
    first hit is at or before t, or ``n_source`` past the row's hits (compiled).

    Empty words share their offset with the next word, so "the last word" is the one that holds
    slot t's hit. The offsets ascend along a row, so that word is found by counting the offsets
    at or before t (one vector compare per word; aten's searchsorted took 4x longer).
    """
    at_or_before = None
    for i in range(offsets.shape[1]):
        le = (offsets[:, i : i + 1] <= slots).to(torch.int32)
        at_or_before = le if at_or_before is None else at_or_before + le
    assert at_or_before is not None
    word = (at_or_before - 1).long()
    k = slots - offsets.gather(1, word)
    bit = _select_bit(words.gather(1, word).to(torch.int32), k)
    pos = (base.gather(1, word).to(torch.int32) + bit).clamp(max=s_order.shape[0] - 1)
    return torch.where(slots < totals[:, None], s_order[pos], n_source)


_STAGE_TIMES: dict[str, list[float]] | None = None  # set inside fused_build_stage_times()


@contextlib.contextmanager
def fused_build_stage_times() -> Iterator[dict[str, list[float]]]:
    """Time the stages of the fused Verlet-list build (``compile=True`` on CPU) inside the block.

    Yields a dict that fills with stage name -> wall seconds of every call of that stage:
    ``"grid and sort"``, ``"windows"`` (which includes ``"window keys"``, the compiled keys),
    ``"hit words"``, ``"word table"`` and ``"fill"``. Builds that take the chunked search
    record nothing. Outside the block nothing is timed.

    Example:
        >>> with fused_build_stage_times() as times:
        ...     nl = build_neighbor_list(torch.rand(20, 2), 0.3)  # eager: not the fused build
        >>> dict(times)
        {}
    """
    global _STAGE_TIMES
    previous, _STAGE_TIMES = _STAGE_TIMES, defaultdict(list)
    try:
        yield _STAGE_TIMES
    finally:
        _STAGE_TIMES = previous


def _timed(name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """``fn`` itself, or ``fn`` timed into stage ``name`` inside :func:`fused_build_stage_times`."""
    times = _STAGE_TIMES
    if times is None:
        return fn

    def run(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        times[name].append(time.perf_counter() - start)
        return out

    return run


@dataclass(frozen=True)
class _FusedRows:
    """The hits of every query row as words, in original row order, ready to fill the dense
    matrix at any capacity."""

    words: Tensor  # (N, R * W) float32 hit words, in window and lane order
    offsets: Tensor  # (N, R * W) int32 slot of each word's first hit
    base: Tensor  # (N, R * W) float32 sorted source position of each word's first lane
    totals: Tensor  # (N,) int32 hits per row
    s_order: Tensor  # (Ns,) int32 sorted source position -> original source index

    def fill(self, capacity: int, n_source: int) -> Tensor:
        """(N, capacity) int32 rows padded with ``n_source`` (truncated past ``capacity``)."""
        slots = torch.arange(capacity, device=self.offsets.device, dtype=torch.int32)
        fill = _timed("fill", maybe_compile(_fill_slots, True, eager_fallback=False))
        return fill(
            self.words, self.offsets, self.base, self.totals, self.s_order, n_source, slots
        )


def _fused_rows(
    positions: Tensor, sources: Tensor | None, radius: float, box: Box | None, include_self: bool
) -> _FusedRows | None:
    """The compiled search of a Verlet list's rows (sources: None = the positions themselves);
    None where it does not apply (a sparse grid, too many sources).

    Raises:
        CompileUnavailable: a kernel could not be compiled (the caller searches eagerly).
    """
    sg = _timed("grid and sort", _search_grid)(
        positions, sources, radius, box, queries_lead=sources is not None
    )
    n_source = sg.xs_t.shape[1]
    if not sg.table.dense or n_source >= _FUSED_MAX_SOURCES:
        return None
    device, dtype = positions.device, positions.dtype
    keys = _timed("window keys", maybe_compile(_window_keys, True, eager_fallback=False))
    start, length = _timed("windows", sg.windows)(0, positions.shape[0], keys)
    n_words = max(1, -(-int(length.max()) // _WORD))
    lanes = torch.arange(n_words * _WORD, device=device)
    pad = torch.full((sg.xs_t.shape[0], n_words * _WORD), math.inf, device=device, dtype=dtype)
    if include_self:
        self_pos = torch.full_like(sg.q_order, -1)
    else:  # query i is source i
        self_pos = _inverse_permutation(sg.s_order).index_select(0, sg.q_order)
    words = _timed("hit words", maybe_compile(_hit_words, True, eager_fallback=False))(
        torch.cat([sg.xs_t, pad], 1), sg.xq_t, start, length, self_pos, lanes, sg.period,
        sg.inv_period, torch.tensor(float(radius) ** 2, device=device, dtype=dtype), sg.use_period,
    )
    rank = _inverse_permutation(sg.q_order)
    table = _timed("word table", maybe_compile(_word_table, True, eager_fallback=False))
    w, counts, base = table(words, start, rank)
    offsets = torch.cumsum(counts, 1, dtype=torch.int32) - counts
    totals = offsets[:, -1] + counts[:, -1]
    return _FusedRows(w, offsets, base, totals, sg.s_order.to(torch.int32))


# --------------------------------------------------------------------------- pair lists


def sum_over_pairs(values: Tensor, index: Tensor, n: int) -> Tensor:
    """(n, C) row sums of per-pair ``values`` (P, C): row ``index[p]`` gets ``values[p]``.

    One scatter-add over the flattened values, which is faster on CPU than ``index_add`` of
    (P, C) rows: a 1.7k-particle step with its wall pressures and guidance forces summed this
    way ran 1.06-1.24x faster (docs/BENCHMARKS.md, "Fused pair passes").

    Example:
        >>> sum_over_pairs(torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]]),
        ...                torch.tensor([1, 0, 1]), 2)
        tensor([[3., 4.],
                [6., 8.]])
    """
    c = values.shape[1]
    flat = (c * index).unsqueeze(1) + torch.arange(c, device=index.device)
    sums = torch.zeros(c * n, device=values.device, dtype=values.dtype)
    return sums.scatter_add(0, flat.reshape(-1), values.reshape(-1)).view(n, c)


def neighbor_pairs(
    query_positions: Tensor,
    source_positions: Tensor | None = None,
    radius: float = 1.0,
    *,
    box: Box | None = None,
    include_self: bool = True,
    sort: bool = False,
    chunk_size: int = DEFAULT_CHUNK,
    compile: bool = False,
) -> tuple[Tensor, Tensor]:
    """All pairs ``(i, j)`` with ``|query_i - source_j| < radius``, grouped by ``i`` ascending.

    Args:
        query_positions: (Nq, d) positions, d = 2 or 3 (e.g. fluid particles).
        source_positions: (Ns, d) positions (e.g. target particles), or None to pair the query set
            with itself.
        radius: search radius (strict ``<``).
        box: periodic axes wrap (minimum image) when given; see :class:`Box`.
        include_self: for a set paired with itself, whether ``(i, i)`` is a pair.
        sort: also sort by ``j`` within each ``i`` (deterministic order; costs a sort).
        chunk_size: candidates per chunk (bounds the memory).
        compile: run the radius test through ``torch.compile`` (same result; on CUDA only, the
            eager test is faster on CPU).

    Returns:
        ``(i, j)`` int64 tensors of equal length on the input device: ``i`` indexes the query set,
        ``j`` the source set.

    Example:
        >>> q = torch.tensor([[0.05, 0.5]])
        >>> s = torch.tensor([[0.95, 0.5], [0.5, 0.5]])
        >>> box = Box.make((0.0, 0.0), (1.0, 1.0), periodic=(True, False))
        >>> neighbor_pairs(q, s, radius=0.2, box=box)
        (tensor([0]), tensor([0]))
    """
    _check_points("query_positions", query_positions)
    dim = query_positions.shape[1]
    if source_positions is not None:
        _check_points("source_positions", source_positions, dim)
        if source_positions.dtype != query_positions.dtype:
            raise TypeError(
                f"query and source dtypes differ: {query_positions.dtype} vs "
                f"{source_positions.dtype}"
            )
    _check_common(radius, box, dim)
    sp = _search(
        query_positions, source_positions, float(radius), box, include_self, chunk_size, compile
    )
    i, j = _to_csr(sp, query_positions.shape[0])
    if sort and i.numel() > 0:
        n_src = (query_positions if source_positions is None else source_positions).shape[0]
        order = torch.argsort(i * n_src + j)
        i, j = i[order], j[order]
    return i, j


def _slots(sp: _SortedPairs) -> tuple[Tensor, Tensor]:
    """Original query index and slot within its row of every pair."""
    start_sorted = torch.cumsum(sp.counts, 0) - sp.counts
    slot = torch.arange(sp.qs.shape[0], device=sp.qs.device) - start_sorted.index_select(0, sp.qs)
    return sp.q_order.index_select(0, sp.qs), slot


def _to_csr(sp: _SortedPairs, nq: int) -> tuple[Tensor, Tensor]:
    p = sp.qs.shape[0]
    if p == 0:
        return sp.qs, sp.js
    counts_orig = torch.empty_like(sp.counts)
    counts_orig[sp.q_order] = sp.counts
    start_orig = torch.cumsum(counts_orig, 0) - counts_orig
    i_orig, slot = _slots(sp)
    pos = start_orig.index_select(0, i_orig) + slot
    i = torch.empty(p, dtype=torch.long, device=sp.qs.device)
    j = torch.empty(p, dtype=torch.long, device=sp.qs.device)
    i[pos] = i_orig
    j[pos] = sp.js
    return i, j


def brute_force_pairs(
    query_positions: Tensor,
    source_positions: Tensor | None = None,
    radius: float = 1.0,
    *,
    box: Box | None = None,
    include_self: bool = True,
    block: int = 1024,
) -> tuple[Tensor, Tensor]:
    """The O(Nq Ns) reference of :func:`neighbor_pairs`, sorted by ``(i, j)``.

    Uses the same floating-point arithmetic as the cell list, so the pair sets are identical,
    including pairs exactly at cell faces.

    Example:
        >>> x = torch.tensor([[0.0, 0.0], [0.5, 0.0]])
        >>> brute_force_pairs(x, radius=1.0, include_self=False)
        (tensor([0, 1]), tensor([1, 0]))
    """
    _check_points("query_positions", query_positions)
    same = source_positions is None
    src = query_positions if same else source_positions
    _check_points("source_positions", src, query_positions.shape[1])
    _check_common(radius, box, query_positions.shape[1])
    device = query_positions.device
    r2 = float(radius) ** 2
    out_i, out_j = [], []
    for a in range(0, query_positions.shape[0], block):
        q = query_positions[a : a + block]
        dx = minimum_image(q[:, None, :] - src[None, :, :], box)
        hit = _sum_squares(dx, -1) < r2
        if same and not include_self:
            rows = torch.arange(a, a + q.shape[0], device=device)
            hit[torch.arange(q.shape[0], device=device), rows] = False
        ii, jj = torch.nonzero(hit, as_tuple=True)
        out_i.append(ii + a)
        out_j.append(jj)
    empty = torch.zeros(0, dtype=torch.long, device=device)
    return (torch.cat(out_i) if out_i else empty), (torch.cat(out_j) if out_j else empty)


# --------------------------------------------------------------------------- Verlet lists


@dataclass(frozen=True)
class NeighborList:
    """A reusable Verlet neighbor list in dense format (after jax-md).

    Row ``i`` of ``neighbors`` holds the source indices ``j`` with ``|x_i - x_j| < radius + skin``
    at build time, then padding ``n_source`` (index of a ghost row callers append). The source set
    is the query set itself, followed by ``static_sources`` when given (e.g. boundary particles):
    source index ``j < n_query`` is a query particle, ``j >= n_query`` is static source
    ``j - n_query``.

    The list stays valid while no query particle moved more than ``skin / 2`` since the build
    (:meth:`needs_rebuild`); kernels that vanish beyond ``radius`` can use it as is.

    Attributes:
        neighbors: (N, capacity) source indices (int32, int64 beyond 2^31 sources), padded with
            ``n_source``.
        counts: (N,) int64 neighbors per row (may exceed ``capacity`` when ``overflowed``).
        radius: interaction radius (the kernel support).
        skin: extra search distance (absolute, same units as positions).
        reference_positions: (N, d) query positions at build time.
        static_sources: (Ns, d) static source positions or None.
        box: periodic wrap of displacements, or None.
        include_self: whether ``(i, i)`` pairs are listed.
        capacity: slots per row.
        overflowed: True when rows were truncated (policy ``"flag"``); never silently.
        overflow: policy when a rebuild needs more slots: ``"grow"``, ``"raise"`` or ``"flag"``.
        capacity_factor: headroom when (re)allocating: capacity = ceil(factor * max count).
        max_count: the largest row count at build (``neighbors[:, :max_count]`` holds every pair
            unless overflowed).
        builds: how many times this list was built (including the first).
        capacity_growths: how many rebuilds had to grow the capacity.

    Example:
        >>> x = torch.rand(100, 3)
        >>> nl = build_neighbor_list(x, radius=0.2, skin=0.04)
        >>> nl.needs_rebuild(x + 0.01)
        False
        >>> nl.needs_rebuild(x + 0.03)
        True
    """

    neighbors: Tensor
    counts: Tensor
    radius: float
    skin: float
    reference_positions: Tensor
    static_sources: Tensor | None
    box: Box | None
    include_self: bool
    capacity: int
    overflowed: bool
    overflow: str
    capacity_factor: float
    max_count: int = 0
    builds: int = 1
    capacity_growths: int = 0

    @property
    def n_query(self) -> int:
        return self.neighbors.shape[0]

    @property
    def n_source(self) -> int:
        n_static = 0 if self.static_sources is None else self.static_sources.shape[0]
        return self.reference_positions.shape[0] + n_static

    @property
    def cutoff(self) -> float:
        """The search distance of the list, ``radius + skin``."""
        return self.radius + self.skin

    @property
    def n_pairs(self) -> int:
        return int(torch.clamp(self.counts, max=self.capacity).sum())

    @property
    def i(self) -> Tensor:
        """Query index of every stored pair (sorted ascending); pairs within ``cutoff``."""
        device = self.neighbors.device
        kept = torch.clamp(self.counts, max=self.capacity)
        return torch.arange(self.n_query, device=device).repeat_interleave(kept)

    @property
    def j(self) -> Tensor:
        """Source index of every stored pair, aligned with :attr:`i`."""
        return self.neighbors[self.neighbors < self.n_source].long()

    def max_displacement(self, positions: Tensor) -> Tensor:
        """Largest distance (0-d tensor) a query particle moved since the build (minimum image)."""
        dx = minimum_image(positions - self.reference_positions, self.box)
        if dx.shape[0] == 0:
            return torch.zeros((), device=dx.device, dtype=dx.dtype)
        return torch.sqrt(_sum_squares(dx, -1).max())

    def needs_rebuild(self, positions: Tensor) -> bool:
        """True when some particle moved more than half the skin (or the shape changed)."""
        if positions.shape != self.reference_positions.shape:
            return True
        return bool(self.max_displacement(positions) > 0.5 * self.skin)

    def to_payload(self) -> dict[str, Any]:
        """The list as CPU tensors and plain types (``torch.save``, weights-only load).

        >>> x = torch.rand(30, 3)
        >>> nl = build_neighbor_list(x, radius=0.3, skin=0.05)
        >>> again = NeighborList.from_payload(nl.to_payload(), x.device)
        >>> torch.equal(again.neighbors, nl.neighbors), again.cutoff == nl.cutoff
        (True, True)
        """
        box = None if self.box is None else {
            "lo": list(self.box.lo), "hi": list(self.box.hi), "periodic": list(self.box.periodic)}
        tensors = {"neighbors": self.neighbors, "counts": self.counts,
                   "reference_positions": self.reference_positions,
                   "static_sources": self.static_sources}
        return {
            **{k: None if v is None else v.detach().cpu() for k, v in tensors.items()},
            "radius": float(self.radius), "skin": float(self.skin), "box": box,
            "include_self": bool(self.include_self), "capacity": int(self.capacity),
            "overflowed": bool(self.overflowed), "overflow": str(self.overflow),
            "capacity_factor": float(self.capacity_factor), "max_count": int(self.max_count),
            "builds": int(self.builds), "capacity_growths": int(self.capacity_growths),
        }

    @classmethod
    def from_payload(cls, payload: dict[str, Any], device: torch.device | str) -> NeighborList:
        """The list :meth:`to_payload` saved, its tensors on ``device``."""
        box = payload["box"]
        tensors = {k: None if payload[k] is None else payload[k].to(device) for k in
                   ("neighbors", "counts", "reference_positions", "static_sources")}
        rest = {k: v for k, v in payload.items() if k not in tensors and k != "box"}
        return cls(**tensors, **rest, box=None if box is None else Box(
            tuple(box["lo"]), tuple(box["hi"]), tuple(box["periodic"])))


def build_neighbor_list(
    positions: Tensor,
    radius: float,
    *,
    skin: float = 0.0,
    static_sources: Tensor | None = None,
    box: Box | None = None,
    include_self: bool = True,
    capacity: int | None = None,
    capacity_factor: float = 1.25,
    overflow: str = "grow",
    chunk_size: int = DEFAULT_CHUNK,
    compile: bool = False,
) -> NeighborList:
    """Build a :class:`NeighborList` of ``positions`` (and optional static sources).

    Args:
        positions: (N, d) query positions (also the first N sources).
        radius: interaction radius; pairs are searched within ``radius + skin``.
        skin: Verlet skin, absolute length (0 = rebuild at every move).
        static_sources: (Ns, d) sources that never move (boundary particles), or None.
        box: periodic wrap, or None.
        include_self: list ``(i, i)``.
        capacity: slots per row; None = ``ceil(capacity_factor * max count)``.
        capacity_factor: headroom factor (>= 1) when allocating.
        overflow: what to do when a row needs more than ``capacity`` slots: ``"grow"`` (reallocate,
            counted in ``capacity_growths``), ``"raise"`` (:class:`NeighborListOverflow`) or
            ``"flag"`` (truncate, set ``overflowed``; consumers must check it).
        chunk_size: candidates per chunk of the search.
        compile: search through ``torch.compile``: the radius test on CUDA, the fused build of
            the rows on CPU (same list; falls back to the eager search if compilation fails).

    Example:
        >>> x = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.5, 0.0]])
        >>> nl = build_neighbor_list(x, radius=0.2, capacity=1, overflow="flag")
        >>> nl.overflowed, nl.counts.tolist()
        (True, [2, 2, 1])
    """
    _check_points("positions", positions)
    dim = positions.shape[1]
    if static_sources is not None:
        _check_points("static_sources", static_sources, dim)
    _check_common(radius, box, dim)
    if not (skin >= 0 and math.isfinite(skin)):
        raise ValueError(f"skin must be a finite number >= 0, got {skin!r}")
    if overflow not in ("grow", "raise", "flag"):
        raise ValueError(f"overflow must be 'grow', 'raise' or 'flag', got {overflow!r}")
    if capacity_factor < 1.0:
        raise ValueError(f"capacity_factor must be >= 1, got {capacity_factor}")
    if capacity is not None and capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    return _build(
        positions,
        float(radius),
        float(skin),
        static_sources,
        box,
        include_self,
        capacity,
        capacity_factor,
        overflow,
        chunk_size,
        compile,
        builds=1,
        growths=0,
    )


def _build(
    positions: Tensor,
    radius: float,
    skin: float,
    static_sources: Tensor | None,
    box: Box | None,
    include_self: bool,
    capacity: int | None,
    capacity_factor: float,
    overflow: str,
    chunk_size: int,
    compile: bool,
    builds: int,
    growths: int,
) -> NeighborList:
    n = positions.shape[0]
    device = positions.device
    has_static = static_sources is not None and static_sources.shape[0] > 0
    sources = torch.cat([positions, static_sources.to(positions.dtype)]) if has_static else None
    n_source = n + (static_sources.shape[0] if has_static else 0)
    fused = None
    if compile and compile_available() and device.type == "cpu" and n > 0:
        try:
            fused = _fused_rows(positions, sources, radius + skin, box, include_self)
        except CompileUnavailable:
            fused = None
    if fused is not None:
        counts = fused.totals.long()
    else:
        sp = _search(
            positions, sources, radius + skin, box, include_self or has_static, chunk_size,
            compile, queries_lead=has_static,
        )
        if has_static and not include_self:
            keep = sp.q_order.index_select(0, sp.qs) != sp.js
            qs, js = sp.qs[keep], sp.js[keep]
            sp = replace(sp, qs=qs, js=js, counts=torch.bincount(qs, minlength=n))
        counts = torch.zeros(n, dtype=torch.long, device=device)
        counts[sp.q_order] = sp.counts
    max_count = int(counts.max()) if n > 0 else 0
    needed = max(1, math.ceil(capacity_factor * max_count))
    overflowed = False
    if capacity is None:
        capacity = needed
    elif max_count > capacity:
        if overflow == "grow":
            capacity, growths = needed, growths + 1
        elif overflow == "raise":
            raise NeighborListOverflow(
                f"neighbor list overflow: a particle has {max_count} neighbors within "
                f"{radius + skin:g} but the capacity is {capacity}; rebuild with a larger capacity"
            )
        else:
            overflowed = True
    index_dtype = torch.int32 if n_source < 2**31 - 1 else torch.long
    if fused is not None:
        neighbors = fused.fill(capacity, n_source)
    else:
        neighbors = torch.full((n, capacity), n_source, dtype=index_dtype, device=device)
        if sp.qs.numel() > 0:
            rows, slot = _slots(sp)
            cols = sp.js
            if overflowed:
                keep = slot < capacity
                rows, slot, cols = rows[keep], slot[keep], cols[keep]
            neighbors.view(-1).index_put_((rows * capacity + slot,), cols.to(index_dtype))
    return NeighborList(
        neighbors=neighbors,
        counts=counts,
        radius=radius,
        skin=skin,
        reference_positions=positions.detach().clone(),
        static_sources=static_sources,
        box=box,
        include_self=include_self,
        capacity=capacity,
        overflowed=overflowed,
        overflow=overflow,
        capacity_factor=capacity_factor,
        max_count=min(max_count, capacity),
        builds=builds,
        capacity_growths=growths,
    )


def update_neighbor_list(
    neighbor_list: NeighborList,
    positions: Tensor,
    *,
    force: bool = False,
    chunk_size: int = DEFAULT_CHUNK,
    compile: bool = False,
    skin: float | None = None,
) -> NeighborList:
    """``neighbor_list`` itself if still valid for ``positions``, else a rebuilt one.

    A rebuild keeps the capacity unless it overflows (then the list's ``overflow`` policy applies),
    and takes ``skin`` (absolute) as its skin when given, else the list's.

    Example:
        >>> x = torch.rand(50, 2)
        >>> nl = build_neighbor_list(x, radius=0.1, skin=0.02)
        >>> update_neighbor_list(nl, x) is nl
        True
    """
    nl = neighbor_list
    _check_points("positions", positions, nl.reference_positions.shape[1])
    if not force and not nl.needs_rebuild(positions):
        return nl
    capacity = nl.capacity if positions.shape[0] == nl.n_query else None
    return _build(
        positions,
        nl.radius,
        nl.skin if skin is None else float(skin),
        nl.static_sources,
        nl.box,
        nl.include_self,
        capacity,
        nl.capacity_factor,
        nl.overflow,
        chunk_size,
        compile,
        nl.builds + 1,
        nl.capacity_growths,
    )


def neighbor_list_from_pairs(
    i: Tensor,
    j: Tensor,
    positions: Tensor,
    radius: float,
    *,
    static_sources: Tensor | None = None,
    box: Box | None = None,
    include_self: bool = True,
) -> NeighborList:
    """A :class:`NeighborList` (skin 0) of given pairs, e.g. from :func:`brute_force_pairs`.

    Example:
        >>> x = torch.rand(20, 2)
        >>> nl = neighbor_list_from_pairs(*brute_force_pairs(x, radius=0.3), x, 0.3)
        >>> nl.n_pairs == brute_force_pairs(x, radius=0.3)[0].numel()
        True
    """
    _check_points("positions", positions)
    n = positions.shape[0]
    n_source = n + (0 if static_sources is None else static_sources.shape[0])
    counts = torch.bincount(i, minlength=n)
    order = torch.argsort(i, stable=True)
    i, j = i[order], j[order]
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(i.shape[0], device=i.device) - start.index_select(0, i)
    capacity = max(1, int(counts.max()) if n > 0 else 1)
    neighbors = torch.full((n, capacity), n_source, dtype=torch.int32, device=positions.device)
    if i.numel() > 0:
        neighbors.view(-1).index_put_((i * capacity + slot,), j.to(torch.int32))
    return NeighborList(
        neighbors=neighbors,
        counts=counts,
        radius=float(radius),
        skin=0.0,
        reference_positions=positions.detach().clone(),
        static_sources=static_sources,
        box=box,
        include_self=include_self,
        capacity=capacity,
        overflowed=False,
        overflow="grow",
        capacity_factor=1.0,
        max_count=capacity,
    )
