"""The one restricted unpickler of every user file: SMPL models, GMM and VPoser priors, 3DPW
sequences and the object arrays of converter ``.npz`` inputs.

A pickle names the globals it needs (``module.name``); ``SafeUnpickler.find_class`` imports only
those on the allow-list (``allowed_global``: containers, numbers, strings, numpy arrays and dtypes,
torch tensors and storages, scipy sparse matrices). Every other global (``os.system``,
``subprocess.Popen``, any class) is replaced by an inert subclass of ``Stub`` and never imported,
so a crafted file cannot run code: a stub called with the pickled arguments only records them.
Subclasses map module prefixes to their own stand-ins with ``stand_ins`` (SMPL maps ``chumpy``).
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["Stub", "allowed_global", "SafeUnpickler", "SafePickleModule", "safe_load_npz"]

_SAFE_BUILTINS = {"dict", "list", "set", "frozenset", "tuple", "int", "float", "complex", "bool", "str",
                  "bytes", "bytearray", "slice", "range", "object"}  # fmt: skip
_SPARSE = {"csc_matrix", "csr_matrix", "coo_matrix", "bsr_matrix", "dia_matrix", "lil_matrix", "dok_matrix",
           "csc_array", "csr_array", "coo_array"}  # fmt: skip
_NUMPY_2 = int(np.__version__.split(".")[0]) >= 2


class Stub:
    """Inert stand-in for a global that is not allow-listed (never imported); keeps its pickled
    arguments (``args``, ``kwargs``) and state (``state``)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        self.args, self.kwargs = args, kwargs

    def __setstate__(self, state: Any) -> None:
        self.state = state


def allowed_global(module: str, name: str) -> bool:
    """The allow-list: containers, numbers, numpy arrays / dtypes, torch tensors / storages
    (scipy sparse matrices are allowed by ``SafeUnpickler`` itself)."""
    if module in ("builtins", "__builtin__"):
        return name in _SAFE_BUILTINS
    if module in ("collections",):
        return name in ("OrderedDict", "defaultdict")
    if module == "copyreg":
        return name == "_reconstructor"
    if module == "_codecs":
        return name == "encode"
    if module in ("numpy", "numpy.dtypes"):
        return name in ("ndarray", "dtype") or name.endswith("DType")
    if module in ("numpy.core.multiarray", "numpy._core.multiarray"):
        return name in ("_reconstruct", "scalar")
    if module == "torch._utils":
        return name.startswith("_rebuild_")
    if module == "torch":
        return (
            name in ("Size", "device")
            or name.endswith("Storage")
            or isinstance(getattr(torch, name, None), torch.dtype)
        )
    if module == "torch.nn.parameter":
        return name == "Parameter"
    return False


class SafeUnpickler(pickle.Unpickler):
    """``pickle.Unpickler`` that builds only allow-listed globals (see the module docstring).

    ``stand_ins`` maps module prefixes (e.g. ``"chumpy"``) to classes used instead of the pickled
    ones; ``numpy.core`` is read as ``numpy._core`` under numpy 2.
    """

    stand_ins: dict[str, type] = {}

    def find_class(self, module: str, name: str) -> Any:
        if module.startswith("numpy.core") and _NUMPY_2:
            module = "numpy._core" + module[len("numpy.core") :]
        for prefix, cls in self.stand_ins.items():
            if module == prefix or module.startswith(prefix + "."):
                return cls
        if module.startswith("scipy.sparse") and name in _SPARSE:
            import scipy.sparse  # only for files that hold one (0.15 s to import)

            return getattr(scipy.sparse, name)
        if allowed_global(module, name):
            return super().find_class(module, name)
        return type(name, (Stub,), {"__module__": f"stub.{module}"})


class SafePickleModule:
    """A ``pickle_module`` for ``torch.load(..., weights_only=False)`` built on ``SafeUnpickler``."""

    Unpickler = SafeUnpickler
    load = staticmethod(lambda fh, **kw: SafeUnpickler(fh, **kw).load())


def safe_load_npz(path: str | Path) -> dict[str, Any]:
    """The arrays of an ``.npz`` without ``allow_pickle``; object arrays (e.g. a sparse matrix
    saved by numpy) are rebuilt with ``SafeUnpickler`` instead of ``pickle``."""
    out: dict[str, Any] = {}
    with zipfile.ZipFile(path) as zf:
        for member in zf.namelist():
            if not member.endswith(".npy"):
                continue
            with zf.open(member) as fh:
                version = np.lib.format.read_magic(fh)
                shape, fortran, dtype = np.lib.format._read_array_header(fh, version)
                if dtype.hasobject:
                    arr = SafeUnpickler(fh, encoding="latin1").load()
                    arr = np.asarray(arr) if not isinstance(arr, np.ndarray) else arr
                else:
                    count = int(np.prod(shape)) if shape else 1
                    data = fh.read(count * dtype.itemsize)
                    if len(data) != count * dtype.itemsize:
                        raise ValueError(f"{member}: truncated array data")
                    arr = np.frombuffer(data, dtype=dtype, count=count)
                    arr = arr.reshape(shape, order="F" if fortran else "C").copy()
            out[member[: -len(".npy")]] = arr
    return out
