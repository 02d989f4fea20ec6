"""Graph-convolution layer choice: CSR mean aggregation vs EdgeConv-like max (CPU).

Setting (issue 5): width 128, batch 16 poses sharing one graph, ~2k vertices,
3 layers, forward and forward+backward, median of 5 runs after a warm-up.

    python benchmarks/bench_graphconv.py [--vertices 2000] [--batch 16] [--write]

``--write`` replaces the "## Graph convolution" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import platform
import re
import statistics
import time
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from hmc_usd.model.graph_conv import EdgeConvMax, MeanGraphConv, edge_index
from hmc_usd.model.graph_tensors import SparseOp, csr_to_torch, mean_aggregation

REPO = Path(__file__).resolve().parents[1]


def grid_graph(n_vertices: int):
    """Triangulated square grid with about n_vertices vertices: its 1-ring graph (V, V) scipy CSR."""
    side = int(round(np.sqrt(n_vertices)))
    idx = np.arange(side * side).reshape(side, side)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    n = side * side
    g = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    return (g + g.T).tocsr()


class Stack(nn.Module):
    def __init__(self, layer, width, depth=3):
        super().__init__()
        self.layers = nn.ModuleList(layer(width, width) for _ in range(depth))

    def forward(self, x, graph):
        for lay in self.layers:
            x = torch.relu(lay(x, graph))
        return x


class TorchCsrConv(nn.Module):
    """MeanGraphConv maths with torch's own CSR autograd (no stored transpose)."""

    def __init__(self, c_in, c_out):
        super().__init__()
        self.self_lin = nn.Linear(c_in, c_out)
        self.nbr_lin = nn.Linear(c_in, c_out, bias=False)

    def forward(self, x, adj):
        b, n, c = x.shape
        folded = x.permute(1, 0, 2).reshape(n, b * c)
        agg = (adj @ folded).reshape(n, b, c).permute(1, 0, 2)
        return self.self_lin(x) + self.nbr_lin(agg)


def timeit(fn, repeats=5):
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def bench(n_vertices=2000, batch=16, width=128, repeats=5):
    torch.manual_seed(0)
    g = grid_graph(n_vertices)
    mean = mean_aggregation(g)
    variants = {
        "CSR mean, SparseOp (stored transpose) — chosen": (MeanGraphConv, SparseOp(mean)),
        "CSR mean, torch CSR autograd": (TorchCsrConv, csr_to_torch(mean)),
        "EdgeConv-like max ([x_i, x_j − x_i] → ReLU → max)": (EdgeConvMax, edge_index(g)),
    }
    x = torch.randn(batch, g.shape[0], width)
    rows = []
    for name, (layer, graph) in variants.items():
        model = Stack(layer, width)

        def fwd():
            with torch.no_grad():
                model(x, graph)

        def fwd_bwd():
            model.zero_grad(set_to_none=True)
            model(x, graph).square().mean().backward()

        rows.append((name, timeit(fwd, repeats), timeit(fwd_bwd, repeats)))
    return g.shape[0], g.nnz, rows


def write_section(text: str, path: Path = REPO / "BENCHMARKS.md") -> None:
    """Replace (or append) the '## Graph convolution' section of BENCHMARKS.md."""
    old = path.read_text() if path.exists() else "# Benchmarks\n"
    pattern = re.compile(r"^## Graph convolution\n.*?(?=^## |\Z)", re.S | re.M)
    if pattern.search(old):
        new = pattern.sub(lambda _m: text, old)
    else:
        new = old.rstrip("\n") + "\n\n" + text
    path.write_text(new)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true")
    args = ap.parse_args()
    n, nnz, rows = bench(args.vertices, args.batch, args.width, args.repeats)
    lines = [
        "## Graph convolution",
        "",
        f"`python benchmarks/bench_graphconv.py --write` — 3 layers, width {args.width}, batch {args.batch} poses "
        f"sharing one graph, {n} vertices ({nnz} directed edges, triangulated grid), median of {args.repeats}; "
        f"torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.processor() or platform.machine()}.",
        "",
        "| layer | forward ms | forward+backward ms |",
        "|---|---|---|",
    ]
    lines += [f"| {name} | {f:.0f} | {fb:.0f} |" for name, f, fb in rows]
    base = rows[0]
    lines += [
        "",
        "Choice: `MeanGraphConv` (`x W_self + mean_j x_j W_nbr`, one CSR sparse-dense product per layer, "
        "the batch folded into channels). "
        f"EdgeConv-like max costs {rows[2][1] / base[1]:.1f}× forward and {rows[2][2] / base[2]:.1f}× "
        "forward+backward, because it materialises a message per edge (E ≈ 7N) and reduces with a scatter; "
        f"Storing the CSR transpose for the backward pass gives {base[2]:.0f} vs {rows[1][2]:.0f} ms fwd+bwd "
        "against torch's own CSR autograd (about equal; kept because it avoids a per-step transpose). "
        "Mean aggregation loses the max's sharpness; the model compensates with a per-segment global max-pool "
        "feature after the conv stack (SfPT's encoder does the same).",
        "",
    ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_section(text)


if __name__ == "__main__":
    main()
