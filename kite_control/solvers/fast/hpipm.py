"""HPIPM's tree-structured OCP QP solver, called through ctypes.

casadi ships ``libhpipm.so`` with the scenario-tree QP solver (``d_tree_ocp_qp_*``), but
its ``conic('hpipm')`` plugin only exposes the chain (``ocp_qp``) form. This module binds
the tree form directly: the QP of a multi-stage NMPC over a scenario tree is solved by a
Riccati recursion over the tree, with work linear in the number of nodes.

The QP, over the nodes ``n`` of the tree (``n = 0`` the root) and the edges ``e``
(edge ``e`` leads into node ``e + 1`` from its parent)::

    min  sum_n  1/2 [u; x]' [[R, S], [S', Q]] [u; x] + [r; q]' [u; x]
    s.t. x_{e+1} = A_e x_dad + B_e u_dad + b_e
         lb_n <= [u; x]_n[idxb_n] <= ub_n
         lg_n <= C_n x_n + D_n u_n <= ug_n

With ``soft=True`` the general constraints are soft: one slack per row and side,
``lg_n - sl_n <= C_n x_n <= ug_n + su_n``, ``sl_n, su_n >= 0``, costing
``1/2 Zl sl^2 + zl' sl`` (and likewise for ``su``); an exact L1 penalty when the linear
weight ``zl`` exceeds the row's multiplier.

Every node has ``nx`` states; inner nodes ``nu`` inputs, leaves none. Matrices are
filled into the numpy buffers of :class:`TreeOcpQp` (HPIPM wants column-major data,
so the buffers hold transposes: ``A_T[e] = A_e.T`` and so on) and then copied into
HPIPM by :meth:`TreeOcpQp.solve`.
"""

from __future__ import annotations

import ctypes as ct
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields, replace
from typing import Any

import casadi
import numpy as np

from kite_plant.params import SettingsError, check_int, check_real

_LIB: ct.CDLL | None = None

# HPIPM's return statuses (``enum hpipm_status`` of its ``hpipm_common.h``).
HPIPM_SUCCESS = 0    #: found a solution satisfying the tolerances
HPIPM_MAX_ITER = 1   #: reached ``iter_max`` (the iterate is still a usable SQP step)
HPIPM_MIN_STEP = 2   #: the step length fell below its minimum
HPIPM_NAN_SOL = 3    #: NaN in the solution
HPIPM_INCONS_EQ = 4  #: inconsistent equality constraints
#: Status -> name, as reported in a step's status (``qp:<name>``).
HPIPM_STATUS = {HPIPM_SUCCESS: 'success', HPIPM_MAX_ITER: 'max_iter',
                HPIPM_MIN_STEP: 'min_step', HPIPM_NAN_SOL: 'nan_sol',
                HPIPM_INCONS_EQ: 'incons_eq'}
#: The statuses whose solution the SQP takes as its step.
HPIPM_USABLE = (HPIPM_SUCCESS, HPIPM_MAX_ITER)
_MODES = {'speed_abs': 0, 'speed': 1, 'balance': 2, 'robust': 3}
_STRUCT_BYTES = 4096  # generous room for the small HPIPM structs (a few hundred bytes)


def _lib() -> ct.CDLL:
    global _LIB
    if _LIB is None:
        path = os.path.join(os.path.dirname(casadi.__file__), 'libhpipm.so')
        lib = ct.CDLL(path)
        for name in ('sctree_memsize', 'd_tree_ocp_qp_dim_memsize', 'd_tree_ocp_qp_memsize',
                     'd_tree_ocp_qp_sol_memsize', 'd_tree_ocp_qp_ipm_arg_memsize',
                     'd_tree_ocp_qp_ipm_ws_memsize'):
            getattr(lib, name).restype = ct.c_size_t
        _LIB = lib
    return _LIB


class _Node(ct.Structure):
    _fields_ = [('kids', ct.POINTER(ct.c_int)), ('idx', ct.c_int), ('dad', ct.c_int),
                ('nkids', ct.c_int), ('stage', ct.c_int), ('real', ct.c_int),
                ('idxkid', ct.c_int)]


class _Tree(ct.Structure):
    _fields_ = [('root', ct.POINTER(_Node)), ('kids', ct.POINTER(ct.c_int)),
                ('Nn', ct.c_int), ('memsize', ct.c_size_t)]


class _Sctree(ct.Structure):
    _fields_ = [('root', ct.POINTER(_Node)), ('kids', ct.POINTER(ct.c_int)),
                ('Nn', ct.c_int), ('md', ct.c_int), ('Nr', ct.c_int), ('Nh', ct.c_int),
                ('memsize', ct.c_size_t)]


def _aligned(nbytes: int) -> np.ndarray:
    """A zeroed byte buffer whose data pointer is 64-byte aligned (kept alive by the caller)."""
    raw = np.zeros(int(nbytes) + 128, dtype=np.uint8)
    off = (-raw.ctypes.data) % 64
    return raw[off:off + int(nbytes) + 64]


@dataclass(frozen=True)
class TreeTopology:
    """Nodes of a scenario tree as HPIPM numbers them.

    ``dad[n]`` parent (-1 for the root), ``stage[n]``, ``idxkid[n]`` position among its
    siblings (the realisation taken on the edge into ``n``), ``nkids[n]``.
    """

    Nn: int
    dad: np.ndarray
    stage: np.ndarray
    idxkid: np.ndarray
    nkids: np.ndarray


class ScenarioTreeQPStructure:
    """HPIPM's scenario tree: ``md`` realisations, robust horizon ``Nr``, horizon ``Nh``."""

    def __init__(self, md: int, Nr: int, Nh: int) -> None:
        lib = _lib()
        Nr = max(Nr, 1) if md > 1 else 1
        self._st = _Sctree()
        self._st_mem = _aligned(lib.sctree_memsize(md, Nr, Nh))
        lib.sctree_create(md, Nr, Nh, ct.byref(self._st), self._st_mem.ctypes.data_as(ct.c_void_p))
        self.tree = _Tree()
        lib.sctree_cast_to_tree(ct.byref(self._st), ct.byref(self.tree))
        Nn = self.tree.Nn
        nodes = [self.tree.root[i] for i in range(Nn)]
        self.topology = TreeTopology(
            Nn=Nn,
            dad=np.array([n.dad for n in nodes], dtype=int),
            stage=np.array([n.stage for n in nodes], dtype=int),
            idxkid=np.array([n.idxkid for n in nodes], dtype=int),
            nkids=np.array([n.nkids for n in nodes], dtype=int))


def _ptr_array(buf: np.ndarray, ctype=ct.c_double):
    """An array of pointers to the rows ``buf[i]`` of a C-contiguous buffer."""
    assert buf.flags.c_contiguous
    n = buf.shape[0]
    stride = buf.strides[0]
    base = buf.ctypes.data
    arr = (ct.POINTER(ctype) * n)()
    for i in range(n):
        arr[i] = ct.cast(base + i * stride, ct.POINTER(ctype))
    return arr


@dataclass(frozen=True)
class HpipmOptions:
    """IPM settings: ``mode`` (speed_abs | speed | balance | robust), ``iter_max``,
    tolerances ``tol_stat``, ``tol_eq``, ``tol_ineq``, ``tol_comp``, ``mu0``,
    ``reg_prim`` primal regularisation, ``warm_start`` (0 none, 1 primal)."""

    mode: str = 'speed'
    iter_max: int = 50
    tol_stat: float = 1e-8
    tol_eq: float = 1e-8
    tol_ineq: float = 1e-8
    tol_comp: float = 1e-8
    mu0: float = 10.0
    reg_prim: float = 1e-12
    warm_start: int = 0

    def check(self, field: str) -> None:
        """Every setting within its range; errors name ``field.<setting>``."""
        if self.mode not in _MODES:
            raise SettingsError(f'{field}.mode', self.mode, f"one of {list(_MODES)}")
        check_int(f'{field}.iter_max', self.iter_max, 1, 1000)
        for name in ('tol_stat', 'tol_eq', 'tol_ineq', 'tol_comp'):
            check_real(f'{field}.{name}', getattr(self, name), 0.0, 1.0, low_open=True)
        check_real(f'{field}.mu0', self.mu0, 0.0, 1e12, low_open=True)
        check_real(f'{field}.reg_prim', self.reg_prim, 0.0, 1.0)
        check_int(f'{field}.warm_start', self.warm_start, 0, 1)

    @classmethod
    def from_mapping(cls, values: Any, base: 'HpipmOptions', field: str) -> 'HpipmOptions':
        """``base`` with the settings in ``values`` (a YAML mapping) replaced; an unknown
        name is refused naming ``field.<setting>`` (the ranges are checked by the options
        that hold these, e.g. ``FastNMPCOptions``, through :meth:`check`)."""
        if not isinstance(values, Mapping):
            raise SettingsError(field, values, "a mapping of HPIPM setting -> value")
        known = [f.name for f in fields(cls)]
        for key in values:
            if key not in known:
                raise SettingsError(f'{field}.{key}', values[key],
                                    f"one of the HPIPM settings {known}")
        return replace(base, **values)


class TreeOcpQp:
    """One HPIPM tree OCP QP with fixed dimensions and reusable numpy buffers.

    ``nbx_inner``: indices (within x) of the bounded states of non-root nodes; the root
    has all its states bounded (that is how the measured initial state enters), and
    every inner node its inputs. ``ng``: general constraints per non-root node
    (``C x`` only, ``D = 0``), none at the root. ``soft``: every general constraint is
    soft. ``soft_states``: the state bounds of the non-root nodes are soft too (a QP
    linearised far from the solution, e.g. at a stale plan, can have no point within
    them). Slacks per non-root node: the soft state bounds first (in ``idxbx_inner``
    order), then the general constraints from column ``g_slack``; their weights in
    ``Zl``, ``Zu`` (quadratic) and ``zl``, ``zu`` (linear), the slacks of the solution
    in ``sl_sol``, ``su_sol``.
    """

    def __init__(self, structure: ScenarioTreeQPStructure, nx: int, nu: int,
                 idxbx_inner: tuple[int, ...], ng: int,
                 options: HpipmOptions | None = None, soft: bool = False,
                 soft_states: bool = False) -> None:
        lib = _lib()
        self.options = options or HpipmOptions()
        self.structure = structure
        topo = structure.topology
        Nn = topo.Nn
        E = Nn - 1
        self.Nn, self.nx, self.nu, self.ng = Nn, nx, nu, ng
        leaf = topo.nkids == 0
        self.nu_n = np.where(leaf, 0, nu).astype(np.int32)
        self.nx_n = np.full(Nn, nx, dtype=np.int32)
        nbx = np.full(Nn, len(idxbx_inner), dtype=np.int32)
        nbx[0] = nx
        nbu = self.nu_n.copy()
        ng_n = np.full(Nn, ng, dtype=np.int32)
        ng_n[0] = 0
        nsx = np.full(Nn, len(idxbx_inner) if soft_states else 0, dtype=np.int32)
        nsx[0] = 0
        ns = nsx + (ng_n if soft else 0)
        self.soft, self.soft_states = bool(soft), bool(soft_states)
        self.g_slack = len(idxbx_inner) if soft_states else 0
        self.nb_n = nbx + nbu
        nbM = int(self.nb_n.max())
        # Dimensions.
        self._dim = _aligned(_STRUCT_BYTES)
        self._dim_mem = _aligned(lib.d_tree_ocp_qp_dim_memsize(Nn))
        dimp = self._dim.ctypes.data_as(ct.c_void_p)
        lib.d_tree_ocp_qp_dim_create(Nn, dimp, self._dim_mem.ctypes.data_as(ct.c_void_p))
        self._dims = [a.copy() for a in (self.nx_n, self.nu_n, nbx, nbu, ng_n, ns)]
        ip = lambda a: a.ctypes.data_as(ct.POINTER(ct.c_int))  # noqa: E731
        lib.d_tree_ocp_qp_dim_set_all(ct.byref(structure.tree), *[ip(a) for a in self._dims],
                                      dimp)
        # QP, solution, IPM argument and workspace.
        self._qp = _aligned(_STRUCT_BYTES)
        self._qp_mem = _aligned(lib.d_tree_ocp_qp_memsize(dimp))
        lib.d_tree_ocp_qp_create(dimp, self._qp.ctypes.data_as(ct.c_void_p),
                                 self._qp_mem.ctypes.data_as(ct.c_void_p))
        self._sol = _aligned(_STRUCT_BYTES)
        self._sol_mem = _aligned(lib.d_tree_ocp_qp_sol_memsize(dimp))
        lib.d_tree_ocp_qp_sol_create(dimp, self._sol.ctypes.data_as(ct.c_void_p),
                                     self._sol_mem.ctypes.data_as(ct.c_void_p))
        self._arg = _aligned(_STRUCT_BYTES)
        self._arg_mem = _aligned(lib.d_tree_ocp_qp_ipm_arg_memsize(dimp))
        argp = self._arg.ctypes.data_as(ct.c_void_p)
        lib.d_tree_ocp_qp_ipm_arg_create(dimp, argp, self._arg_mem.ctypes.data_as(ct.c_void_p))
        o = self.options
        lib.d_tree_ocp_qp_ipm_arg_set_default(_MODES[o.mode], argp)
        for name, value in (('iter_max', o.iter_max), ('warm_start', o.warm_start)):
            v = ct.c_int(value)
            getattr(lib, f'd_tree_ocp_qp_ipm_arg_set_{name}')(ct.byref(v), argp)
        for name in ('tol_stat', 'tol_eq', 'tol_ineq', 'tol_comp', 'mu0', 'reg_prim'):
            v = ct.c_double(getattr(o, name))
            getattr(lib, f'd_tree_ocp_qp_ipm_arg_set_{name}')(ct.byref(v), argp)
        self._ws = _aligned(_STRUCT_BYTES)
        self._ws_mem = _aligned(lib.d_tree_ocp_qp_ipm_ws_memsize(dimp, argp))
        lib.d_tree_ocp_qp_ipm_ws_create(dimp, argp, self._ws.ctypes.data_as(ct.c_void_p),
                                        self._ws_mem.ctypes.data_as(ct.c_void_p))
        # Data buffers (transposed for column-major), rows per node or edge.
        z = np.zeros
        self.A_T = z((E, nx, nx))
        self.B_T = z((E, nu, nx))
        self.b = z((E, nx))
        self.Q = z((Nn, nx, nx))
        self.S = z((Nn, nx, nu))   # S is nu x nx; column-major = S.T row-major
        self.R = z((Nn, nu, nu))
        self.q = z((Nn, nx))
        self.r = z((Nn, nu))
        self.idxb = z((Nn, max(nbM, 1)), dtype=np.int32)
        self.lb = z((Nn, max(nbM, 1)))
        self.ub = z((Nn, max(nbM, 1)))
        self.C_T = z((Nn, nx, max(ng, 1)))
        self.D_T = z((Nn, max(nu, 1), max(ng, 1)))
        self.lg = z((Nn, max(ng, 1)))
        self.ug = z((Nn, max(ng, 1)))
        for n in range(Nn):
            if n == 0:
                self.idxb[0, :nu + nx] = np.arange(nu + nx)
            else:
                off = self.nu_n[n]
                self.idxb[n, :off] = np.arange(off)
                self.idxb[n, off:off + len(idxbx_inner)] = off + np.asarray(idxbx_inner)
        # Slacks: the first nsx[n] soften the state bounds of node n (box rows nbu[n]
        # onwards), the rest its general constraints (rows nb_n[n] onwards).
        ngs = max(int(ns.max()), 1)
        self.Zl, self.Zu, self.zl, self.zu = (z((Nn, ngs)) for _ in range(4))
        self._ls0 = z((Nn, ngs))   # slack lower bounds: 0
        self._idxs = z((Nn, ngs), dtype=np.int32)
        self._idxs_rev = np.full((Nn, nbM + max(ng, 1)), -1, dtype=np.int32)
        for n in range(Nn):
            rows = [int(nbu[n]) + j for j in range(int(nsx[n]))]
            rows += [int(self.nb_n[n]) + j for j in range(int(ns[n] - nsx[n]))]
            for j, row in enumerate(rows):
                self._idxs[n, j] = row
                self._idxs_rev[n, row] = j
        # Solution buffers.
        self.u_sol = z((Nn, max(nu, 1)))
        self.x_sol = z((Nn, nx))
        self.pi_sol = z((max(E, 1), nx))
        self.lam_lb = z((Nn, max(nbM, 1)))
        self.lam_ub = z((Nn, max(nbM, 1)))
        self.lam_lg = z((Nn, max(ng, 1)))
        self.lam_ug = z((Nn, max(ng, 1)))
        self.sl_sol = z((Nn, ngs))
        self.su_sol = z((Nn, ngs))
        self._lam_s = [z((Nn, ngs)) for _ in range(2)]
        P = _ptr_array
        self._set_args = [P(self.A_T), P(self.B_T), P(self.b), P(self.Q), P(self.S), P(self.R),
                          P(self.q), P(self.r), P(self.idxb, ct.c_int), P(self.lb), P(self.ub),
                          P(self.C_T), P(self.D_T), P(self.lg), P(self.ug),
                          P(self.Zl), P(self.Zu), P(self.zl), P(self.zu),
                          P(self._idxs, ct.c_int), P(self._idxs_rev, ct.c_int),
                          P(self._ls0), P(self._ls0)]
        self._get_args = [P(self.u_sol), P(self.x_sol), P(self.sl_sol),
                          P(self.su_sol), P(self.pi_sol), P(self.lam_lb), P(self.lam_ub),
                          P(self.lam_lg), P(self.lam_ug), P(self._lam_s[0]),
                          P(self._lam_s[1])]
        self._qpp = self._qp.ctypes.data_as(ct.c_void_p)
        self._solp = self._sol.ctypes.data_as(ct.c_void_p)
        self._argp = argp
        self._wsp = self._ws.ctypes.data_as(ct.c_void_p)
        self._status = ct.c_int(0)
        self._iter = ct.c_int(0)
        self._lib = lib

    def solve(self) -> tuple[int, int]:
        """Copy the buffers into HPIPM, solve, fill the solution buffers.

        Returns ``(status, iterations)``; ``status`` one of the ``HPIPM_*`` statuses
        (``HPIPM_SUCCESS``, ..., named in ``HPIPM_STATUS``).
        """
        lib = self._lib
        lib.d_tree_ocp_qp_set_all(*self._set_args, self._qpp)
        lib.d_tree_ocp_qp_ipm_solve(self._qpp, self._solp, self._argp, self._wsp)
        lib.d_tree_ocp_qp_sol_get_all(self._qpp, self._solp, *self._get_args)
        lib.d_tree_ocp_qp_ipm_get_status(self._wsp, ct.byref(self._status))
        lib.d_tree_ocp_qp_ipm_get_iter(self._wsp, ct.byref(self._iter))
        return self._status.value, self._iter.value
