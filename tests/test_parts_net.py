"""The learned part segmenter: shapes, the label map's rules, checkpoints, and training that resumes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from everybody.parts_net import model as pn
from everybody.parts_net.train import (
    PartsTrainConfig,
    _silhouette_noise,
    augment,
    export,
    load_part_data,
    train_parts,
)
from everybody.synth import SynthConfig, generate

SMALL = pn.PartsNetConfig(crop_size=32, width=4, levels=2, stem_stride=2)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("parts") / "obese"
    generate(root, split="obese", n=4, seed=3, config=SynthConfig(image_size=96, batch_size=4), progress=False)
    return root


def test_forward_shape_and_config_check():
    net = pn.PartsNet(SMALL).eval()
    assert net(torch.zeros(2, 27, 32, 32)).shape == (2, 6, 32, 32)
    with pytest.raises(ValueError, match="multiple of"):
        pn.PartsNetConfig(crop_size=30, levels=2, stem_stride=2)


def test_segment_labels_only_the_silhouette():
    torch.manual_seed(0)
    net = pn.PartsNet(SMALL).eval()
    rgb = np.random.default_rng(0).integers(0, 255, (50, 40, 3), dtype=np.uint8)
    mask = np.zeros((50, 40), bool)
    mask[10:40, 12:30] = True
    kp = np.zeros((17, 3), np.float32)
    kp[:, 0], kp[:, 1], kp[:, 2] = 20, np.linspace(10, 40, 17), 2
    lab = pn.segment(net, rgb, mask, kp, np.array([12, 10, 18, 30], np.float32))
    assert lab.dtype == np.uint8 and lab.shape == mask.shape
    assert (lab[~mask] == 0).all() and (lab[mask] >= 1).all() and (lab[mask] <= 6).all()
    # one batch for two people gives what each gets alone
    other = np.zeros_like(mask)
    other[0:20, 0:10] = True
    both = pn.segment_people(net, rgb, [(mask, kp, np.array([12, 10, 18, 30], np.float32)),
                                        (other, kp, np.array([0, 0, 10, 20], np.float32))])  # fmt: skip
    assert np.array_equal(both[0], lab)
    assert (both[1][~other] == 0).all()
    with pytest.raises(ValueError, match="person 0"):
        pn.segment_people(net, rgb, [(mask[:10], kp, np.zeros(4))])


def test_mirror_channel_maps_match_a_mirrored_person():
    """The mirrored crop's input equals the input of the mirrored person (image and labels mirrored,
    left and right exchanged), and a network that echoes the part channels gets the same parts
    from both passes, so the average keeps them."""
    from everybody.body.keypoints import COCO17_FLIP
    from everybody.body.parts import FLIP_LABELS
    from everybody.regressor.proxy import encode_proxy

    rng = np.random.default_rng(1)
    H = W = 64
    rgb = torch.from_numpy(rng.integers(0, 255, (1, H, W, 3), dtype=np.uint8))
    lab = torch.from_numpy(rng.integers(0, 7, (1, H, W), dtype=np.uint8))
    kp = torch.from_numpy(np.c_[rng.uniform(8, 56, (17, 2)), np.full(17, 2.0)].astype(np.float32))[None]
    box = torch.tensor([[32.0, 32.0, 64.0]])
    x = encode_proxy(kp, lab, box, 64, 2.0, images=rgb)  # 1:1, so nearest sampling mirrors exactly
    kpm = kp[:, list(COCO17_FLIP)].clone()
    kpm[..., 0] = W - kpm[..., 0]
    swap = torch.tensor(FLIP_LABELS, dtype=torch.uint8)
    xm = encode_proxy(kpm, swap[lab.flip(-1).long()], box, 64, 2.0, images=rgb.flip(2))
    assert torch.allclose(x.flip(-1)[:, pn._MIRROR_INPUT], xm, atol=1e-5)

    class Echo(torch.nn.Module):  # logits = 10 x the one-hot of the input's part channels
        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return 10 * x[:, 18:24]

    out = pn.mirrored_logits(Echo(), x)
    body = lab[0] > 0
    assert torch.equal(out[0].argmax(0)[body], lab[0][body].long() - 1)
    assert bool((out[0].max(0).values[body] > -1e-3).all())  # both passes agree on every part


def test_checkpoint_round_trip_and_bad_files(tmp_path):
    net = pn.PartsNet(SMALL).eval()
    path = tmp_path / "p.pt"
    torch.save(pn.checkpoint(net), path)
    back = pn.load(path)
    x = torch.randn(1, 27, 32, 32)
    assert torch.equal(net(x), back(x)) and back.cfg == SMALL
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="bad.pt"):
        pn.load(bad)
    torch.save({"format": "something else"}, bad)
    with pytest.raises(ValueError, match="format"):
        pn.load(bad)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        pn.load(tmp_path / "missing.pt")


def test_augment_keeps_parts_and_mirrors_consistently(tiny):
    data = load_part_data([str(tiny)], SMALL, progress=False)
    assert len(data) == 4 and data.rgb.shape[1:] == (44, 44, 3)
    cfg = PartsTrainConfig(data=[str(tiny)], out="unused", net=SMALL, silhouette_noise=0)
    for seed in range(4):  # mirrored or not, the input silhouette is the body's
        x, y = augment(data, torch.arange(4), cfg, torch.Generator().manual_seed(seed))
        assert x.shape == (4, 27, 32, 32) and y.shape == (4, 32, 32)
        assert set(y.unique().tolist()) <= set(range(-1, 6)) and (y >= 0).any()
        # channel 17 ("background") is 0 exactly on the body and outside the image
        assert (x[:, 17][y >= 0] == 0).all() and (x[:, 17].sum() > 0)


def test_silhouette_noise_erodes_and_dilates():
    sil = torch.zeros(3, 12, 12, dtype=torch.uint8)
    sil[:, 4:8, 4:8] = 255
    sil[:, 0, :] = 254  # outside the image: kept
    out = _silhouette_noise(sil, torch.tensor([-1, 0, 2]))
    assert [int((o == 255).sum()) for o in out] == [4, 16, 64]
    assert (out[:, 0] == 254).all()


def test_training_resumes_to_the_same_weights(tiny, tmp_path):
    base = PartsTrainConfig(data=[str(tiny)], out=str(tmp_path / "a.pt"), val=str(tiny), net=SMALL, steps=4,
                            batch_size=2, warmup=1, checkpoint_every=2, val_every=2, workers=1)  # fmt: skip
    train_parts(base, progress=False)
    other = replace(base, out=str(tmp_path / "b.pt"))
    train_parts(other, progress=False, stop_at=3)  # as if killed after step 3 (last checkpoint: step 3)
    assert torch.load(tmp_path / "b.pt", weights_only=True)["step"] == 3
    train_parts(other, progress=False)
    a, b = pn.load(tmp_path / "a.pt"), pn.load(tmp_path / "b.pt")
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values(), strict=True):
        assert torch.allclose(va.float(), vb.float(), atol=1e-6), k
    hist = torch.load(tmp_path / "a.pt", weights_only=True)["history"]
    assert [h["step"] for h in hist] == [2, 4] and all(0 <= h["val_iou"] <= 1 for h in hist)
    small = export(tmp_path / "a.pt", tmp_path / "c.pt")
    assert "optimizer" not in torch.load(small, weights_only=True)
    x = torch.randn(1, 27, 32, 32)
    assert torch.equal(pn.load(small)(x), a(x))
    with pytest.raises(ValueError, match="other settings"):
        train_parts(replace(base, lr=1e-1), progress=False)


def test_cli_train_parts_errors(tmp_path):
    from typer.testing import CliRunner

    from everybody.cli import app

    r = CliRunner().invoke(app, ["train-parts", "--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "p.pt")])
    assert r.exit_code == 2 and "nowhere" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(app, ["train-parts", "--data", str(tmp_path), "--out", str(tmp_path / "p.pt"), "--steps", "0"])
    assert r.exit_code == 2 and "--steps" in r.output


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    root = tmp_path_factory.mktemp("renders") / "standard"
    generate(root, split="standard", n=3, seed=11, config=SynthConfig(image_size=256, batch_size=3, clean=True),
             progress=False)  # fmt: skip
    return root


def _people(root):
    from everybody.data import Dataset
    from everybody.detect import Person

    ds = Dataset(root)
    for i in range(len(ds)):
        it = ds.item(i)
        truth = ds.load_mask(i)[0]
        yield ds.load_image(i), truth, Person(keypoints=it.keypoints, scores=np.ones(17), mask=truth > 0, bbox=it.bbox, score=1.0)


def test_shipped_segmenter_labels_renders(renders):
    from everybody.metrics import miou
    from everybody.photos import masks_of

    for rgb, truth, person in _people(renders):
        (pm,) = masks_of(rgb, [person], "net")
        assert pm.source == "net" and pm.agreement >= pn.MIN_AGREEMENT
        assert (pm.mask[truth == 0] == 0).all()
        iou = float(miou(torch.from_numpy(pm.mask[None].astype(np.int64)), torch.from_numpy(truth[None].astype(np.int64)))[0])
        assert iou > 0.7, iou  # validation: 0.85 on average


def test_segmenter_that_disagrees_with_the_keypoints_is_not_used(renders, monkeypatch):
    from everybody import photos
    from everybody.data.parts_from_keypoints import parts_from_keypoints

    # a segmenter gone astray: everything labelled head
    monkeypatch.setattr(pn, "segment_people", lambda net, rgb, people: [np.where(p[0], 1, 0).astype(np.uint8) for p in people])
    rgb, truth, person = next(_people(renders))
    (pm,) = photos.masks_of(rgb, [person], "net")
    assert pm.source == "keypoints" and pm.agreement < pn.MIN_AGREEMENT
    assert np.array_equal(pm.mask, parts_from_keypoints(person.mask, person.keypoints))
