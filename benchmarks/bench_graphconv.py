"""Graph-convolution layer choice: CSR mean aggregation vs EdgeConv-like max (CPU).

Setting (issue 5): width 128, batch 16 poses sharing one graph, ~2k vertices,
3 layers, forward and forward+backward, median of 5 runs after a warm-up.

    python benchmarks/bench_graphconv.py [--vertices 2000] [--batch 16] [--write]

``--write`` replaces the "## Graph convolution" section of BENCHMARKS.md.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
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


def training_step(model, opt, src, tgt, pose, gt):
    """One HMC optimiser step on fixed packed levels, as a closure for :func:`timeit`."""
    from hmc_usd.model.losses import hmc_loss

    def step():
        se, te = model.encode(src), model.encode(tgt)
        loss, _ = hmc_loss(model, model.retarget(se, pose, te), se, te, gt, 0.5)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return step


def bench_model(batch=4, repeats=5, threads=None):
    """HMC (default config, K=1) training step on toy pairs: V0 ≈ 2000, V1 ≈ 1200, packed batch of `batch` pairs."""
    from hmc_usd.model.graph_tensors import build_levels
    from hmc_usd.model.hmc import HMC, HMCConfig
    sys.path.insert(0, str(REPO / "tests"))  # the toy characters are a test fixture
    from toy import bend, toy_character

    if threads:
        torch.set_num_threads(threads)
    torch.manual_seed(0)
    res = [(40, 50), (30, 40)]
    model = HMC(HMCConfig(levels=1))
    wide = HMC(HMCConfig(levels=1, widths=(64, 128, 128), hidden=256))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    results = {"params": model.n_parameters(), "mb": model.n_parameters() * 4 / 2**20, "cfg": model.config}
    for b in (1, batch):
        src = build_levels([toy_character(res, radius=0.12 + 0.01 * i) for i in range(b)])
        tgt = build_levels([toy_character(res, radius=0.18 + 0.01 * i, height=0.9) for i in range(b)])
        pose = torch.from_numpy(bend(src[0].rest.double().numpy(), 0.8)).float()[None]
        gt = torch.from_numpy(bend(tgt[0].rest.double().numpy(), 0.8)).float()[None]

        def fwd():
            with torch.no_grad():
                model(src, pose, tgt)

        step = training_step(model, opt, src, tgt, pose, gt)
        results[b] = (timeit(fwd, repeats), timeit(step, repeats), src[0].n_vertices // b, src[1].n_vertices // b)
    # inference: target + source encoded once, 120 frames batched in chunks of 30
    src = build_levels([toy_character(res)])
    tgt = build_levels([toy_character(res, radius=0.18, height=0.9)])
    frames = torch.stack([torch.from_numpy(bend(src[0].rest.double().numpy(), a)).float() for a in np.linspace(-1, 1, 120)])

    def infer():
        with torch.no_grad():
            se, te = model.encode(src), model.encode(tgt)
            for i in range(0, 120, 30):
                model.retarget(se, frames[i : i + 30], te)

    results["infer120"] = timeit(infer, max(1, repeats // 2))
    # the SfPT-width alternative, training step at batch 4 only
    src = build_levels([toy_character(res, radius=0.12 + 0.01 * i) for i in range(batch)])
    tgt = build_levels([toy_character(res, radius=0.18 + 0.01 * i, height=0.9) for i in range(batch)])
    opt_w = torch.optim.AdamW(wide.parameters(), lr=1e-4)

    step_wide = training_step(wide, opt_w, src, tgt, pose, gt)

    results["wide"] = (wide.n_parameters(), timeit(step_wide, repeats))
    return results


def write_section(text: str, path: Path = REPO / "BENCHMARKS.md") -> None:
    """Replace (or append) the '## Graph convolution' section of BENCHMARKS.md."""
    from hmc_usd.eval.report import replace_section

    replace_section(path, "Graph convolution", text)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--vertices", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--write", action="store_true")
    ap.add_argument("--model", action="store_true", help="also time the HMC model (training step, inference)")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    n, nnz, rows = bench(args.vertices, args.batch, args.width, args.repeats)
    lines = [
        "## Graph convolution",
        "",
        f"`python benchmarks/bench_graphconv.py --write` — 3 layers, width {args.width}, batch {args.batch} poses "
        f"sharing one graph, {n} vertices ({nnz} directed edges, triangulated grid), median of {args.repeats}; "
        f"torch {torch.__version__}, torch threads: {torch.get_num_threads()}, {platform.processor() or platform.machine()}; "
        "the machine was shared with other jobs (load ≈ 4 on 2 cores), so absolute times are pessimistic.",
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
        "forward+backward, because it materialises a message per edge (E ≈ 7N with self loops) and reduces with a scatter. "
        f"Storing the CSR transpose for the backward pass: {base[2]:.0f} vs {rows[1][2]:.0f} ms fwd+bwd against "
        "torch's own CSR autograd in this run (an earlier 2-thread run gave 206 vs 212 ms): across runs torch's own "
        "CSR backward was as fast or faster (2 of 3 runs on this shared machine); `SparseOp`'s stored transpose "
        "is not a measured win — re-measure on free cores and switch if it holds. "
        "Mean aggregation loses the max's sharpness; the model compensates with a per-segment global max-pool "
        "feature after the conv stack (SfPT's encoder does the same).",
        "",
    ]
    if args.model:
        r = bench_model(repeats=args.repeats)
        f1, s1, v0, v1 = r[1]
        f4, s4, _, _ = r[4]
        lines += [
            "### HMC model step (default config, K = 1)",
            "",
            f"`HMCConfig()` (P = 40, D = 128, widths {'/'.join(map(str, r['cfg'].widths))}, hidden {r['cfg'].hidden}, "
            f"two levels): {r['params']:,} parameters "
            f"({r['mb']:.1f} MB float32). Toy tube pairs, V0 = {v0}, V1 = {v1} vertices per character, "
            f"torch threads: {torch.get_num_threads()}, median of {args.repeats}.",
            "",
            "| what | ms | samples/s |",
            "|---|---|---|",
            f"| forward, 1 pair (no grad) | {f1:.0f} | {1000 / f1:.1f} |",
            f"| training step (fwd+loss+bwd+AdamW), 1 pair | {s1:.0f} | {1000 / s1:.2f} |",
            f"| forward, 4 pairs packed | {f4:.0f} | {4000 / f4:.1f} |",
            f"| training step, batch 4 packed | {s4:.0f} | {4000 / s4:.2f} |",
            f"| inference, 120 frames (encode both once, 4 chunks of 30) | {r['infer120']:.0f} | "
            f"{120000 / r['infer120']:.0f} frames/s |",
            f"| training step, batch 4, SfPT widths 64/128/128 + hidden 256 ({r['wide'][0]:,} params) | "
            f"{r['wide'][1]:.0f} | {4000 / r['wide'][1]:.2f} |",
            "",
            "Thread count matters on the shared machine: with other jobs running, 2 torch threads were up to "
            "~7× slower than 1 for the same step (oversubscription); train with `torch.set_num_threads(1)` "
            "unless the cores are free, and measure.",
            "",
        ]
    text = "\n".join(lines)
    print(text)
    if args.write:
        write_section(text)


if __name__ == "__main__":
    main()
