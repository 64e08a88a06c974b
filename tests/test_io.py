"""Tests for difflight._io: round trips, sRGB decoding, channel handling and every error path."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
from PIL import Image

from difflight import _io
from difflight._io import (
    ImageError,
    linear_to_srgb,
    read_image,
    read_image_with_info,
    srgb_to_linear,
    write_image,
)


def _linear_image(h: int = 37, w: int = 53, seed: int = 0) -> np.ndarray:
    """Smooth gradients plus noise, linear, mostly in [0, 1] with a few values outside."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    base = np.stack([x, y, (x + y) / 2], axis=-1) ** 2.2
    return (base + 0.05 * rng.standard_normal((h, w, 3))).astype(np.float32)


def _srgb_codes(h: int = 20, w: int = 30, c: int = 3, top: int = 255, seed: int = 1) -> np.ndarray:
    dtype = np.uint8 if top == 255 else np.uint16
    return np.random.default_rng(seed).integers(0, top + 1, (h, w, c)).astype(dtype)


def _error(match_name: str | Path, fn, *args, **kwargs) -> str:
    with pytest.raises(ImageError) as info:
        fn(*args, **kwargs)
    message = str(info.value)
    assert Path(match_name).name in message
    assert "\n" not in message
    return message


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


# --- sRGB curve -------------------------------------------------------------------------------


def test_srgb_decode_known_values() -> None:
    out = srgb_to_linear(np.array([0.0, 1.0, 0.5, 0.04045]))
    assert out[0] == 0.0
    assert out[1] == pytest.approx(1.0, abs=1e-12)
    assert out[2] == pytest.approx(0.2140, abs=1e-4)
    assert out[3] == pytest.approx(0.04045 / 12.92, rel=1e-6)


def test_srgb_curves_match_colour_science() -> None:
    """Our two-line sRGB curves against colour-science's, over and beyond [0, 1]."""
    colour = pytest.importorskip("colour")
    x = np.linspace(-0.5, 2.0, 20001)
    np.testing.assert_allclose(linear_to_srgb(x), colour.cctf_encoding(x, function="sRGB"),
                               rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(srgb_to_linear(x), colour.cctf_decoding(x, function="sRGB"),
                               rtol=1e-12, atol=1e-12)


def test_srgb_encode_inverts_decode_and_keeps_dtype() -> None:
    x = np.linspace(0.0, 1.0, 1001)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(x)), x, atol=1e-12)
    assert srgb_to_linear(np.float32([0.5])).dtype == np.float32
    assert linear_to_srgb(np.float32([0.5])).dtype == np.float32
    assert linear_to_srgb(0.0031308) == pytest.approx(0.0031308 * 12.92, rel=1e-6)


# --- round trips ------------------------------------------------------------------------------


def test_exr_float32_round_trip_exact(tmp_path: Path) -> None:
    img = _linear_image() * np.float32(1000.0)  # radiance well beyond 1, and negative noise
    path = tmp_path / "render.exr"
    write_image(path, img)
    out, info = read_image_with_info(path)
    assert out.dtype == np.float32 and out.shape == img.shape
    np.testing.assert_array_equal(out, img)
    assert info == _io.ImageInfo(str(path), "exr", 32, "linear", None)


def test_exr_half_within_half_precision(tmp_path: Path) -> None:
    img = _linear_image() * np.float32(100.0)
    path = tmp_path / "render.exr"
    write_image(path, img, bit_depth=16)
    out, info = read_image_with_info(path)
    assert info.bit_depth == 16 and out.dtype == np.float32
    np.testing.assert_array_equal(out, img.astype(np.float16).astype(np.float32))
    np.testing.assert_allclose(out, img, rtol=2.0**-11, atol=2.0**-24)


def test_exr_grey_and_interleaved_channels(tmp_path: Path) -> None:
    y = np.ascontiguousarray(_linear_image()[..., 0])  # OpenEXR ignores strides: copy first
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Y": y}).write(str(tmp_path / "grey.exr"))
    np.testing.assert_array_equal(read_image(tmp_path / "grey.exr"), np.stack([y] * 3, -1))
    rgba = np.concatenate([_linear_image(), np.ones_like(_linear_image()[..., :1])], -1)
    OpenEXR.File(header, {"RGBA": rgba}).write(str(tmp_path / "rgba.exr"))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.exr"), rgba[..., :3])


def test_png8_round_trip_within_half_a_code(tmp_path: Path) -> None:
    img = _linear_image()
    path = tmp_path / "target.png"
    write_image(path, img)
    out, info = read_image_with_info(path)
    assert info == _io.ImageInfo(str(path), "png", 8, "srgb", 1.0)
    assert out.dtype == np.float32 and out.shape == img.shape
    expected = np.clip(linear_to_srgb(img), 0.0, 1.0)
    assert np.abs(linear_to_srgb(out) - expected).max() <= 0.5 / 255 + 1e-6
    assert out.min() >= 0.0 and out.max() <= 1.0  # clipped on write


def test_png16_round_trip_within_half_a_code(tmp_path: Path) -> None:
    img = _linear_image(300, 211)  # more than one 256-row filter block
    path = tmp_path / "target.PNG"
    write_image(path, img, bit_depth=16)
    out, info = read_image_with_info(path)
    assert info.bit_depth == 16 and info.format == "png"
    expected = np.clip(linear_to_srgb(img), 0.0, 1.0)
    assert np.abs(linear_to_srgb(out) - expected).max() <= 0.5 / 65535 + 1e-6


def test_png16_file_is_standard(tmp_path: Path) -> None:
    """Pillow reads our 16-bit PNG (checking CRCs) and its 8-bit view is the high byte."""
    codes = _srgb_codes(70, 90, top=65535)
    (tmp_path / "a.png").write_bytes(_io._png16_bytes(codes))
    with Image.open(tmp_path / "a.png") as im:
        assert im.mode == "RGB" and im.size == (90, 70)
        np.testing.assert_array_equal(np.asarray(im), (codes >> 8).astype(np.uint8))
    expected = srgb_to_linear(codes.astype(np.float32) / np.float32(65535))
    np.testing.assert_array_equal(read_image(tmp_path / "a.png"), expected)


def test_png16_rgba_alpha_dropped_and_grey16_broadcast(tmp_path: Path) -> None:
    codes = _srgb_codes(c=4, top=65535)
    (tmp_path / "rgba16.png").write_bytes(_io._png16_bytes(codes))
    expected = srgb_to_linear(codes[..., :3].astype(np.float32) / np.float32(65535))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba16.png"), expected)
    (tmp_path / "grey16.png").write_bytes(_io._png16_bytes(codes[..., :1]))
    out, info = read_image_with_info(tmp_path / "grey16.png")
    assert info.bit_depth == 16
    np.testing.assert_array_equal(out, np.repeat(expected[..., :1], 3, axis=-1))


def test_jpeg_round_trip_approximate(tmp_path: Path) -> None:
    y, x = np.mgrid[0:64, 0:96] / np.array([64, 96])[:, None, None]
    img = (np.stack([x, y, (x + y) / 2], axis=-1) ** 2.2).astype(np.float32)  # smooth, no noise
    for name in ("photo.jpg", "photo.JPEG"):
        write_image(tmp_path / name, img)
        out, info = read_image_with_info(tmp_path / name)
        assert info == _io.ImageInfo(str(tmp_path / name), "jpeg", 8, "srgb", 1.0)
        err = np.abs(linear_to_srgb(out) - linear_to_srgb(img))
        assert err.mean() < 0.005 and err.max() < 0.03


def test_write_accepts_jax_arrays(tmp_path: Path) -> None:
    jnp = pytest.importorskip("jax.numpy")
    img = _linear_image()
    write_image(tmp_path / "j.exr", jnp.asarray(img))
    np.testing.assert_array_equal(read_image(tmp_path / "j.exr"), img)


# --- channels and content sniffing ------------------------------------------------------------


def test_grey_png_broadcast(tmp_path: Path) -> None:
    codes = _srgb_codes(c=1)[..., 0]
    Image.fromarray(codes).save(tmp_path / "grey.png")
    out = read_image(tmp_path / "grey.png")
    assert out.shape == (*codes.shape, 3)
    expected = srgb_to_linear(codes.astype(np.float32) / np.float32(255))
    for c in range(3):
        np.testing.assert_array_equal(out[..., c], expected)


def test_rgba_png_alpha_dropped(tmp_path: Path) -> None:
    codes = _srgb_codes(c=4)
    Image.fromarray(codes).save(tmp_path / "rgba.png")
    expected = srgb_to_linear(codes[..., :3].astype(np.float32) / np.float32(255))
    np.testing.assert_array_equal(read_image(tmp_path / "rgba.png"), expected)


def test_content_decides_decoder(tmp_path: Path) -> None:
    Image.fromarray(_srgb_codes()).save(tmp_path / "really_a_jpeg.png", format="JPEG")
    out, info = read_image_with_info(tmp_path / "really_a_jpeg.png")
    assert info.format == "jpeg" and out.shape == (20, 30, 3)


# --- read errors ------------------------------------------------------------------------------


def test_missing_file(tmp_path: Path) -> None:
    assert "file not found" in _error("nope.png", read_image, tmp_path / "nope.png")


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "empty.png").write_bytes(b"")
    assert "file is empty" in _error("empty.png", read_image, tmp_path / "empty.png")


def test_folder_instead_of_file(tmp_path: Path) -> None:
    (tmp_path / "dir.exr").mkdir()
    assert "folder" in _error("dir.exr", read_image, tmp_path / "dir.exr")


@pytest.mark.parametrize("name", ["cut.png", "cut.jpg", "cut.exr", "cut16.png"])
def test_truncated_files(tmp_path: Path, name: str) -> None:
    full = tmp_path / ("full" + Path(name).suffix)
    if name == "cut16.png":
        full.write_bytes(_io._png16_bytes(_srgb_codes(top=65535)))
    else:
        write_image(full, _linear_image())
    data = full.read_bytes()
    (tmp_path / name).write_bytes(data[: len(data) // 2])
    assert "cannot read image" in _error(name, read_image, tmp_path / name)


def test_text_file_named_png(tmp_path: Path) -> None:
    (tmp_path / "notes.png").write_text("these are not pixels\n")
    message = _error("notes.png", read_image, tmp_path / "notes.png")
    expected = "cannot read image (not a PNG/JPEG/EXR or truncated)"
    assert message == f"{tmp_path / 'notes.png'}: {expected}"


def test_unknown_extension(tmp_path: Path) -> None:
    (tmp_path / "scan.tiff").write_bytes(b"II*\x00")
    assert "unsupported image type" in _error("scan.tiff", read_image, tmp_path / "scan.tiff")
    _error("noext", read_image, tmp_path / "noext")
    _error("out.bmp", write_image, tmp_path / "out.bmp", _linear_image())
    assert not (tmp_path / "out.bmp").exists()


def test_exr_with_nan(tmp_path: Path) -> None:
    img = _linear_image()
    img[0, 0, 0] = np.nan
    img[3, 4, :] = np.inf
    img[5, 6, 2] = -np.inf
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    path = tmp_path / "x.exr"
    OpenEXR.File(header, {k: img[..., i].copy() for i, k in enumerate("RGB")}).write(str(path))
    assert _error("x.exr", read_image, path) == f"{path}: 3 pixels are NaN or infinite"
    out = read_image(path, allow_nonfinite=True)
    assert np.isnan(out[0, 0, 0]) and np.isinf(out[3, 4]).all()


def test_exr_without_colour_channels(tmp_path: Path) -> None:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    OpenEXR.File(header, {"Z": _linear_image()[..., 0]}).write(str(tmp_path / "depth.exr"))
    assert "found Z" in _error("depth.exr", read_image, tmp_path / "depth.exr")


@pytest.mark.parametrize("bits", [8, 16])
def test_grey_alpha_png_is_a_channel_error(tmp_path: Path, bits: int) -> None:
    path = tmp_path / "x.png"
    if bits == 8:
        Image.fromarray(_srgb_codes(c=2), mode=None).save(path)
    else:
        path.write_bytes(_io._png16_bytes(_srgb_codes(c=2, top=65535)))
    message = _error("x.png", read_image, path)
    assert message == f"{path}: expected 3 colour channels (RGB), got 2 (grey+alpha)"


def test_read_does_not_modify_file(tmp_path: Path) -> None:
    for name, depth in [("a.exr", 16), ("a.png", 16), ("b.png", 8), ("a.jpg", 8)]:
        path = tmp_path / name
        write_image(path, _linear_image(), bit_depth=depth)
        os.utime(path, ns=(1_000_000_000, 2_000_000_000))
        before = (path.read_bytes(), path.stat().st_mtime_ns, path.stat().st_mode)
        read_image(path)
        read_image_with_info(path)
        assert (path.read_bytes(), path.stat().st_mtime_ns, path.stat().st_mode) == before


# --- write errors and atomicity ---------------------------------------------------------------


@pytest.mark.parametrize("shape", [(10, 10), (10, 10, 4), (10, 10, 1), (0, 5, 3), (2, 10, 10, 3)])
def test_write_wrong_shape(tmp_path: Path, shape: tuple[int, ...]) -> None:
    message = _error("bad.png", write_image, tmp_path / "bad.png", np.zeros(shape))
    assert str(shape) in message
    assert list(tmp_path.iterdir()) == []


def test_write_nonfinite_and_bad_bit_depth(tmp_path: Path) -> None:
    img = _linear_image()
    img[1, 2, 0] = np.nan
    assert "1 pixel is NaN" in _error("n.exr", write_image, tmp_path / "n.exr", img)
    _error("d.jpg", write_image, tmp_path / "d.jpg", _linear_image(), bit_depth=16)
    _error("d.png", write_image, tmp_path / "d.png", _linear_image(), bit_depth=32)
    _error("d.exr", write_image, tmp_path / "d.exr", _linear_image(), bit_depth=8)
    too_bright = np.full((2, 2, 3), 1e5, np.float32)
    message = _error("h.exr", write_image, tmp_path / "h.exr", too_bright, bit_depth=16)
    assert "half-float range" in message
    assert list(tmp_path.iterdir()) == []


def test_write_into_missing_folder(tmp_path: Path) -> None:
    target = tmp_path / "no_such_dir" / "out.png"
    message = _error("out.png", write_image, target, _linear_image())
    assert message.startswith(f"{tmp_path / 'no_such_dir'}: output folder does not exist")


def test_overwrite_false_on_existing_file(tmp_path: Path) -> None:
    target = tmp_path / "out.exr"
    write_image(target, _linear_image())
    before = _snapshot(tmp_path)
    message = _error("out.exr", write_image, target, _linear_image() * 2, overwrite=False)
    assert "exists; pass --force to overwrite" in message
    assert _snapshot(tmp_path) == before
    write_image(target, _linear_image() * 2)  # overwrite=True is the default
    np.testing.assert_array_equal(read_image(target), _linear_image() * 2)


def test_failed_write_leaves_no_temp_file_and_keeps_target(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "out.png"
    write_image(target, _linear_image())
    before = _snapshot(tmp_path)

    def broken_fsync(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(_io.os, "fsync", broken_fsync)
    message = _error("out.png", write_image, target, _linear_image() * 0.5)
    assert "No space left on device" in message
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.png"]


def test_failed_replace_onto_folder_leaves_no_temp_file(tmp_path: Path) -> None:
    (tmp_path / "taken.exr").mkdir()
    assert "cannot write" in _error("taken.exr", write_image, tmp_path / "taken.exr",
                                    _linear_image())  # fmt: skip
    assert [p.name for p in tmp_path.iterdir()] == ["taken.exr"]
    assert (tmp_path / "taken.exr").is_dir()


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root ignores permissions")
def test_write_into_read_only_folder(tmp_path: Path) -> None:
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        message = _error("out.png", write_image, folder / "out.png", _linear_image())
        assert "Permission denied" in message
    finally:
        folder.chmod(0o755)


@pytest.mark.skipif(os.name != "posix", reason="POSIX permissions")
def test_new_file_gets_normal_permissions(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        write_image(tmp_path / "new.png", _linear_image())
    finally:
        os.umask(umask)
    assert (tmp_path / "new.png").stat().st_mode & 0o777 == 0o644
    (tmp_path / "new.png").chmod(0o600)
    write_image(tmp_path / "new.png", _linear_image())  # replacing keeps the old mode
    assert (tmp_path / "new.png").stat().st_mode & 0o777 == 0o600


def test_one_bit_png(tmp_path: Path) -> None:
    mask = _srgb_codes(c=1)[..., 0] > 127
    Image.fromarray(mask).save(tmp_path / "mask.png")
    out, info = read_image_with_info(tmp_path / "mask.png")
    assert info.bit_depth == 1  # the file's own depth; the fitter refuses it for targets
    np.testing.assert_array_equal(out, np.repeat(mask[..., None], 3, -1).astype(np.float32))


def test_image_metrics_delta_e_matches_colour_science() -> None:
    """Mean CIEDE2000 of image_metrics (scikit-image) against colour-science's chain."""
    colour = pytest.importorskip("colour")
    from difflight._diagnostics import image_metrics

    rng = np.random.default_rng(3)
    a = rng.random((24, 20, 3))
    b = np.clip(a + rng.normal(0.0, 0.05, a.shape), 0.0, 1.0)
    m = rng.random((24, 20)) > 0.3
    sa, sb = linear_to_srgb(a)[m], linear_to_srgb(b)[m]
    lab = [colour.XYZ_to_Lab(colour.sRGB_to_XYZ(x, apply_cctf_decoding=True)) for x in (sb, sa)]
    ref = float(np.mean(colour.delta_E(lab[0], lab[1], method="CIE 2000")))
    assert image_metrics(b, a, m).delta_e2000 == pytest.approx(ref, rel=1e-3)


def _png_with(path, codes, *, gamma=None, icc=None, srgb=False):
    import struct

    from PIL import Image, PngImagePlugin

    meta = PngImagePlugin.PngInfo()
    if gamma is not None:
        meta.add(b"gAMA", struct.pack(">I", round(gamma * 100000)))
    if srgb:
        meta.add(b"sRGB", b"\x00")
    kw = {"icc_profile": icc} if icc is not None else {}
    Image.fromarray(codes).save(path, pnginfo=meta, **kw)
    return str(path)


def test_png_transfer_curves_are_read_from_the_file(tmp_path):
    """gAMA 1.0 is linear data, 1/2.2 and sRGB chunks and sRGB ICC profiles are sRGB, another
    gAMA is its power law; an ICC profile of another space is refused, naming it."""
    from PIL import ImageCms

    from difflight._io import ImageError, read_image_with_info, srgb_to_linear

    codes = np.tile(np.arange(0, 256, 16, dtype=np.uint8)[None, :, None], (2, 1, 3))
    want_srgb = srgb_to_linear(codes / 255.0)
    cases = [({}, "srgb", want_srgb), ({"gamma": 1.0}, "linear", codes / 255.0),
             ({"gamma": 1 / 2.2}, "srgb", want_srgb), ({"gamma": 0.5}, "gamma 0.5",
                                                       (codes / 255.0) ** 2.0),
             ({"gamma": 1.0, "srgb": True}, "srgb", want_srgb)]
    srgb_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    cases.append(({"icc": srgb_icc}, "srgb", want_srgb))
    for i, (kw, encoding, want) in enumerate(cases):
        rgb, info = read_image_with_info(_png_with(tmp_path / f"c{i}.png", codes, **kw))
        assert info.encoding == encoding, kw
        np.testing.assert_allclose(rgb, want, atol=1e-6)
    lab_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("LAB")).tobytes()
    with pytest.raises(ImageError, match="embedded ICC profile .* is not sRGB"):
        read_image_with_info(_png_with(tmp_path / "lab.png", codes, icc=lab_icc))


def test_exr_display_window(tmp_path):
    """The image is the display window: cut from a larger data window; a display window the
    data does not cover is refused."""
    import OpenEXR

    from difflight._io import ImageError, read_image

    rgb = np.random.default_rng(0).random((8, 12, 3)).astype(np.float32)

    def write(name, data_win, display_win):
        header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage,
                  "dataWindow": data_win, "displayWindow": display_win}
        with OpenEXR.File(header, {"RGB": rgb}) as f:
            f.write(str(tmp_path / name))
        return str(tmp_path / name)

    got = read_image(write("over.exr", ((-2, -1), (9, 6)), ((0, 0), (5, 3))))
    np.testing.assert_array_equal(got, rgb[1:5, 2:8])
    with pytest.raises(ImageError, match=r"data window \(2,1\)-\(13,8\) does not cover"):
        read_image(write("part.exr", ((2, 1), (13, 8)), ((0, 0), (13, 8))))
