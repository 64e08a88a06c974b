"""Command line: ``difflight render`` and ``difflight fit`` (also ``fit-light-params``).

A thin shell over the library: parse kebab-case flags, call the library, turn every expected
error into one line on stderr and a non-zero exit code (2 for bad input, 130 for Ctrl-C).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from ._io import ImageError, check_output_path, json_bytes, write_bytes_atomically, write_image
from ._lighting import MODELS
from ._shading import SHADINGS

__all__ = ["main"]

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own convention)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _int_in(lo: int, hi: int):
    """An argparse type: an integer in [lo, hi] (argparse names the option in its error)."""
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= value <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {value}")
        return value

    return parse


def check_outputs_apart(outputs: dict[str, str | None], inputs: dict[str, str]) -> None:
    """Refuse, before any work, an output that resolves (through links too) to an input or
    to another output of the same run: ``outputs`` {option: path}, ``inputs`` {path: what}."""
    taken = {os.path.realpath(path): f"the {what} {path}" for path, what in inputs.items()}
    for option, path in outputs.items():
        if not path:
            continue
        real = os.path.realpath(path)
        if real in taken:
            raise ValueError(f"{path}: {option} would overwrite {taken[real]}; choose another "
                             "output path (inputs are never modified)")
        taken[real] = f"the {option} output {path}"


def _scene_inputs(scene) -> dict[str, str]:
    """{path: what} of the files a scene was read from."""
    return {f: "scene file" if f == scene.source else "mesh file" for f in scene.files}


def _scene_of(path, args):
    """The scene file, with the command line's sensor settings over its [render] ones."""
    from ._renderer import with_sensor
    from ._scene import load_scene

    return with_sensor(load_scene(path), args.samples, args.psf_sigma_px)


def _sensor_arguments(p) -> None:
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="N x N sub-pixel samples per pixel (default: the scene's [render] "
                   "samples, else 1); use 2-4 for photos and antialiased renders")
    p.add_argument("--psf-sigma-px", type=float, default=None, metavar="S",
                   help="Gaussian optical blur in pixels (default: the scene's [render] "
                   "psf_sigma_px, else 0)")


def _render(args) -> int:
    from ._renderer import render

    t0 = time.perf_counter()
    scene = _scene_of(args.scene, args)
    check_outputs_apart({"--out": args.out}, _scene_inputs(scene))
    check_output_path(args.out, overwrite=args.force)  # fail before the work, not after
    if not scene.lights:
        raise ValueError(f"{args.scene}: the scene has no [[lights]] to render with")
    image = render(scene, model=args.model, shading=args.shading)
    image.block_until_ready()
    write_image(args.out, image, overwrite=args.force)
    if not args.quiet:
        print(f"wrote {args.out} ({scene.camera.width}x{scene.camera.height}, model "
              f"{args.model or scene.model}, {args.shading or scene.shading} shading, "
              f"{scene.mesh.num_faces} faces) in {time.perf_counter() - t0:.2f} s",
              file=sys.stderr)
    return EXIT_OK


def _fit_document(targets, scene, args, free, say) -> tuple[dict, object]:
    """Fit (or select a model) and return the JSON document and the result."""
    from ._fit import fit, result_to_json
    from ._select import select_model

    say(f"fitting {', '.join(map(str, targets))} with model {args.model}, solver "
        f"{args.solver}, free {','.join(free)}")
    kw = dict(free=free, solver=args.solver, shading=args.shading, mask=args.mask,
              max_steps=args.max_steps, exposure=args.exposure, verbose=not args.quiet,
              multistart=args.multistart)
    if args.model == "all":
        result, table = select_model(targets, scene, **kw)
    else:
        result, table = fit(targets, scene, model=args.model, **kw), None
    doc = result_to_json(result, timings=not args.no_timings)
    if table is not None:
        doc["models"] = table
    return doc, result


def _fit(args) -> int:
    from ._params import parse_free

    free = parse_free(args.free)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, file=sys.stderr))
    if args.batch:
        return _fit_batch(args, free, say)
    if not args.targets:
        raise ValueError("give TARGET image(s) and --scene, or --batch LIST --out-dir DIR")
    if not args.scene:
        raise ValueError("--scene is required (a scene file with a first guess of the light)")
    if args.report and not args.report.lower().endswith(".png"):
        raise ValueError(f"{args.report}: --report writes a PNG figure; give a .png path")
    enable_compilation_cache()  # before the scene: planning it compiles
    scene = _scene_of(args.scene, args)
    inputs = {t: "target" for t in args.targets} | _scene_inputs(scene)
    if args.mask not in ("auto", "none"):
        inputs[args.mask] = "mask"
    check_outputs_apart({"--out": args.out, "--report": args.report}, inputs)
    for out in (args.out, args.report):
        if out:
            check_output_path(out, overwrite=args.force)
    doc, result = _fit_document(args.targets, scene, args, free, say)
    if args.out:
        write_bytes_atomically(args.out, json_bytes(doc), overwrite=args.force)
    if args.report:
        from ._report import save_report

        save_report(result, args.report, overwrite=args.force)
    print(_summary(doc), file=sys.stderr if args.quiet else sys.stdout)
    if doc["status"] == "interrupted":
        return _exit_for_signal()
    return EXIT_OK if result.converged else EXIT_NOT_CONVERGED


def _fit_batch(args, free, say) -> int:
    from ._batch import run_batch

    if args.targets or args.scene or args.out or args.report:
        raise ValueError("--batch takes its targets and scenes from the list; give only "
                         "--out-dir (no TARGET, --scene, --out or --report)")
    if not args.out_dir:
        raise ValueError("--batch needs --out-dir DIR")
    enable_compilation_cache()

    def fit_one(target, scene_path):
        doc, _ = _fit_document([target], _scene_of(scene_path, args), args, free,
                               lambda *a: None)
        return doc

    summary = run_batch(args.batch, args.out_dir, fit_one, redo=args.force,
                        say=lambda m: say(m))
    counts = summary["counts"]
    print("batch: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())),
          file=sys.stderr if args.quiet else sys.stdout)
    if summary.get("interrupted"):
        return _exit_for_signal()
    return EXIT_OK if set(counts) <= {"converged", "elsewhere"} else EXIT_NOT_CONVERGED


def _exit_for_signal() -> int:
    """The shell's convention for a run stopped by a signal: 128 + its number (130 for
    Ctrl-C, 143 for SIGTERM, 129 for SIGHUP)."""
    from ._solve import _Interrupt

    return 128 + _Interrupt.signum if _Interrupt.signum else EXIT_INTERRUPTED


def _summary(doc: dict) -> str:
    t = doc.get("time_s")
    lines = [f"{doc['model']}: {doc['status']} after {doc['iterations']} iterations"
             + (f" ({t['solve']:.2f} s solve, {t['compile']:.2f} s compile)" if t else "")]
    for i, (lt, sd) in enumerate(zip(doc["lights"], doc["std"])):
        parts = []
        for key in ("theta_deg", "phi_deg", "falloff"):
            if key in lt:
                s = sd.get(key, "fixed")
                parts.append(f"{key} {lt[key]:.4g}" + (
                    "" if key not in sd else " (undetermined)" if s is None else
                    f" +- {s:.2g}"))
        if "attenuation" in lt:
            parts.append("attenuation " + ", ".join(f"{a:.4g}" for a in lt["attenuation"]))
        lines.append(f"  light {i}: " + "; ".join(parts))
    m = doc.get("metrics", {})
    if m:
        lines.append(f"  RMSE {m['rmse']:.4g}, PSNR {m['psnr']:.1f} dB, SSIM {m['ssim']:.4f}, "
                     f"mean dE2000 {m['delta_e2000']:.3f}")
    for u in doc["identifiability"]["unidentified"]:
        lines.append(f"  undetermined: {u}")
    if doc["status"] != "converged":
        lines.append(f"  {doc['message']}")
    return "\n".join(lines)


def enable_compilation_cache() -> None:
    """JAX's persistent compilation cache, so the first fit of a new process is fast."""
    import os

    import jax

    path = os.environ.get("DIFFLIGHT_CACHE_DIR",
                          os.path.join(os.path.expanduser("~"), ".cache", "difflight", "jax"))
    try:
        os.makedirs(path, exist_ok=True)
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    except OSError:
        pass  # a read-only home: fitting works, only slower to start


def _add_fit_arguments(f: argparse.ArgumentParser) -> None:
    from ._fit import SOLVERS
    from ._params import FREE_NAMES

    f.add_argument("targets", nargs="*", metavar="TARGET",
                   help="target image(s): EXR (linear) or PNG/JPEG (sRGB)")
    f.add_argument("--scene", help="scene file (.toml) with a first guess")
    f.add_argument("--model", choices=MODELS + ("all",), default="d3d9",
                   help="lighting model, or 'all' to rank models by BIC")
    f.add_argument("--free", default="theta,phi,falloff,attenuation",
                   help=f"comma-separated free parameters among {','.join(FREE_NAMES)}")
    f.add_argument("--solver", choices=SOLVERS, default="lm")
    f.add_argument("--shading", choices=SHADINGS, default=None)
    f.add_argument("--mask", default="auto", help="auto | none | MASK.png")
    f.add_argument("--max-steps", type=_int_in(1, 100_000), default=200)
    f.add_argument("--multistart", type=_int_in(1, 1000), default=1)
    f.add_argument("--exposure", action="store_true", help="also fit an exposure gain")
    _sensor_arguments(f)
    f.add_argument("--out", help="result JSON")
    f.add_argument("--report", help="report figure (PNG)")
    f.add_argument("--force", action="store_true",
                   help="overwrite existing outputs (with --batch: redo finished entries)")
    f.add_argument("--no-timings", action="store_true",
                   help="leave time_s out of the JSON, so equal inputs give equal files")
    f.add_argument("--batch", metavar="LIST",
                   help="fit every 'TARGET SCENE' line of LIST (resumable; needs --out-dir)")
    f.add_argument("--out-dir", help="folder for --batch results")
    f.add_argument("--quiet", action="store_true", help="no progress on stderr")
    f.set_defaults(run=_fit)


def fit_light_params(argv: list[str] | None = None) -> int:
    """Console script ``fit-light-params`` (same as ``difflight fit``)."""
    ap = _Parser(prog="fit-light-params", description="Fit Direct3D 9 style light "
                 "parameters to target images.")
    _add_fit_arguments(ap)
    args = ap.parse_args(argv)
    return run_safely(args.run, args, "fit-light-params")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="difflight", description="Render scenes lit by Direct3D 9 style lights "
                 "and fit light parameters to images.")
    sub = ap.add_subparsers(dest="command", parser_class=_Parser, required=True)
    r = sub.add_parser("render", help="render a TOML scene to an EXR (linear) or PNG (sRGB)")
    r.add_argument("scene", help="scene file (.toml)")
    r.add_argument("--out", required=True, help="output image: .exr, .png or .jpg")
    r.add_argument("--model", choices=MODELS, default=None,
                   help="lighting model (default: the scene's [render] model)")
    r.add_argument("--shading", choices=SHADINGS, default=None,
                   help="vertex (Gouraud) or pixel (default: the scene's)")
    _sensor_arguments(r)
    r.add_argument("--force", action="store_true", help="overwrite an existing output")
    r.add_argument("--quiet", action="store_true", help="print nothing on success")
    r.set_defaults(run=_render)
    _add_fit_arguments(sub.add_parser("fit", help="fit light parameters to images"))
    return ap


def run_safely(fn, args, prog: str) -> int:
    """Run a command, mapping expected failures to one line on stderr."""
    try:
        return fn(args)
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except (ImageError, ValueError, OSError, TypeError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return run_safely(args.run, args, "difflight")


if __name__ == "__main__":
    sys.exit(main())
