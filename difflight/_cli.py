"""Command line: ``difflight render`` and ``difflight fit`` (also ``fit-light-params``).

A thin shell over the library: parse kebab-case flags into a :class:`~difflight.FitOptions`
(whose defaults are the CLI's), call the library, turn every expected error into one line on
stderr and a non-zero exit code (2 for bad input, 3 when the device failed (out of its memory,
say: :class:`~difflight.DeviceError`), 128 + the signal's number when stopped by Ctrl-C,
SIGTERM or SIGHUP: 130, 143, 129).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from ._io import (
    COLOURSPACES,
    ImageError,
    check_output_path,
    json_bytes,
    write_bytes_atomically,
    write_image,
)
from ._lighting import MODELS
from ._options import DEFAULT_FREE, SOLVERS, FitOptions
from ._shading import SHADINGS
from ._version import __version__

__all__ = ["main"]

EXIT_OK, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT, EXIT_DEVICE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


class _Formatter(argparse.HelpFormatter):
    """Help that shows every default ("off" for a flag, "none" for an output not written;
    an option whose default depends on the scene says so in its own text)."""

    def _get_help_string(self, action):
        text = action.help or ""
        default = action.default
        if ("default" in text or default is argparse.SUPPRESS or not action.option_strings
                or action.required
                or isinstance(action, argparse._VersionAction)):
            return text
        shown = "off" if default is False else "none" if default is None else default
        return f"{text} (default: {shown})"


class _Parser(argparse.ArgumentParser):
    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _Formatter)
        super().__init__(*args, **kwargs)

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
    from ._scene_file import load_scene

    return with_sensor(load_scene(path), args.samples, args.psf_sigma_px, args.pixel_area)


def _sensor_arguments(p) -> None:
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="N x N sub-pixel samples per pixel (default: the scene's [render] "
                   "samples, else 1); use 2-4 for photos and antialiased renders")
    p.add_argument("--psf-sigma-px", type=float, default=None, metavar="S",
                   help="Gaussian optical blur in pixels (default: the scene's [render] "
                   "psf_sigma_px, else 0)")
    p.add_argument("--pixel-area", action=argparse.BooleanOptionalAction, default=None,
                   help="correct each pixel to its area integral (second order, a 3-tap "
                   "stencil; default: the scene's [render] pixel_area, else off); the cheap "
                   "setting for photos and antialiased renders")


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


def fit_options(args) -> FitOptions:
    """The command line's settings as a FitOptions (``--model all``: d3d9 for each fit,
    replaced per candidate)."""
    return FitOptions(model="d3d9" if args.model == "all" else args.model,
                      solver=args.solver, shading=args.shading, mask=args.mask,
                      init=args.init, max_steps=args.max_steps, exposure=args.exposure,
                      multistart=args.multistart, colourspace=args.colourspace,
                      model_error=args.model_error, recheck=not args.no_recheck,
                      covariance=args.covariance,
                      normal_equations=not args.pixel_jacobian)


def _fit_document(targets, scene, args, free, monitor) -> tuple[dict, object, str | None]:
    """Fit (or select a model) and return the JSON document, the result and (``--model
    all``) the ranking as text."""
    from ._fit import fit
    from ._select import select_model

    monitor.note(f"fitting {', '.join(map(str, targets))} with model {args.model}, solver "
                 f"{args.solver}, free {','.join(free)}")
    options = fit_options(args)
    selection = None
    if args.model == "all":
        selection = select_model(targets, scene, options, free=free, monitor=monitor)
        result = selection.best
    else:
        result = fit(targets, scene, options, free=free, monitor=monitor)
    doc = result.to_json(timings=not args.no_timings)
    if selection is None:
        return doc, result, None
    doc["models"] = selection.table()
    doc["model_selection"] = {"floor_rmse": selection.floor_rmse,
                              "notes": list(selection.notes)}
    return doc, result, selection.ranking()


def _fit(args) -> int:
    from ._cache import enable_persistent_cache
    from ._monitor import SignalMonitor
    from ._params import parse_free

    free = parse_free(args.free)
    if args.distributed and not args.batch:
        raise ValueError("--distributed needs --batch LIST --out-dir DIR")
    if args.batch:
        with SignalMonitor(quiet=args.quiet) as monitor:
            return _fit_batch(args, free, monitor)
    if not args.targets:
        raise ValueError("give TARGET image(s) and --scene, or --batch LIST --out-dir DIR")
    if not args.scene:
        raise ValueError("--scene is required (a scene file with a first guess of the light)")
    if args.report and not args.report.lower().endswith(".png"):
        raise ValueError(f"{args.report}: --report writes a PNG figure; give a .png path")
    enable_persistent_cache()  # before the scene: planning it compiles
    scene = _scene_of(args.scene, args)
    inputs = {t: "target" for t in args.targets} | _scene_inputs(scene)
    if args.mask not in ("auto", "none"):
        inputs[args.mask] = "mask"
    check_outputs_apart({"--out": args.out, "--report": args.report}, inputs)
    for out in (args.out, args.report):
        if out:
            check_output_path(out, overwrite=args.force)
    with SignalMonitor(quiet=args.quiet) as monitor:
        doc, result, ranking = _fit_document(args.targets, scene, args, free, monitor)
    if args.out:
        write_bytes_atomically(args.out, json_bytes(doc), overwrite=args.force)
    if args.report:
        from ._report import save_report

        save_report(result, args.report, overwrite=args.force,
                    selection=doc if "models" in doc else None)
    if ranking is not None:
        print(ranking, file=sys.stderr if args.quiet else sys.stdout)
    print(result.summary(), file=sys.stderr if args.quiet else sys.stdout)
    if doc["status"] == "interrupted":
        return _exit_for_signal(monitor)
    return EXIT_OK if result.converged else EXIT_NOT_CONVERGED


def _fit_batch(args, free, monitor) -> int:
    import jax

    from ._batch import run_batch
    from ._cache import enable_persistent_cache

    if args.targets or args.scene or args.out or args.report:
        raise ValueError("--batch takes its targets and scenes from the list; give only "
                         "--out-dir (no TARGET, --scene, --out or --report)")
    if not args.out_dir:
        raise ValueError("--batch needs --out-dir DIR")
    share = None
    if args.distributed:  # before anything touches a device
        from ._distributed import initialize

        share = initialize(args.coordinator, args.num_processes, args.process_id)
    elif (args.coordinator, args.num_processes, args.process_id) != (None, None, None):
        raise ValueError("--coordinator, --num-processes and --process-id need --distributed")
    enable_persistent_cache()
    size = args.batch_size or 8 * jax.local_device_count()

    def fit_group(scene_path, targets):
        from ._fit import fit_batch
        from ._result import FitResult

        scene = _scene_of(scene_path, args)
        if args.model == "all" or len(targets) == 1:
            return [_fit_one(t, scene, args, free, monitor) for t in targets]
        monitor.note(f"fitting {len(targets)} targets of {scene_path} with model "
                     f"{args.model}, solver {args.solver}, free {','.join(free)}")
        results = fit_batch(targets, scene, fit_options(args), free=free, monitor=monitor,
                            errors="return")
        return [r.to_json(timings=not args.no_timings) if isinstance(r, FitResult) else r
                for r in results]

    summary = run_batch(args.batch, args.out_dir, fit_group, chunk=size, redo=args.force,
                        say=monitor.note, share=share)
    counts = summary["counts"]
    print("batch: " + ", ".join(f"{v} {k}" for k, v in sorted(counts.items())),
          file=sys.stderr if args.quiet else sys.stdout)
    if summary.get("interrupted"):
        return _exit_for_signal(monitor)
    return EXIT_OK if set(counts) <= {"converged", "elsewhere"} else EXIT_NOT_CONVERGED


def _fit_one(target, scene, args, free, monitor):
    """One entry of a batch fitted alone (a chunk of one, or ``--model all``): its JSON, the
    exception of bad input, or ``None`` once a stop was asked for."""
    if monitor.should_stop():
        return None
    try:
        return _fit_document([target], scene, args, free, monitor)[0]
    except (ValueError, OSError) as e:
        return e


def _exit_for_signal(monitor) -> int:
    """The shell's convention for a run stopped by a signal: 128 + its number (130 for
    Ctrl-C, 143 for SIGTERM, 129 for SIGHUP)."""
    return 128 + monitor.signum if monitor.signum else EXIT_INTERRUPTED


def _add_fit_arguments(f: argparse.ArgumentParser) -> None:
    from ._params import FREE_NAMES

    d = FitOptions()
    f.add_argument("targets", nargs="*", metavar="TARGET",
                   help="target image(s): EXR (linear) or PNG/JPEG, read as a viewer shows "
                   "them (EXIF orientation, ICC profile); several are fitted jointly")
    f.add_argument("--scene", help="scene file (.toml) with the camera, geometry and a first "
                   "guess of the light (docs/scene-format.md)")
    f.add_argument("--model", choices=MODELS + ("all",), default=d.model,
                   help="lighting model, or 'all' to fit each with one and two spots and rank "
                   "them by BIC")
    f.add_argument("--free", default=",".join(DEFAULT_FREE),
                   help=f"comma-separated free parameters among {','.join(FREE_NAMES)}")
    f.add_argument("--solver", choices=SOLVERS, default=d.solver,
                   help="lm: Levenberg-Marquardt; gn: Gauss-Newton; dogleg; bfgs; adam (a "
                   "first-order baseline)")
    f.add_argument("--shading", choices=SHADINGS, default=d.shading,
                   help="vertex (Gouraud, as D3D9) or pixel (default: the scene's [render] "
                   "shading)")
    f.add_argument("--mask", default=d.mask,
                   help="auto (covered, unclipped pixels), none (every pixel) or MASK.png "
                   "(non-zero = fit)")
    f.add_argument("--colourspace", "--colorspace", choices=COLOURSPACES,
                   default=d.colourspace, metavar="NAME",
                   help="what the targets' codes are, overriding their tags: "
                   f"{', '.join(COLOURSPACES)} (default: each file's own ICC profile, PNG "
                   "chunks or EXR chromaticities; untagged PNG/JPEG are sRGB, EXR Rec.709)")
    f.add_argument("--init", choices=("auto", "scene"), default=d.init,
                   help="first guess: 'auto' reads the cone and brightness from the target "
                        "(kept where it fits better than the scene's light), 'scene' uses "
                        "the scene's light as written")
    f.add_argument("--max-steps", type=_int_in(1, 100_000), default=d.max_steps,
                   help="iteration limit of each solve stage")
    f.add_argument("--multistart", type=_int_in(1, 1000), default=d.multistart,
                   help="starts: the first guess plus N-1 perturbed ones; the lowest loss wins")
    f.add_argument("--exposure", action="store_true", help="also fit an exposure gain")
    f.add_argument("--model-error", type=float, default=d.model_error, metavar="F",
                   help="what a light model must explain, as an RMSE fraction of the "
                        f"target's peak (default {d.model_error:g}): the floor of the check "
                        "against the image and of --model all's BIC")
    f.add_argument("--no-recheck", action="store_true",
                   help="report the solve as it ends: no second solve of a fit "
                        "inconsistent with the image (no local_minimum/model_mismatch) or "
                        "that finer pixels would move")
    f.add_argument("--covariance", choices=("robust", "gauss-newton"), default=d.covariance,
                   help="standard deviations: robust (default; image-tile sandwich, for "
                        "correlated residuals and model mismatch) or gauss-newton "
                        "(independent pixel noise)")
    f.add_argument("--pixel-jacobian", action="store_true",
                   help="solve through the pixel residuals' Jacobian instead of the normal "
                        "equations in vertex space (slower; the same steps to float "
                        "rounding)")
    _sensor_arguments(f)
    f.add_argument("--out", help="result JSON")
    f.add_argument("--report", help="report figure (PNG)")
    f.add_argument("--force", action="store_true",
                   help="overwrite existing outputs (with --batch: redo finished entries)")
    f.add_argument("--no-timings", action="store_true",
                   help="leave time_s out of the JSON, so equal inputs give equal files")
    f.add_argument("--batch", metavar="LIST",
                   help="fit every 'TARGET SCENE' line of LIST (resumable; needs --out-dir)")
    f.add_argument("--out-dir", help="folder for --batch results (made if its parent exists)")
    f.add_argument("--batch-size", type=_int_in(1, 100_000), default=None, metavar="N",
                   help="--batch: entries of one scene file fitted together, sharded over "
                   "the local devices (default: 8 per device)")
    f.add_argument("--distributed", action="store_true",
                   help="--batch over several processes/hosts through jax.distributed: each "
                   "takes its share of LIST (cluster auto-detection: SLURM, Open MPI; or "
                   "the three flags below)")
    f.add_argument("--coordinator", metavar="HOST:PORT", default=None,
                   help="--distributed: process 0's address and a free port (default: "
                   "auto-detected, or $JAX_COORDINATOR_ADDRESS)")
    f.add_argument("--num-processes", type=_int_in(1, 100_000), default=None, metavar="N",
                   help="--distributed: how many processes (default: auto-detected)")
    f.add_argument("--process-id", type=_int_in(0, 99_999), default=None, metavar="I",
                   help="--distributed: this process's id, 0 to N-1 (default: auto-detected)")
    f.add_argument("--quiet", action="store_true", help="no progress on stderr")
    f.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    f.set_defaults(run=_fit)


def _share_the_gpu() -> None:
    """Let several difflight processes share one GPU (``--batch`` processes on one output
    folder, ``--distributed`` with several per host): JAX preallocates 75% of a GPU's
    memory per process, and a second process then could not make its cuBLAS or cuSOLVER
    handles (on an H100: a crash, or every fit failing; session 21). A fit at 256^2 needs
    well under 1 GiB. Unless the environment says otherwise, allocate as needed; read when
    the first device is used, so it must be set before."""
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def fit_light_params(argv: list[str] | None = None) -> int:
    """Console script ``fit-light-params`` (same as ``difflight fit``)."""
    _share_the_gpu()
    ap = _Parser(prog="fit-light-params", description="Fit Direct3D 9 style light "
                 "parameters to target images.")
    _add_fit_arguments(ap)
    args = ap.parse_args(argv)
    return run_safely(args.run, args, "fit-light-params")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="difflight", description="Render scenes lit by Direct3D 9 style lights "
                 "and fit light parameters to images.")
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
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
    except (ImageError, ValueError, OSError) as e:
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except RuntimeError as e:
        from ._monitor import device_failure, device_message

        if not device_failure(e):
            raise
        print(f"{prog}: error: {device_message(e)}", file=sys.stderr)
        return EXIT_DEVICE


def main(argv: list[str] | None = None) -> int:
    _share_the_gpu()
    args = build_parser().parse_args(argv)
    return run_safely(args.run, args, "difflight")


if __name__ == "__main__":
    sys.exit(main())
