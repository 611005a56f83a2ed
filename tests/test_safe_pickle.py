"""The one restricted unpickler: a malicious pickle runs no code through any reader of user files
(SMPL .pkl / .npz, GMM prior .pkl / .npz, VPoser checkpoint, converter .npz), and every reader
shares ``everybody.safe_pickle``'s allow-list."""

from __future__ import annotations

import io
import os
import pickle
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from everybody.body.smpl_file import SMPLFileError, SMPLUnpickler, read_smpl_file
from everybody.convert.common import read_npz
from everybody.priors_smpl import GMMPosePrior, PriorFileError, VPoserPrior
from everybody.safe_pickle import SafePickleModule, SafeUnpickler, Stub, allowed_global, safe_load_npz
from test_priors_smpl import _randomised_vposer_state, make_gmm
from test_smpl import make_synthetic_smpl


def _evil(marker: Path) -> object:
    class Evil:
        def __reduce__(self):
            return (os.system, (f"touch {marker}",))

    return Evil()


def _popen(marker: Path) -> object:
    class Evil:
        def __reduce__(self):
            return (subprocess.Popen, (["touch", str(marker)],))

    return Evil()


def test_one_allow_list() -> None:
    """The SMPL unpickler and the torch pickle module are the shared SafeUnpickler (same find_class)."""
    assert issubclass(SMPLUnpickler, SafeUnpickler)
    assert SMPLUnpickler.find_class is SafeUnpickler.find_class
    assert SafePickleModule.Unpickler is SafeUnpickler
    for module, name in (("os", "system"), ("posix", "system"), ("subprocess", "Popen"), ("builtins", "eval"),
                         ("builtins", "exec"), ("builtins", "getattr"), ("torch", "load")):  # fmt: skip
        assert not allowed_global(module, name)
        for cls in (SafeUnpickler, SMPLUnpickler):
            stub = cls(io.BytesIO(b"")).find_class(module, name)
            assert issubclass(stub, Stub) and stub.__module__ == f"stub.{module}"
    assert allowed_global("numpy", "ndarray") and allowed_global("torch._utils", "_rebuild_tensor_v2")


@pytest.mark.parametrize("make", [_evil, _popen])
def test_malicious_pickles_run_no_code(tmp_path: Path, make) -> None:
    marker = tmp_path / "pwned"
    data, _ = make_synthetic_smpl(per_joint=20)
    data = {k: v for k, v in data.items() if not k.startswith("_")}

    # SMPL .pkl: the evil object stands where an array should be
    smpl = tmp_path / "SMPL_NEUTRAL.pkl"
    with open(smpl, "wb") as fh:
        pickle.dump({**data, "v_template": make(marker)}, fh, protocol=2)
    with pytest.raises(SMPLFileError, match="v_template"):
        read_smpl_file(smpl)

    # SMPL .npz: the evil object inside an object array
    npz = tmp_path / "SMPL_NEUTRAL.npz"
    np.savez(npz, **{**data, "J_regressor": np.array(make(marker), dtype=object)})
    with pytest.raises(SMPLFileError, match="J_regressor"):
        read_smpl_file(npz)
    assert isinstance(safe_load_npz(npz)["J_regressor"].item(), Stub)
    assert isinstance(read_npz(npz)["J_regressor"].item(), Stub)  # the converters' reader

    # GMM prior .pkl
    gmm = tmp_path / "gmm_08.pkl"
    with open(gmm, "wb") as fh:
        pickle.dump({**make_gmm(m=2, d=6), "means": make(marker)}, fh, protocol=2)
    with pytest.raises(PriorFileError, match="'means' is not a numeric array"):
        GMMPosePrior.load(gmm)

    # VPoser checkpoint: weights_only refuses it, the fallback builds the evil object as a stub
    ckpt = tmp_path / "V02_05_epoch=08_val_loss=0.03.ckpt"
    vp = {f"vp_model.{k}": v for k, v in _randomised_vposer_state().items()}
    torch.save({"state_dict": vp, "hyper_parameters": {"evil": make(marker)}}, ckpt)
    prior = VPoserPrior.load(ckpt)
    assert prior.decode(torch.zeros(1, 32)).pose.shape == (1, 21, 3)

    assert not marker.exists()
