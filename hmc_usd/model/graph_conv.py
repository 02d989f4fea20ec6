"""Graph convolutions over a mesh graph (torch).

:class:`MeanGraphConv` is the layer the model uses:
``y_i = x_i W_self + mean_{j ∈ N(i)} x_j W_nbr + b``, the mean taken by one
CSR sparse-dense product (:class:`~hmc_usd.model.graph_tensors.SparseOp`).
:class:`EdgeConvMax` is the SfPT/DGCNN-style alternative
(message ``ReLU([x_i, x_j − x_i] Θ)``, max over edges), kept for the benchmark:
on this CPU it is ~5–10× slower (see BENCHMARKS.md "Graph convolution").

Inputs are ``(B, N, C)``: B poses sharing one graph (packed characters are
one block-diagonal graph, see graph_tensors).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp
import torch
from torch import nn

from .graph_tensors import SparseOp


class MeanGraphConv(nn.Module):
    """``x W_self + (A x) W_nbr + b`` with A the mean-aggregation operator.

    The sparse product runs at the narrower of the input/output widths
    (``A (x W_nbr)`` when ``c_out < c_in``), which is the same maths.
    """

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.c_in, self.c_out = c_in, c_out
        self.self_lin = nn.Linear(c_in, c_out)
        self.nbr_lin = nn.Linear(c_in, c_out, bias=False)

    def forward(self, x: torch.Tensor, adj: SparseOp) -> torch.Tensor:
        """x : (B, N, c_in) → (B, N, c_out) (a transposed view of :meth:`vertex_major`'s result)."""
        if x.dim() != 3:
            raise ValueError(f"expected (B, N, C), got {tuple(x.shape)}")
        return self.vertex_major(x.transpose(0, 1).contiguous(), adj).transpose(0, 1)

    def vertex_major(self, x: torch.Tensor, adj: SparseOp) -> torch.Tensor:
        """x : (N, B, c_in) → (N, B, c_out), the layout the model runs in.

        Vertex-major, the B poses fold into the sparse product's columns without a copy
        (``(N, B·C)`` is a view) and every linear layer acts on the contiguous last axis.
        """
        n, b = x.shape[:2]
        if self.c_out < self.c_in:
            nbr = (adj @ self.nbr_lin(x).reshape(n, -1)).reshape(n, b, self.c_out)
        else:
            nbr = self.nbr_lin((adj @ x.reshape(n, -1)).reshape(n, b, self.c_in))
        return self.self_lin(x).add_(nbr)  # in place: no layer keeps the sum for its backward


def mean_graph_conv_naive(x: torch.Tensor, neighbours: list, w_self, b, w_nbr) -> torch.Tensor:
    """Slow reference for :class:`MeanGraphConv`: explicit loop over vertices.

    x : (N, C) ; neighbours : list of index lists ; weights as in nn.Linear (out, in).
    """
    out = torch.empty(x.shape[0], w_self.shape[0], dtype=x.dtype)
    for i, nb in enumerate(neighbours):
        agg = x[list(nb)].mean(dim=0) if len(nb) else torch.zeros(x.shape[1], dtype=x.dtype)
        out[i] = x[i] @ w_self.T + b + agg @ w_nbr.T
    return out


class EdgeConvMax(nn.Module):
    """EdgeConv-like layer: ``y_i = max_{j ∈ N(i) ∪ {i}} ReLU([x_i, x_j − x_i] Θ + b)``.

    Needs the edge list (both directions + self loops), from :func:`edge_index`.
    Messages are formed per edge, so memory and time scale with E·C (E ≈ 7N).
    """

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.lin = nn.Linear(2 * c_in, c_out)

    def forward(self, x: torch.Tensor, edge_index: torch.Tensor) -> torch.Tensor:
        """x : (B, N, c_in), edge_index : (2, E) int64 (target i, source j) → (B, N, c_out)."""
        dst, src = edge_index
        xi = x.index_select(1, dst)
        xj = x.index_select(1, src)
        msg = torch.relu(self.lin(torch.cat([xi, xj - xi], dim=-1)))  # (B, E, c_out)
        b, n = x.shape[0], x.shape[1]
        index = dst.view(1, -1, 1).expand(b, -1, msg.shape[-1])
        out = msg.new_zeros((b, n, msg.shape[-1]))
        # Messages are ≥ 0 after ReLU and every vertex has a self loop, so a 0-initialised amax is exact.
        return out.scatter_reduce(1, index, msg, reduce="amax", include_self=False)


def edge_index(graph, self_loops: bool = True) -> torch.Tensor:
    """(2, E) int64 directed edges (i ← j) of a scipy graph pattern, optionally with self loops."""
    g = sp.coo_matrix(graph)
    pattern = sp.coo_matrix(((g + g.T) != 0).astype(np.float64))
    rows, cols = pattern.row, pattern.col
    keep = rows != cols
    rows, cols = rows[keep], cols[keep]
    if self_loops:
        n = g.shape[0]
        rows = np.concatenate([rows, np.arange(n)])
        cols = np.concatenate([cols, np.arange(n)])
    return torch.from_numpy(np.stack([rows, cols]).astype(np.int64))
