"""Tests for difflight._io: round trips, sRGB decoding, channel handling and every error path."""

from __future__ import annotations

import os
from pathlib import Path

import colour_files as cf
import numpy as np
import OpenEXR
import pytest
from PIL import Image

from difflight import _colour, _io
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
    from difflight._metrics import image_metrics

    rng = np.random.default_rng(3)
    a = rng.random((24, 20, 3))
    b = np.clip(a + rng.normal(0.0, 0.05, a.shape), 0.0, 1.0)
    m = rng.random((24, 20)) > 0.3
    sa, sb = linear_to_srgb(a)[m], linear_to_srgb(b)[m]
    lab = [colour.XYZ_to_Lab(colour.sRGB_to_XYZ(x, apply_cctf_decoding=True)) for x in (sb, sa)]
    ref = float(np.mean(colour.delta_E(lab[0], lab[1], method="CIE 2000")))
    assert image_metrics(b, a, m).delta_e2000 == pytest.approx(ref, rel=1e-3)


def _skimage_metrics(fit, target, mask):
    """The float64 reference: scikit-image's SSIM and sRGB -> CIELAB -> CIEDE2000."""
    from skimage.color import deltaE_ciede2000, rgb2lab
    from skimage.metrics import structural_similarity

    a = linear_to_srgb(np.clip(fit, 0.0, 1.0))
    b = linear_to_srgb(np.clip(target, 0.0, 1.0))
    win = min(7, *[d if d % 2 else d - 1 for d in a.shape[:2]])
    ssim = structural_similarity(a, b, data_range=1.0, channel_axis=-1, win_size=win)
    de = deltaE_ciede2000(rgb2lab(a[mask]), rgb2lab(b[mask]))
    diff = (fit - target)[mask]
    return ssim, float(np.mean(de)), float(np.sqrt(np.mean(diff**2))), float(np.max(target[mask]))


@pytest.mark.parametrize("shape", [(24, 20), (5, 9), (40, 33)])
def test_image_metrics_program_matches_scikit_image(shape) -> None:
    """The compiled metrics against scikit-image in float64: values beyond [0, 1] (clipped),
    dark and grey pixels (hue undefined: chroma 0), hue wrapping, odd and tiny windows."""
    from difflight._metrics import image_metrics

    rng = np.random.default_rng(len(shape) + shape[0])
    target = rng.random(shape + (3,)) ** 2
    target[0, :3] = 0.0
    target[1, :3] = 0.3  # grey
    fit = target * rng.uniform(0.8, 1.25, target.shape) + rng.normal(0, 0.03, target.shape)
    fit[1, 1] = (0.3, 0.3, 0.3)  # both grey: CC = 0
    fit[2, :2] = (1.4, -0.1, 0.5)  # clipped
    mask = rng.random(shape) > 0.25
    ssim, de, rmse, peak = _skimage_metrics(fit, target, mask)
    for compiled, rel in ((True, 1e-10), (False, 1e-5)):  # the host path works in float32
        got = image_metrics(fit, target, mask, compiled=compiled)
        assert got.ssim == pytest.approx(ssim, rel=rel, abs=rel)
        assert got.delta_e2000 == pytest.approx(de, rel=rel)
        assert got.rmse == pytest.approx(rmse, rel=rel)
        assert got.psnr == pytest.approx(20 * np.log10(peak / rmse), rel=rel)
        none = image_metrics(fit, target, np.zeros(shape, bool), compiled=compiled)
        assert np.isnan(none.rmse) and np.isnan(none.delta_e2000)
        same = image_metrics(target, target, mask, compiled=compiled)
        assert same.ssim == pytest.approx(1.0) and same.delta_e2000 == 0
        assert same.psnr == np.inf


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
    gAMA is its power law; an ICC profile of Lab data is refused, naming it."""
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
    with pytest.raises(ImageError, match="embedded ICC profile 'Lab identity built-in' is "
                       "for Lab data, not RGB; .* --colourspace"):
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


# --- orientation (issue 15) -------------------------------------------------------------------


@pytest.mark.parametrize("orientation", range(1, 9))
def test_exif_orientation_png_and_jpeg(tmp_path: Path, orientation: int) -> None:
    """Stored turned or mirrored with an EXIF Orientation tag, as phones write them: read
    upright (the PNG equals the upright image; the JPEG equals Pillow's exif_transpose of its
    stored pixels), the tag recorded."""
    from PIL import ImageOps

    up = Image.fromarray(_srgb_codes(12, 20))  # not square: a quarter turn shows
    stored = cf.stored_for(up, orientation)
    stored.save(tmp_path / "s.png", exif=cf.exif_bytes(orientation))
    stored.save(tmp_path / "s.jpg", exif=cf.exif_bytes(orientation), quality=95)
    out, info = read_image_with_info(tmp_path / "s.png")
    assert out.shape == (12, 20, 3) and info.orientation == orientation
    np.testing.assert_array_equal(out, srgb_to_linear(np.asarray(up) / np.float32(255)))
    out, info = read_image_with_info(tmp_path / "s.jpg")
    assert out.shape == (12, 20, 3) and info.orientation == orientation
    with Image.open(tmp_path / "s.jpg") as im:
        want = np.asarray(ImageOps.exif_transpose(im))
    np.testing.assert_array_equal(out, srgb_to_linear(want / np.float32(255)))


@pytest.mark.parametrize("orientation", [3, 5, 6, 8])
def test_exif_orientation_png16_with_exif_after_the_image_data(tmp_path: Path,
                                                               orientation: int) -> None:
    """A 16-bit PNG (difflight's own decoder) whose eXIf chunk follows the image data."""
    up = _srgb_codes(12, 20, top=65535)
    stored = np.stack([np.asarray(cf.stored_for(Image.fromarray(up[..., c]), orientation))
                       for c in range(3)], -1)
    exif = cf.exif_bytes(orientation).removeprefix(b"Exif\0\0")  # eXIf holds bare TIFF
    png = cf.with_chunks(_io._png16_bytes(stored), [(b"eXIf", exif)], late=True)
    (tmp_path / "s.png").write_bytes(png)
    out, info = read_image_with_info(tmp_path / "s.png")
    assert info.orientation == orientation and info.bit_depth == 16
    np.testing.assert_array_equal(out, srgb_to_linear(up / np.float32(65535)))


def test_invalid_or_damaged_exif_is_ignored(tmp_path: Path) -> None:
    codes = _srgb_codes(12, 20)
    Image.fromarray(codes).save(tmp_path / "o9.jpg", exif=cf.exif_bytes(9))
    assert read_image_with_info(tmp_path / "o9.jpg")[1].orientation == 1
    png = cf.with_chunks((Image.fromarray(codes).save(tmp_path / "a.png"),
                          (tmp_path / "a.png").read_bytes())[1], [(b"eXIf", b"MM\0*junk")])
    (tmp_path / "bad.png").write_bytes(png)
    out, info = read_image_with_info(tmp_path / "bad.png")
    assert info.orientation == 1 and out.shape == (12, 20, 3)


# --- colour spaces (issue 15) -----------------------------------------------------------------

SPACES = ["Display P3", "Adobe RGB (1998)", "ProPhoto RGB", "ITU-R BT.2020"]


def _working():
    return cf.derived("sRGB")


def _reference(codes, space, top: int = 255) -> np.ndarray:
    """The independent route: colour-science decodes with the space's cctf and converts with
    a Bradford adaptation, in float64 (matrices derived from the chromaticities)."""
    colour = pytest.importorskip("colour")
    return colour.RGB_to_RGB(np.asarray(codes, np.float64) / top, cf.derived(space), _working(),
                             "Bradford", apply_cctf_decoding=True)


def _quantisation(codes, space, top: int = 255) -> np.ndarray:
    """How far from the truth half a code step can put each linear working-space channel."""
    colour = pytest.importorskip("colour")
    decode = colour.RGB_COLOURSPACES[space].cctf_decoding
    x, h = np.asarray(codes, np.float64) / top, 0.5 / top
    step = np.maximum(decode(np.minimum(x + h, 1.0)) - decode(x),
                      decode(x) - decode(np.maximum(x - h, 0.0)))
    m = np.abs(colour.matrix_RGB_to_RGB(cf.derived(space), _working(), "Bradford"))
    return step @ m.T + 1e-6


def _in_gamut(h: int = 24, w: int = 36, seed: int = 2) -> np.ndarray:
    """Linear sRGB, inside every space's gamut (sRGB is inside each of them)."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, (h, w, 3))


def test_srgb_colorants_match_colour_science() -> None:
    colour = pytest.importorskip("colour")
    s = colour.RGB_COLOURSPACES["sRGB"]
    np.testing.assert_allclose(_colour._SRGB_D50, cf.colorants_d50(s.primaries, s.whitepoint),
                               atol=2e-6)
    np.testing.assert_allclose(_colour._SRGB_D65, colour.normalised_primary_matrix(
        s.primaries, s.whitepoint), atol=2e-6)


@pytest.mark.parametrize("bits", [8, 16])
@pytest.mark.parametrize("space", SPACES)
def test_icc_png_reads_as_its_srgb_twin(tmp_path: Path, space: str, bits: int) -> None:
    """A PNG encoded in another space, with that space's ICC profile embedded, reads as
    colour-science converts its codes, and as the truth (its sRGB twin) within the
    quantisation of its codes."""
    top = 2**bits - 1
    linear = _in_gamut()
    codes = cf.encode_in(linear, space, bits)
    path = tmp_path / "p.png"
    if bits == 8:
        Image.fromarray(codes).save(path, icc_profile=cf.space_profile(space))
    else:  # iCCP in difflight's own 16-bit PNG
        path.write_bytes(cf.with_chunks(_io._png16_bytes(codes),
                                        [cf.iccp(cf.space_profile(space))]))
    out, info = read_image_with_info(path)
    assert (info.colourspace, info.colour_source) == (space, f"ICC profile {space!r}")
    assert out.dtype == np.float32 and out.shape == linear.shape
    np.testing.assert_allclose(out, _reference(codes, space, top), atol=3e-6)
    assert np.all(np.abs(out - linear) <= _quantisation(codes, space, top))
    write_image(tmp_path / "twin.png", linear, bit_depth=bits)
    twin = read_image(tmp_path / "twin.png")
    assert np.abs(out - twin).max() <= 2.5 * np.abs(twin - linear).max() + \
        _quantisation(codes, space, top).max()


@pytest.mark.parametrize("space", ["Display P3", "Adobe RGB (1998)"])
def test_icc_jpeg(tmp_path: Path, space: str) -> None:
    """A JPEG with a Display P3 (phones) or Adobe RGB (cameras) profile: its decoded codes
    converted as colour-science does, close to the sRGB truth."""
    y, x = np.mgrid[0:32, 0:48] / np.array([32, 48])[:, None, None]
    linear = np.stack([x, y, (x + y) / 2], axis=-1) ** 2.2
    Image.fromarray(cf.encode_in(linear, space)).save(
        tmp_path / "p.jpg", icc_profile=cf.space_profile(space), quality=95, subsampling=0)
    out, info = read_image_with_info(tmp_path / "p.jpg")
    assert info.colourspace == space and info.format == "jpeg"
    with Image.open(tmp_path / "p.jpg") as im:
        np.testing.assert_allclose(out, _reference(np.asarray(im), space), atol=3e-6)
    err = np.abs(linear_to_srgb(out) - linear_to_srgb(linear))
    assert err.mean() < 0.005 and np.abs(out - linear).max() < 0.04  # JPEG loses more


def test_icc_profile_curves() -> None:
    """A profile's tone curves: its space's, sRGB's (para or a table), linear or a pure gamma
    are read as such; any other curve is refused."""
    colour = pytest.importorskip("colour")
    p3 = colour.RGB_COLOURSPACES["Display P3"]

    def read(curve):
        return _colour.from_icc(cf.icc_profile("P3 test", p3.primaries, p3.whitepoint, curve))

    assert read(("para", *cf.SRGB_PARA)).encoding == "srgb"
    assert read(("table", _colour.srgb_to_linear, 1024)).encoding == "srgb"
    assert read(("gamma", 1.0)).encoding == "linear"
    assert read(("gamma", 2.4)).encoding == f"gamma {256 / 614:.6g}"  # u8.8: 614/256
    assert read(("gamma", 2.4)).space == "Display P3"
    with pytest.raises(_colour.ColourError, match="'P3 test' has a tone curve that is neither"):
        read(("table", lambda x: 0.5 * x + 0.5 * x**3, 256))


def test_unknown_or_damaged_icc_profile_is_refused_naming_it(tmp_path: Path) -> None:
    """Primaries of no known space (DCI-P3's white is not D65 either), or a damaged profile:
    one line naming the profile and suggesting --colourspace, never a guess."""
    colour = pytest.importorskip("colour")
    codes = _srgb_codes()
    dci = colour.RGB_COLOURSPACES["DCI-P3"]
    for name, icc in [("Mystery RGB", cf.icc_profile("Mystery RGB", ((0.70, 0.29), (0.25, 0.70),
                                                                    (0.12, 0.08)),
                                                     (0.3127, 0.329))),
                      ("DCI-P3", cf.icc_profile("DCI-P3", dci.primaries, dci.whitepoint))]:
        for ext in ("png", "jpg"):
            Image.fromarray(codes).save(tmp_path / f"m.{ext}", icc_profile=icc)
            message = _error(f"m.{ext}", read_image, tmp_path / f"m.{ext}")
            assert f"embedded ICC profile {name!r} matches none of the colour spaces" in message
            assert "--colourspace" in message
    Image.fromarray(codes).save(tmp_path / "d.png", icc_profile=b"not a profile" * 20)
    assert "unreadable" in _error("d.png", read_image, tmp_path / "d.png")


def test_grey_icc_profile(tmp_path: Path) -> None:
    codes = _srgb_codes(c=1)[..., 0]
    Image.fromarray(codes).save(tmp_path / "g.png", icc_profile=cf.icc_profile(
        "Grey Gamma 2.2", curve=("gamma", 2.2)))
    out, info = read_image_with_info(tmp_path / "g.png")
    assert info.colourspace == "grey" and info.encoding == "gamma 0.454707"
    np.testing.assert_allclose(out[..., 1], (codes / 255.0) ** (563 / 256), atol=2e-6)


def _chrm(white, primaries) -> tuple[bytes, bytes]:
    import struct

    values = [*white, *np.ravel(primaries)]
    return b"cHRM", struct.pack(">8I", *(round(v * 100000) for v in values))


def _gama(gamma: float) -> tuple[bytes, bytes]:
    import struct

    return b"gAMA", struct.pack(">I", round(gamma * 100000))


def _tagged_png(path: Path, codes: np.ndarray, chunks) -> Path:
    Image.fromarray(codes).save(path)
    path.write_bytes(cf.with_chunks(path.read_bytes(), chunks))
    return path


def test_png_chrm_and_gama(tmp_path: Path) -> None:
    """cHRM gives the primaries and white, gAMA the power law: Adobe RGB's are named as such,
    other primaries are converted as given; sRGB's cost nothing; a broken cHRM is refused."""
    colour = pytest.importorskip("colour")
    codes = _srgb_codes()
    adobe = colour.RGB_COLOURSPACES["Adobe RGB (1998)"]
    out, info = read_image_with_info(_tagged_png(tmp_path / "a.png", codes, [
        _chrm(adobe.whitepoint, adobe.primaries), _gama(256 / 563)]))
    assert (info.colourspace, info.colour_source) == ("Adobe RGB (1998)",
                                                      "PNG cHRM chunk and gAMA")
    np.testing.assert_allclose(out, _reference(codes, "Adobe RGB (1998)"), atol=2e-5)

    prims, white = np.array([[0.66, 0.32], [0.28, 0.65], [0.14, 0.07]]), np.array([0.32, 0.34])
    out, info = read_image_with_info(_tagged_png(tmp_path / "c.png", codes, [
        _chrm(white, prims), _gama(0.5)]))
    assert info.colourspace.startswith("custom (0.66, 0.32") and info.encoding == "gamma 0.5"
    custom = colour.RGB_Colourspace("custom", prims, white, use_derived_matrix_RGB_to_XYZ=True,
                                    use_derived_matrix_XYZ_to_RGB=True)
    want = colour.RGB_to_RGB((codes / 255.0) ** 2, custom, _working(), "Bradford")
    np.testing.assert_allclose(out, want, atol=2e-6)

    srgb = colour.RGB_COLOURSPACES["sRGB"]
    out, info = read_image_with_info(_tagged_png(tmp_path / "s.png", codes, [
        _chrm(srgb.whitepoint, srgb.primaries), _gama(1 / 2.2)]))
    assert (info.colourspace, info.matrix) == ("sRGB", None)
    np.testing.assert_array_equal(out, srgb_to_linear(codes / np.float32(255)))

    _tagged_png(tmp_path / "bad.png", codes, [_chrm((0.3, 0.0), srgb.primaries)])
    assert "invalid PNG cHRM chunk" in _error("bad.png", read_image, tmp_path / "bad.png")


def test_png_cicp(tmp_path: Path) -> None:
    """cICP Display P3 with the sRGB curve is read; HDR (BT.2020 PQ) is refused, not guessed."""
    codes = _srgb_codes()
    out, info = read_image_with_info(_tagged_png(tmp_path / "p3.png", codes, [
        (b"cICP", bytes([12, 13, 0, 1]))]))
    assert (info.colourspace, info.colour_source) == ("Display P3", "PNG cICP chunk")
    np.testing.assert_allclose(out, _reference(codes, "Display P3"), atol=3e-6)
    _tagged_png(tmp_path / "pq.png", codes, [(b"cICP", bytes([9, 16, 0, 1]))])
    message = _error("pq.png", read_image, tmp_path / "pq.png")
    assert "cICP chunk (primaries 9, transfer 16" in message and "--colourspace" in message


def _exr(path: Path, rgb: np.ndarray, chromaticities=None) -> Path:
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    if chromaticities is not None:
        header["chromaticities"] = tuple(float(v) for v in chromaticities)
    with OpenEXR.File(header, {"RGB": np.ascontiguousarray(rgb, np.float32)}) as f:
        f.write(str(path))
    return path


@pytest.mark.parametrize("space", ["ITU-R BT.2020", "ProPhoto RGB"])
def test_exr_chromaticities(tmp_path: Path, space: str) -> None:
    """An EXR whose chromaticities attribute names other primaries (and, for ProPhoto, the D50
    white) is converted to linear Rec.709 D65; colours outside sRGB's gamut stay negative or
    above 1, not clipped."""
    colour = pytest.importorskip("colour")
    cs = colour.RGB_COLOURSPACES[space]
    data = np.random.default_rng(4).uniform(0.0, 4.0, (8, 12, 3)).astype(np.float32)
    data[0, 0] = (0.0, 1.0, 0.0)  # the space's green: outside sRGB
    out, info = read_image_with_info(_exr(tmp_path / "c.exr", data,
                                          [*np.ravel(cs.primaries), *cs.whitepoint]))
    assert (info.colourspace, info.colour_source) == (space, "EXR chromaticities")
    want = colour.RGB_to_RGB(data.astype(np.float64), cf.derived(space), _working(), "Bradford")
    np.testing.assert_allclose(out, want, rtol=2e-6, atol=2e-6)
    assert out[0, 0].min() < -0.05 and out.dtype == np.float32
    np.testing.assert_array_equal(read_image(_exr(tmp_path / "r.exr", data, [
        0.64, 0.33, 0.30, 0.60, 0.15, 0.06, 0.3127, 0.329])), data)  # Rec.709: as is
    option = {"ITU-R BT.2020": "rec2020", "ProPhoto RGB": "prophoto"}[space]
    np.testing.assert_allclose(read_image(tmp_path / "r.exr", colourspace=option), want,
                               rtol=2e-6, atol=2e-5)  # the option overrides the attribute


def test_colourspace_option(tmp_path: Path) -> None:
    """colourspace= says what untagged codes are, and overrides a file's tags."""
    colour = pytest.importorskip("colour")
    codes = _srgb_codes()
    Image.fromarray(codes).save(tmp_path / "u.png")
    srgb = srgb_to_linear(codes / np.float32(255))
    out, info = read_image_with_info(tmp_path / "u.png")
    assert (info.colourspace, info.colour_source) == ("sRGB", "default")
    np.testing.assert_array_equal(out, srgb)
    out, info = read_image_with_info(tmp_path / "u.png", colourspace="display-p3")
    assert (info.colourspace, info.colour_source) == ("Display P3", "colourspace 'display-p3'")
    np.testing.assert_allclose(out, _reference(codes, "Display P3"), atol=3e-6)
    np.testing.assert_array_equal(read_image(tmp_path / "u.png", colourspace="linear-srgb"),
                                  codes / np.float32(255))
    m = colour.matrix_RGB_to_RGB(cf.derived("ITU-R BT.2020"), _working(), "Bradford")
    np.testing.assert_allclose(read_image(tmp_path / "u.png", colourspace="linear-rec2020"),
                               (codes / 255.0) @ m.T, atol=2e-6)
    for name in ("adobe-rgb", "prophoto", "rec2020"):
        space = _colour.SPACES[name]
        np.testing.assert_allclose(read_image(tmp_path / "u.png", colourspace=name),
                                   _reference(codes, space), atol=3e-6)
    tagged = tmp_path / "t.png"  # a Display P3 profile, and a profile difflight refuses
    Image.fromarray(codes).save(tagged, icc_profile=cf.space_profile("Display P3"))
    np.testing.assert_array_equal(read_image(tagged, colourspace="srgb"), srgb)
    Image.fromarray(codes).save(tagged, icc_profile=cf.icc_profile(
        "Mystery RGB", ((0.70, 0.29), (0.25, 0.70), (0.12, 0.08)), (0.3127, 0.329)))
    np.testing.assert_array_equal(read_image(tagged, colourspace="srgb"), srgb)
    with pytest.raises(ValueError, match="unknown colourspace 'p3'; expected one of srgb, "):
        read_image(tmp_path / "u.png", colourspace="p3")
    import difflight as dl

    with pytest.raises(ValueError, match="unknown colourspace 'p3'"):
        dl.FitOptions(colourspace="p3")
    assert dl.FitOptions(colourspace="display-p3").settings()["colourspace"] == "display-p3"


def test_camera_adobe_rgb_jpeg_without_profile(tmp_path: Path) -> None:
    """A camera set to Adobe RGB writes no profile, only EXIF ColorSpace "uncalibrated" and
    the interoperability index R03 (DCF 2.0): read as Adobe RGB (1998)."""
    codes = _srgb_codes()
    Image.fromarray(codes).save(tmp_path / "dsc.jpg", exif=cf.dcf_adobe_exif(), quality=95)
    out, info = read_image_with_info(tmp_path / "dsc.jpg")
    assert info.colourspace == "Adobe RGB (1998)" and info.encoding == "adobe-rgb"
    with Image.open(tmp_path / "dsc.jpg") as im:
        np.testing.assert_allclose(out, _reference(np.asarray(im), "Adobe RGB (1998)"),
                                   atol=3e-6)


def test_srgb_files_do_not_import_colour_science(tmp_path: Path) -> None:
    """colour-science (a second to import) is imported only for spaces other than sRGB."""
    import subprocess
    import sys

    from PIL import ImageCms

    codes = _srgb_codes()
    srgb_icc = ImageCms.ImageCmsProfile(ImageCms.createProfile("sRGB")).tobytes()
    Image.fromarray(codes).save(tmp_path / "icc.jpg", icc_profile=srgb_icc)
    Image.fromarray(codes).save(tmp_path / "plain.png", exif=cf.exif_bytes(6))
    _tagged_png(tmp_path / "chrm.png", codes, [_chrm((0.3127, 0.329), [[0.64, 0.33],
                                                                       [0.3, 0.6],
                                                                       [0.15, 0.06]])])
    write_image(tmp_path / "x.exr", _linear_image())
    script = ("import sys; from difflight._io import read_image\n"
              f"for n in ('icc.jpg', 'plain.png', 'chrm.png', 'x.exr'): "
              f"read_image({str(tmp_path)!r} + '/' + n)\n"
              "assert 'colour' not in sys.modules, 'imported colour-science'")
    subprocess.run([sys.executable, "-c", script], check=True)


def test_target_clipping_is_judged_in_the_files_rgb(tmp_path: Path) -> None:
    """A Display P3 target: a saturated red that is not clipped in the file but above 1 in
    linear sRGB (outside its gamut, kept) is fitted; a channel at the top code is clipped."""
    import difflight as dl
    from difflight._targets import prepare_targets

    demo = Path(__file__).parent.parent / "data" / "demo_scene.toml"
    (tmp_path / "s.toml").write_text(demo.read_text().replace("width = 256", "width = 48")
                                     .replace("height = 256", "height = 40")
                                     .replace("subdivisions = 64", "subdivisions = 8"))
    scene = dl.load_scene(tmp_path / "s.toml")
    codes = np.full((40, 48, 3), 40, np.uint8)
    codes[..., 0] = 240 + np.arange(48) % 10
    patch = np.zeros((40, 48), bool)
    patch[:10, :10] = True
    codes[patch] = (255, 120, 120)
    Image.fromarray(codes).save(tmp_path / "t.png", icc_profile=cf.space_profile("Display P3"))
    (t,) = prepare_targets([tmp_path / "t.png"], scene)
    assert t.info.colourspace == "Display P3" and t.info.orientation == 1
    assert np.all(t.image[~patch, 0] > 1.0)  # above sRGB's white: not clipped at 1
    assert t.clipped == patch.sum()
    np.testing.assert_array_equal(t.mask, ~patch)
