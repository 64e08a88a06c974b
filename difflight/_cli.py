"""Command line: ``difflight render`` (and ``difflight fit`` once the fitter is available).

A thin shell over the library: parse kebab-case flags, call the library, turn every expected
error into one line on stderr and a non-zero exit code (2 for bad input, 130 for Ctrl-C).
"""

from __future__ import annotations

import argparse
import sys
import time

from ._io import ImageError, write_image
from ._lighting import MODELS
from ._shading import SHADINGS

__all__ = ["main"]

EXIT_OK, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2 (argparse's own convention)
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _render(args) -> int:
    from ._renderer import render
    from ._scene import load_scene

    t0 = time.perf_counter()
    scene = load_scene(args.scene)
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
    r.add_argument("--force", action="store_true", help="overwrite an existing output")
    r.add_argument("--quiet", action="store_true", help="print nothing on success")
    r.set_defaults(run=_render)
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
