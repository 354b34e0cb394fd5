"""The scenario tree's variables: the primal-dual iterate and the index maps over it.

The fast path has one state per tree node and sample and one input per inner node
(HPIPM's node numbering, :class:`~kite_control.solvers.fast.hpipm.TreeTopology`); edge
``e`` leads into node ``e + 1`` from its parent. :class:`TreeMaps` holds everything
derived from the tree's structure alone (which scenarios pass through which node, the
parameters of each edge, how a plan is shifted one sample), computed once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from kite_control.ocp.transcription import OCPDescription
from kite_control.solvers.fast.hpipm import ScenarioTreeQPStructure, TreeTopology
from kite_plant.params import SettingsError


@dataclass
class Iterate:
    """Primal-dual point on the tree: states X (Nn, 3) [rad], scaled inputs U (Nn,),
    dynamics multipliers PI (Nn - 1, 3), height multipliers LAM (Nn,)."""

    X: np.ndarray
    U: np.ndarray
    PI: np.ndarray
    LAM: np.ndarray

    def finite(self) -> bool:
        """All values finite (a wild SQP step can leave inf or NaN)."""
        return bool(np.isfinite(self.X).all() and np.isfinite(self.U).all()
                    and np.isfinite(self.PI).all() and np.isfinite(self.LAM).all())

    def copy(self) -> 'Iterate':
        return Iterate(self.X.copy(), self.U.copy(), self.PI.copy(), self.LAM.copy())


@dataclass(frozen=True)
class TreeMaps:
    """Index maps of a design's scenario tree (build with :meth:`build`).

    Nodes: ``Nn`` of them, ``N`` the horizon; ``topo`` HPIPM's topology, ``structure``
    its tree (for the QPs). ``paths[s, k]``: the node of scenario ``s`` at sample ``k``.
    ``leaf`` / ``inner``: nodes without / with kids (inputs). ``node_scenarios[n]``:
    scenarios through node n. ``u_first_max``: the design's bound on every input [-];
    ``u_bound[n]``: node n's bound on its scaled input. Edges (``E = Nn - 1``):
    ``edge_dad`` the parent node, ``edge_p`` the branch parameters (E0, c_tilde, v0),
    ``edge_w`` the probability weight of the node the edge leads into.
    """

    structure: ScenarioTreeQPStructure
    topo: TreeTopology
    Nn: int
    E: int
    N: int
    paths: np.ndarray
    leaf: np.ndarray
    inner: np.ndarray
    node_scenarios: np.ndarray
    u_first_max: float
    u_bound: np.ndarray
    edge_dad: np.ndarray
    edge_p: np.ndarray
    edge_w: np.ndarray
    #: Nodes of each stage; for each kid at stage k + 1 the position of its parent among
    #: the stage-k nodes; where every stage-k node has one kid, the kid of each node in
    #: node order (all three for the backward Riccati sweep of the convexification).
    stage_nodes: list[np.ndarray]
    dad_local: list[np.ndarray | None]
    kid_order: list[np.ndarray | None]
    #: Shift maps (destination node, source node, weight) and the input source nodes.
    shift: tuple[np.ndarray, np.ndarray, np.ndarray]
    shift_u_src: np.ndarray

    @classmethod
    def build(cls, desc: OCPDescription) -> 'TreeMaps':
        """The maps of ``desc``'s tree; refuses a tree sharing more than the first input
        (the tree QP shares the first input only)."""
        tree = desc.tree
        if tree.shared_inputs != 1:
            raise SettingsError('shared_inputs', tree.shared_inputs,
                                "1 with solver.backend fast (its tree QP shares the first "
                                "input only)")
        md = len(tree.branch_values)
        R = tree.robust_horizon if md > 1 else 0
        structure = ScenarioTreeQPStructure(md, R, tree.N)
        topo = structure.topology
        Nn, N, S = topo.Nn, tree.N, tree.n_scenarios
        # Branch history of every node (realisation taken at robust stages 0..R-1).
        hist: list[tuple[int, ...]] = [()] * Nn
        for n in range(1, Nn):
            d = int(topo.dad[n])
            hist[n] = hist[d] + ((int(topo.idxkid[n]),) if topo.stage[n] <= R else ())
        node_of = {(int(topo.stage[n]), hist[n]): n for n in range(Nn)}
        # Largest |u| per node, scaled: the design's bound on every input (u_max, or less
        # under min_glide_ratio) at the nodes of stages 0..N-1; the leaves keep u_max.
        u_first_max = desc.input_bound()
        u_bound = np.where(np.asarray(topo.stage) < N, u_first_max / desc.u_max, 1.0)
        paths = np.zeros((S, N + 1), dtype=int)
        for s in range(S):
            h = tuple(int(b) for b in tree.histories[s]) if R else ()
            for k in range(N + 1):
                paths[s, k] = node_of[(k, h[:min(k, R)])]
        w_node = np.zeros(Nn)
        node_scenarios = np.zeros(Nn)
        for s in range(S):
            np.add.at(w_node, paths[s], tree.weights[s])
            np.add.at(node_scenarios, paths[s], 1.0)
        # Edge e leads into node e + 1; its parameters are the branch of the sample.
        kid = np.arange(1, Nn)
        edge_p = np.zeros((Nn - 1, 3))
        for e, n in enumerate(kid):
            k = int(topo.stage[n])
            b = hist[n][min(k - 1, R - 1)] if R else 0
            edge_p[e] = tree.branch_values[b]
        stage_nodes = [np.flatnonzero(topo.stage == k) for k in range(N + 1)]
        dad_local = [None] + [np.searchsorted(stage_nodes[k - 1], topo.dad[stage_nodes[k]])
                              for k in range(1, N + 1)]
        leaf = topo.nkids == 0
        return cls(structure=structure, topo=topo, Nn=Nn, E=Nn - 1, N=N, paths=paths,
                   leaf=leaf, inner=~leaf, node_scenarios=node_scenarios,
                   u_first_max=u_first_max, u_bound=u_bound,
                   edge_dad=topo.dad[kid].astype(int), edge_p=edge_p, edge_w=w_node[kid],
                   stage_nodes=stage_nodes, dad_local=dad_local,
                   kid_order=[None] + [np.argsort(dl) for dl in dad_local[1:]],
                   shift=_shift_maps(paths, tree.weights, Nn),
                   shift_u_src=np.array([paths[s, min(k + 1, N - 1)]
                                         for s in range(S) for k in range(N + 1)]))

    def shifted(self, old: Iterate) -> Iterate:
        """``old`` moved one sample: the value at node n is the weighted mean over the
        scenarios through n of ``old``'s value one sample later along the same scenario
        (inputs: of stage k + 1, the last stage repeated; the leaves' states repeated,
        see ``Evaluator.complete_shift``); the root's height multiplier is 0."""
        dst, src, wt = self.shift
        X = np.zeros_like(old.X)
        np.add.at(X, dst, wt[:, None] * old.X[src])
        U = np.zeros_like(old.U)
        np.add.at(U, dst, wt * old.U[self.shift_u_src])
        LAM = np.zeros_like(old.LAM)
        np.add.at(LAM, dst, wt * old.LAM[src])
        # Edge multipliers live on the kid nodes.
        pin = np.zeros((self.Nn, 3))
        pin[1:] = old.PI
        PIn = np.zeros_like(pin)
        np.add.at(PIn, dst, wt[:, None] * pin[src])
        LAM[0] = 0.0
        return Iterate(X, U, PIn[1:], LAM)


def _shift_maps(paths: np.ndarray, weights, Nn: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(destination nodes, source nodes, normalised weights) of :meth:`TreeMaps.shifted`:
    every scenario's node at sample k takes its node at sample k + 1 (N: itself)."""
    S, N1 = paths.shape
    dst, src, wt = [], [], []
    for s in range(S):
        for k in range(N1):
            dst.append(paths[s, k])
            src.append(paths[s, min(k + 1, N1 - 1)])
            wt.append(weights[s])
    dst, src, wt = np.array(dst), np.array(src), np.array(wt)
    tot = np.zeros(Nn)
    np.add.at(tot, dst, wt)
    return dst, src, wt / tot[dst]
