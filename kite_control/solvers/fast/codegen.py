"""Compile casadi Functions to C with gcc at first use and call them through ctypes.

``CompiledFunction(f)`` generates C code for ``f``, compiles it into a shared library
cached under ``$XDG_CACHE_HOME/kite_control`` (default ``~/.cache/kite_control``),
keyed by a hash of the serialised function, the casadi version and the compiler
flags, and calls it with numpy buffers (no casadi call overhead). Without a working
``gcc`` (or with ``compile=False``) it evaluates ``f`` with casadi's virtual machine
instead; results are the same.

Inputs and outputs must be dense; an ``(n, m)`` casadi matrix maps to a C-ordered
numpy array of shape ``(m, n)`` (casadi is column-major).
"""

from __future__ import annotations

import ctypes as ct
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
import numpy as np

DEFAULT_FLAGS = ('-O2', '-fPIC', '-shared')


def cache_directory() -> Path:
    """Where compiled libraries are kept (created on demand)."""
    base = os.environ.get('XDG_CACHE_HOME') or os.path.join(os.path.expanduser('~'), '.cache')
    return Path(base) / 'kite_control'


class CompiledFunction:
    """A casadi Function evaluated from gcc-compiled C (or casadi's VM as a fallback).

    ``compiled`` tells which path is used; ``library`` the shared library path.
    """

    def __init__(self, f: ca.Function, compile: bool = True,  # noqa: A002 - public keyword
                 flags: tuple[str, ...] = DEFAULT_FLAGS, cache_dir: Path | None = None) -> None:
        self.function = f
        for i in range(f.n_in()):
            if not f.sparsity_in(i).is_dense():
                raise ValueError(f"input {i} of {f.name()} is not dense")
        for i in range(f.n_out()):
            if not f.sparsity_out(i).is_dense():
                raise ValueError(f"output {i} of {f.name()} is not dense")
        self.in_shapes = [(f.size2_in(i), f.size1_in(i)) for i in range(f.n_in())]
        self.out_shapes = [(f.size2_out(i), f.size1_out(i)) for i in range(f.n_out())]
        self.compiled = False
        self.library: Path | None = None
        self.compile_error: str | None = None
        if compile and shutil.which('gcc'):
            try:
                self._load(self._build(f, flags, cache_dir or cache_directory()))
                self.compiled = True
            except (OSError, subprocess.CalledProcessError, AttributeError) as err:
                self.compile_error = str(err)

    @staticmethod
    def _build(f: ca.Function, flags: tuple[str, ...], cache_dir: Path) -> Path:
        key = hashlib.sha256((f.serialize() + ca.__version__ + ' '.join(flags)).encode())
        name = f"{f.name()}_{key.hexdigest()[:16]}"
        lib = cache_dir / f"lib{name}.so"
        if lib.exists():
            return lib
        cache_dir.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=cache_dir) as tmp:
            cg = ca.CodeGenerator(f"{name}.c", {'with_header': False})
            cg.add(f)
            cg.generate(tmp + os.sep)
            out = Path(tmp) / f"lib{name}.so"
            subprocess.run(['gcc', *flags, '-o', str(out), str(Path(tmp) / f"{name}.c"), '-lm'],
                           check=True, capture_output=True)
            os.replace(out, lib)  # atomic: concurrent builders leave one good file
        return lib

    def _load(self, lib: Path) -> None:
        f = self.function
        self._dll = ct.CDLL(str(lib))
        self._fn = getattr(self._dll, f.name())
        self._fn.restype = ct.c_int
        self._fn.argtypes = [ct.POINTER(ct.c_void_p), ct.POINTER(ct.c_void_p),
                             ct.c_void_p, ct.c_void_p, ct.c_int]
        self._arg = (ct.c_void_p * max(f.sz_arg(), 1))()
        self._res = (ct.c_void_p * max(f.sz_res(), 1))()
        self._iw = np.zeros(max(f.sz_iw(), 1), dtype=np.int64)
        self._w = np.zeros(max(f.sz_w(), 1))
        self.library = lib

    def __call__(self, inputs: list[np.ndarray], outputs: list[np.ndarray]) -> None:
        """Evaluate with ``inputs`` (float64, C-contiguous, shapes ``in_shapes``) into the
        preallocated ``outputs`` (shapes ``out_shapes``)."""
        if self.compiled:
            for i, a in enumerate(inputs):
                self._arg[i] = a.ctypes.data
            for i, a in enumerate(outputs):
                self._res[i] = a.ctypes.data
            if self._fn(self._arg, self._res, self._iw.ctypes.data, self._w.ctypes.data, 0):
                raise RuntimeError(f"evaluation of {self.function.name()} failed")
            return
        args = [ca.DM(a.T) for a in inputs]
        res = self.function.call(args)
        for i, r in enumerate(res):
            outputs[i][...] = np.asarray(r).T
