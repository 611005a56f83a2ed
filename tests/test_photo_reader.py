"""everybody.data.photo: every test writes the files it reads (no fixtures on disk)."""

from __future__ import annotations

import io
import json
import math
import os
import pickle
import struct
import subprocess
import sys
import textwrap
import zlib
from pathlib import Path

import numpy as np
import pytest
from PIL import Image, ImageFile, ImageOps

from everybody.data.errors import DataError
from everybody.data.photo import (
    ALPHA_BACKGROUND,
    Photo,
    PhotoError,
    PhotoNotFound,
    collect_photos,
    focal_px_from_exif,
    list_photos,
    photo_stem,
    read_photo,
)


def _one_line_error(path: Path, match: str, **kw) -> PhotoError:
    with pytest.raises(PhotoError, match=match) as ei:
        read_photo(path, **kw)
    msg = str(ei.value)
    assert "\n" not in msg and str(path) in msg, msg
    return ei.value


def _quadrants(w: int = 60, h: int = 40) -> np.ndarray:
    """RGB test card: red top-left, green top-right, blue bottom-left, white bottom-right."""
    a = np.zeros((h, w, 3), np.uint8)
    a[: h // 2, : w // 2] = (255, 0, 0)
    a[: h // 2, w // 2 :] = (0, 255, 0)
    a[h // 2 :, : w // 2] = (0, 0, 255)
    a[h // 2 :, w // 2 :] = (255, 255, 255)
    return a


def _near(px: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> bool:
    return bool(np.all(np.abs(px.astype(int) - np.array(rgb)) <= tol))


# ---------------------------------------------------------------------------------------------
# unreadable files


def test_text_file(tmp_path: Path) -> None:
    f = tmp_path / "notes.jpg"
    f.write_text("this is not an image\n" * 10)
    _one_line_error(f, "not an image")


def test_empty_file(tmp_path: Path) -> None:
    f = tmp_path / "empty.png"
    f.write_bytes(b"")
    _one_line_error(f, "empty file")


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(PhotoNotFound) as ei:
        read_photo(tmp_path / "nope.jpg")
    assert isinstance(ei.value, FileNotFoundError) and isinstance(ei.value, ValueError)
    assert "nope.jpg" in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(PhotoError, match="not a regular file"):
        read_photo(tmp_path)


def test_truncated_jpeg_is_refused_not_grey_padded(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    data = io.BytesIO()
    Image.fromarray((rng.random((120, 160, 3)) * 255).astype(np.uint8)).save(data, "JPEG", quality=90)
    raw = data.getvalue()
    for frac in (0.5, 0.9):
        f = tmp_path / f"cut{frac}.jpg"
        f.write_bytes(raw[: int(len(raw) * frac)])
        _one_line_error(f, "truncated")
    # also when a caller switched Pillow's global "load truncated images" on
    old = ImageFile.LOAD_TRUNCATED_IMAGES
    ImageFile.LOAD_TRUNCATED_IMAGES = True
    try:
        _one_line_error(tmp_path / "cut0.5.jpg", "truncated")
        assert ImageFile.LOAD_TRUNCATED_IMAGES is True
    finally:
        ImageFile.LOAD_TRUNCATED_IMAGES = old


def test_corrupt_png(tmp_path: Path) -> None:
    data = io.BytesIO()
    Image.fromarray(_quadrants()).save(data, "PNG")
    raw = bytearray(data.getvalue())
    idat = raw.index(b"IDAT")
    raw[idat + 8 : idat + 28] = b"\xff" * 20  # garbage inside the compressed stream
    f = tmp_path / "bad.png"
    f.write_bytes(bytes(raw))
    err = _one_line_error(f, "cannot decode")
    assert isinstance(err, DataError) and isinstance(err, ValueError)
    f2 = tmp_path / "half.png"
    f2.write_bytes(data.getvalue()[: len(data.getvalue()) // 2])
    _one_line_error(f2, "cannot decode|truncated")


def test_error_pickles(tmp_path: Path) -> None:
    e = PhotoError(tmp_path / "x.jpg", "broken")
    e2 = pickle.loads(pickle.dumps(e))
    assert type(e2) is PhotoError and str(e2) == str(e)
    n = pickle.loads(pickle.dumps(PhotoNotFound("y.jpg")))
    assert isinstance(n, FileNotFoundError) and str(n) == "y.jpg: no such file or folder"


# ---------------------------------------------------------------------------------------------
# modes


def test_rgb_png_roundtrip(tmp_path: Path) -> None:
    a = _quadrants()
    f = tmp_path / "q.png"
    Image.fromarray(a).save(f)
    ph = read_photo(f)
    assert isinstance(ph, Photo)
    assert ph.rgb.dtype == np.uint8 and ph.rgb.shape == (40, 60, 3)
    np.testing.assert_array_equal(ph.rgb, a)
    assert ph.original_size == (60, 40) and ph.scale == 1.0 and ph.focal_px is None and ph.path == f
    assert ph.size == (60, 40) and ph.K() is None


@pytest.mark.parametrize("ext,kw", [(".bmp", {}), (".tif", {}), (".tiff", {"compression": "tiff_lzw"}),
                                    (".webp", {"lossless": True}), (".jpeg", {"quality": 98, "subsampling": 0})])
def test_formats(tmp_path: Path, ext: str, kw: dict) -> None:
    a = _quadrants()
    f = tmp_path / f"q{ext}"
    Image.fromarray(a).save(f, **kw)
    ph = read_photo(f)
    assert ph.rgb.shape == a.shape and ph.rgb.dtype == np.uint8
    assert np.abs(ph.rgb.astype(int) - a).mean() < 3


def test_cmyk_jpeg(tmp_path: Path) -> None:
    f = tmp_path / "cmyk.jpg"
    Image.new("CMYK", (32, 24), (0, 255, 255, 0)).save(f, "JPEG", quality=95)  # pure red in CMYK
    ph = read_photo(f)
    assert ph.rgb.shape == (24, 32, 3) and ph.rgb.dtype == np.uint8
    assert _near(ph.rgb[12, 16], (255, 0, 0), 20)


def test_16bit_grey_png_scaled_not_clipped(tmp_path: Path) -> None:
    g = np.tile(np.linspace(0, 65535, 64).round().astype(np.uint16), (8, 1))
    f = tmp_path / "g16.png"
    Image.fromarray(g).save(f)
    with Image.open(f) as im:
        assert im.mode in ("I;16", "I")
    ph = read_photo(f)
    assert ph.rgb.shape == (8, 64, 3)
    expected = np.round(g.astype(np.float64) * 255 / 65535)
    assert np.abs(ph.rgb[..., 0].astype(float) - expected).max() <= 1
    assert ph.rgb[0, 0, 0] == 0 and ph.rgb[0, -1, 0] == 255 and 120 <= ph.rgb[0, 32, 0] <= 135
    assert np.all(ph.rgb[..., 0] == ph.rgb[..., 2])
    # 32-bit "I" holding 16-bit values
    f32 = tmp_path / "i32.tif"
    Image.fromarray(g.astype(np.int32), "I").save(f32)
    ph32 = read_photo(f32)
    assert np.abs(ph32.rgb[..., 1].astype(float) - expected).max() <= 1


def test_grey_and_1bit(tmp_path: Path) -> None:
    g = np.tile(np.arange(0, 256, 4, dtype=np.uint8), (4, 1))
    f = tmp_path / "g8.png"
    Image.fromarray(g, "L").save(f)
    ph = read_photo(f)
    np.testing.assert_array_equal(ph.rgb, np.repeat(g[:, :, None], 3, 2))
    b = np.zeros((10, 16), bool)
    b[:, 8:] = True
    f1 = tmp_path / "bw.png"
    Image.fromarray(b).convert("1").save(f1)
    with Image.open(f1) as im:
        assert im.mode == "1"
    ph1 = read_photo(f1)
    assert ph1.rgb.dtype == np.uint8 and set(np.unique(ph1.rgb)) == {0, 255}
    assert (ph1.rgb[:, 8:] == 255).all() and (ph1.rgb[:, :8] == 0).all()


def test_alpha_is_composited_over_white(tmp_path: Path) -> None:
    rgba = np.zeros((10, 20, 4), np.uint8)
    rgba[..., 0] = 200  # red-ish everywhere
    rgba[:, :10, 3] = 255  # left opaque, right transparent
    rgba[:, 10:15, 3] = 128  # half transparent
    f = tmp_path / "a.png"
    Image.fromarray(rgba, "RGBA").save(f)
    ph = read_photo(f)
    assert tuple(ph.rgb[5, 2]) == (200, 0, 0)
    assert tuple(ph.rgb[5, 18]) == ALPHA_BACKGROUND == (255, 255, 255)
    assert _near(ph.rgb[5, 12], (228, 127, 127), 3)
    la = np.zeros((6, 6, 2), np.uint8)
    la[..., 0] = 50
    la[:3, :, 1] = 255
    f2 = tmp_path / "la.png"
    Image.fromarray(la, "LA").save(f2)
    ph2 = read_photo(f2)
    assert tuple(ph2.rgb[0, 0]) == (50, 50, 50) and tuple(ph2.rgb[5, 5]) == (255, 255, 255)


def test_palette_with_transparency(tmp_path: Path) -> None:
    im = Image.new("P", (8, 8), 0)
    im.putpalette([0, 0, 255] + [0, 255, 0] + [0, 0, 0] * 254)
    im.paste(1, (4, 0, 8, 8))
    im.info["transparency"] = 0  # index 0 (blue) is transparent
    f = tmp_path / "p.png"
    im.save(f, transparency=0)
    with Image.open(f) as chk:
        assert chk.mode == "P"
    ph = read_photo(f)
    assert tuple(ph.rgb[3, 1]) == (255, 255, 255) and tuple(ph.rgb[3, 6]) == (0, 255, 0)
    f2 = tmp_path / "p.gif.png"
    im2 = Image.new("P", (4, 4), 1)
    im2.putpalette([0, 0, 255] + [10, 20, 30] + [0, 0, 0] * 254)
    im2.save(f2)
    assert tuple(read_photo(f2).rgb[0, 0]) == (10, 20, 30)


# ---------------------------------------------------------------------------------------------
# EXIF


def _save_oriented(path: Path, a: np.ndarray, orientation: int, fmt: str = "PNG") -> None:
    """Store ``a`` so that a viewer applying ``orientation`` shows ``a``."""
    inverse = {  # the transposition that the viewer undoes
        1: None,
        2: Image.Transpose.FLIP_LEFT_RIGHT,
        3: Image.Transpose.ROTATE_180,
        4: Image.Transpose.FLIP_TOP_BOTTOM,
        5: Image.Transpose.TRANSPOSE,
        6: Image.Transpose.ROTATE_90,  # stored rotated 90 ccw, shown rotated 90 cw (ROTATE_270)
        7: Image.Transpose.TRANSVERSE,
        8: Image.Transpose.ROTATE_270,
    }[orientation]
    im = Image.fromarray(a)
    if inverse is not None:
        im = im.transpose(inverse)
    exif = Image.Exif()
    exif[0x0112] = orientation
    im.save(path, fmt, exif=exif)


@pytest.mark.parametrize("orientation", [1, 2, 3, 4, 5, 6, 7, 8])
def test_exif_orientation(tmp_path: Path, orientation: int) -> None:
    a = _quadrants(60, 40)
    f = tmp_path / f"o{orientation}.png"
    _save_oriented(f, a, orientation)
    with Image.open(f) as im:
        stored = im.size
        assert im.getexif().get(0x0112) == orientation
    assert stored == ((40, 60) if orientation >= 5 else (60, 40))
    ph = read_photo(f)
    assert ph.rgb.shape == (40, 60, 3) and ph.original_size == (60, 40)
    np.testing.assert_array_equal(ph.rgb, a)
    with Image.open(f) as im:  # Pillow's own reading of the tag agrees
        np.testing.assert_array_equal(np.asarray(ImageOps.exif_transpose(im).convert("RGB")), a)


def test_exif_orientation_jpeg_with_downscale(tmp_path: Path) -> None:
    a = np.kron(_quadrants(6, 4), np.ones((100, 100, 1), np.uint8))  # 600 x 400
    for orientation in (3, 6, 8):
        f = tmp_path / f"o{orientation}.jpg"
        _save_oriented(f, a, orientation, "JPEG")
        ph = read_photo(f, max_side=150)
        assert ph.rgb.shape == (100, 150, 3), orientation
        assert ph.original_size == (600, 400) and ph.scale == pytest.approx(0.25)
        assert _near(ph.rgb[10, 10], (255, 0, 0)) and _near(ph.rgb[10, 140], (0, 255, 0))
        assert _near(ph.rgb[90, 10], (0, 0, 255)) and _near(ph.rgb[90, 140], (255, 255, 255))


def _exif_with_focal(f35: float | None = None, f_mm: float | None = None, res: float | None = None,
                     unit: int | None = None, dims: tuple[int, int] | None = None) -> Image.Exif:
    exif = Image.Exif()
    sub = exif.get_ifd(0x8769)
    if f35 is not None:
        sub[0xA405] = int(f35)
    if f_mm is not None:
        sub[0x920A] = f_mm
    if res is not None:
        sub[0xA20E] = res
        sub[0xA20F] = res
    if unit is not None:
        sub[0xA210] = unit
    if dims is not None:
        sub[0xA002], sub[0xA003] = dims
    return exif


def test_focal_from_35mm_equivalent(tmp_path: Path) -> None:
    f = tmp_path / "f35.jpg"
    Image.new("RGB", (400, 300), (90, 90, 90)).save(f, exif=_exif_with_focal(f35=28))
    ph = read_photo(f)
    expected = 28 * 500 / math.hypot(36, 24)  # the diagonal of 400 x 300 is 500
    assert ph.focal_px == pytest.approx(expected, rel=1e-6)
    ph2 = read_photo(f, max_side=200)
    assert ph2.scale == 0.5 and ph2.focal_px == pytest.approx(expected / 2, rel=1e-6)
    K = ph2.K()
    assert K is not None and K[0, 0] == pytest.approx(expected / 2) and K[0, 2] == 100 and K[1, 2] == 75


def test_focal_from_focal_plane_resolution() -> None:
    # 4.0 mm lens, 1000 pixels per cm on the sensor -> 400 px at the camera's 4000 x 3000
    exif = _exif_with_focal(f_mm=4.0, res=1000.0, unit=3, dims=(4000, 3000))
    # the field of view of 4000 px at f = 400 px is implausibly wide (157 degrees): None
    assert focal_px_from_exif(exif, (4000, 3000)) is None
    exif = _exif_with_focal(f_mm=4.0, res=10000.0, unit=3, dims=(4000, 3000))
    assert focal_px_from_exif(exif, (4000, 3000)) == pytest.approx(4000.0)
    assert focal_px_from_exif(exif, (1000, 750)) == pytest.approx(1000.0)  # resized after the camera
    exif = _exif_with_focal(f_mm=50.0, res=100.0, unit=2)  # inches
    assert focal_px_from_exif(exif, (300, 200)) == pytest.approx(50 * 100 / 25.4)
    # 35 mm equivalent preferred over the focal plane
    exif = _exif_with_focal(f35=50, f_mm=4.0, res=10000.0, unit=3)
    assert focal_px_from_exif(exif, (3000, 2000)) == pytest.approx(50 * math.hypot(3000, 2000) / math.hypot(36, 24))


def test_focal_unknown_or_implausible(tmp_path: Path) -> None:
    assert focal_px_from_exif(Image.Exif(), (100, 100)) is None
    assert focal_px_from_exif(_exif_with_focal(f35=0), (100, 100)) is None
    assert focal_px_from_exif(_exif_with_focal(f35=5000), (100, 100)) is None  # 2 degrees: too long
    assert focal_px_from_exif(_exif_with_focal(f_mm=4.0), (100, 100)) is None  # no sensor size
    f = tmp_path / "f.png"
    Image.new("RGB", (40, 30)).save(f, exif=_exif_with_focal(f35=1))
    assert read_photo(f).focal_px is None


# ---------------------------------------------------------------------------------------------
# size limits and memory


def _png_header_only(path: Path, w: int, h: int) -> None:
    """A tiny PNG whose header claims w x h 8-bit grey pixels (only the header is ever read)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64))
                     + chunk(b"IEND", b""))


def test_pixel_limit(tmp_path: Path) -> None:
    f = tmp_path / "huge.png"
    _png_header_only(f, 20000, 20000)  # 400 MP
    _one_line_error(f, "MP|decompression bomb")
    g = tmp_path / "small.png"
    Image.new("RGB", (100, 100)).save(g)
    _one_line_error(g, "more than the limit", max_pixels=5000)


def test_downscale_png_and_none(tmp_path: Path) -> None:
    f = tmp_path / "big.png"
    Image.fromarray(np.kron(_quadrants(6, 4), np.ones((50, 50, 1), np.uint8))).save(f)  # 300 x 200
    ph = read_photo(f, max_side=100)
    assert ph.rgb.shape == (67, 100, 3) and ph.scale == pytest.approx(1 / 3)
    assert ph.original_size == (300, 200)
    assert _near(ph.rgb[5, 5], (255, 0, 0), 5) and _near(ph.rgb[60, 95], (255, 255, 255), 5)
    full = read_photo(f, max_side=None)
    assert full.rgb.shape == (200, 300, 3) and full.scale == 1.0
    assert read_photo(f, max_side=1000).rgb.shape == (200, 300, 3)  # never upscaled
    with pytest.raises(ValueError):
        read_photo(f, max_side=0)


_MEMORY_SCRIPT = textwrap.dedent(
    """
    import json, resource, sys
    from PIL import Image
    from everybody.data.photo import read_photo
    def peak():
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
    path = sys.argv[1]
    with Image.open(path) as im:  # warm up the JPEG decoder
        im.draft("RGB", (8, 8)); im.load()
    out = []
    for max_side in (1000, 2048):  # the smaller first: ru_maxrss is a high-water mark
        before = peak()
        ph = read_photo(path, max_side=max_side)
        out.append({"growth": peak() - before, "shape": list(ph.rgb.shape), "scale": ph.scale,
                    "corner": ph.rgb[5, 5].tolist(), "far": ph.rgb[-5, -5].tolist()})
        del ph
    print(json.dumps(out))
    """
)


def test_huge_jpeg_decoded_with_bounded_memory(tmp_path: Path) -> None:
    f = tmp_path / "huge.jpg"
    im = Image.new("RGB", (8000, 8000), (20, 40, 200))
    im.paste((250, 250, 10), (4000, 4000, 8000, 8000))
    im.save(f, "JPEG", quality=70)
    del im
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", _MEMORY_SCRIPT, str(f)], capture_output=True,
                         text=True, env=env, timeout=120, check=True)
    small, default = json.loads(out.stdout.strip().splitlines()[-1])
    full = 8000 * 8000 * 3  # one full-size RGB copy; decoding in full costs ~3x that
    for res, side in ((small, 1000), (default, 2048)):
        assert res["shape"] == [side, side, 3] and res["scale"] == pytest.approx(side / 8000)
        assert _near(np.array(res["corner"]), (20, 40, 200), 20)
        assert _near(np.array(res["far"]), (250, 250, 10), 20)
    assert small["growth"] < 0.1 * full, small  # decoded at 1000 x 1000 (draft 1/8)
    assert default["growth"] < 0.75 * full, default  # decoded at 4000 x 4000 (draft 1/2), resampled


# ---------------------------------------------------------------------------------------------
# listing and stems


def _touch_photo(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"x")
    return path


def test_list_photos(tmp_path: Path) -> None:
    d = tmp_path / "photos"
    for rel in ["b.JPG", "a.png", "sub/c.jpeg", "sub/deeper/d.TIFF", "z.webp", "m.bmp", "t.tif",
                ".hidden.jpg", ".cache/e.jpg", "notes.txt", "x.json", "sub/y.gif"]:
        _touch_photo(d / rel)
    got = list_photos([d])
    rel = [p.relative_to(d).as_posix() for p in got]
    assert rel == ["a.png", "b.JPG", "m.bmp", "sub/c.jpeg", "sub/deeper/d.TIFF", "t.tif", "z.webp"]
    single = _touch_photo(tmp_path / "single.jpg")
    got2 = list_photos([single, d, d / "a.png", single])  # duplicates dropped, first place kept
    assert got2[0] == single and len(got2) == 8
    assert list_photos(str(single)) == [single]
    assert list_photos([_mk(tmp_path / "empty")]) == []
    with pytest.raises(PhotoNotFound, match="missing"):
        list_photos([d, tmp_path / "missing"])
    with pytest.raises(PhotoError, match="not a photo file name"):
        list_photos([d / "notes.txt"])


def _mk(d: Path) -> Path:
    d.mkdir()
    return d


def test_collect_photos_unique_stems(tmp_path: Path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    for f in ["IMG_1.jpg", "IMG_1.png", "sub/IMG_1.jpg", "my photo.jpg"]:
        _touch_photo(a / f)
    _touch_photo(b / "IMG_1.jpg")
    pairs = collect_photos([a, b])
    stems = [s for _, s in pairs]
    assert len(set(stems)) == len(stems) == 5
    by = {p.relative_to(tmp_path).as_posix(): s for p, s in pairs}
    assert by["a/IMG_1.jpg"] == "IMG_1" and by["a/IMG_1.png"] == "IMG_1_png"
    assert by["a/sub/IMG_1.jpg"] == "sub/IMG_1" and by["b/IMG_1.jpg"] == "IMG_1_jpg"
    assert by["a/my photo.jpg"].startswith("my_photo-")
    assert collect_photos([a, b]) == pairs  # stable


def test_photo_stem(tmp_path: Path) -> None:
    r = tmp_path
    assert photo_stem(r / "sub" / "IMG_1.jpg", r) == "sub/IMG_1"
    assert photo_stem(r / "IMG_1.jpeg", r) == "IMG_1"
    assert photo_stem(r / "a.b.c.png", r) == "a.b.c"
    s1, s2 = photo_stem(r / "a b.jpg", r), photo_stem(r / "a_b.jpg", r)
    assert s2 == "a_b" and s1 != s2 and s1.startswith("a_b-") and len(s1) == len("a_b-") + 8
    assert photo_stem(r / "a b.jpg", r) == s1  # deterministic
    s3 = photo_stem(r / "été" / "x?y*.jpg", str(r))
    assert all(c.isalnum() or c in "._-/" for c in s3) and s3.count("/") == 1
    assert photo_stem(r / "-rf.jpg", r).startswith("_rf")
    long = photo_stem(r / ("x" * 300 + ".jpg"), r)
    assert len(long) < 140
    with pytest.raises(ValueError):
        photo_stem(tmp_path.parent / "elsewhere.jpg", tmp_path)
