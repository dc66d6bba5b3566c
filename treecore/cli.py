"""The ``treecore`` command line (DESIGN "Command line").

Bad input exits with status 2 and one line saying what is wrong and where; progress of
long work goes to stderr.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

from .errors import InputError, TreecoreError, one_line
from .paths import (live_work, nearest_existing, remove_stale_work, replace_dir, temp_sibling,
                    work_dir)

log = logging.getLogger("treecore")


# ----------------------------------------------------------------------------- progress
class ProgressLine:
    """One updating stderr line per stage: ``[reconstruct] 3/8  1.2 s``."""

    def __init__(self, stream=None, log_every_s: float = 5.0):
        self.stream = sys.stderr if stream is None else stream  # the one of now, not of import
        self.tty = self.stream.isatty()
        self.current = None
        self.start = self.last = time.perf_counter()
        self.log_every_s = log_every_s

    def begin(self, stage: str) -> None:
        """Time ``stage`` from now, not from its first report (which may come after its set-up)."""
        self.current, self.start, self.last = stage, time.perf_counter(), -1e9

    def __call__(self, stage: str, done: int, total: int) -> None:
        if stage != self.current:  # not begun: timed from this report (never a negative time)
            self.begin(stage)
        now = time.perf_counter()
        line = f"[{stage}] {done}/{total}  {now - self.start:.1f} s"
        if self.tty:
            self.stream.write("\r" + line.ljust(48))
        elif done == total or now - self.last >= self.log_every_s:  # logs: a line every few s
            self.stream.write(line + "\n")
            self.last = now
        self.stream.flush()

    def stage_done(self, result) -> None:
        if self.tty:
            self.stream.write("\r")
        state = f"skipped ({result.reason})" if result.skipped else f"done in {result.seconds:.2f} s"
        self.stream.write(f"[{result.name}] {state}".ljust(48) + "\n")
        self.stream.flush()


# ----------------------------------------------------------------------------- commands
def _params(args):
    from .params import PipelineParams, parse_params

    data = {}
    if getattr(args, "params", None):
        data = _params_json(args.params)
    base = parse_params(data, PipelineParams)
    overrides = {}
    rec = {}
    if getattr(args, "level", None) is not None:
        rec["grid"] = {**base.reconstruct.grid.model_dump(), "level": args.level}
    if getattr(args, "update", None):
        rec["update"] = args.update
    if getattr(args, "cutoff", None) is not None:
        rec["cutoff"] = args.cutoff
    if rec:
        overrides["reconstruct"] = {**base.reconstruct.model_dump(), **rec}
    if getattr(args, "texture_size", None):
        overrides["textures"] = {**base.textures.model_dump(), "size": args.texture_size}
    if getattr(args, "cutoff_strip", False):
        overrides["cutoff_strip"] = True
    return parse_params({**base.model_dump(), **overrides}, PipelineParams)


def _params_json(value: str) -> dict:
    """``--params``: a JSON file, or JSON text; InputError says which was meant and why not."""
    from .jsonio import parse_json

    path = Path(value)
    try:
        is_file, is_dir = path.is_file(), path.is_dir()
    except (OSError, ValueError):  # JSON text longer than a file name may be
        is_file = is_dir = False
    if is_file:
        where, text = str(path), path.read_bytes()
    elif is_dir:
        raise InputError(f"--params {value}: a folder, not a JSON file of parameters")
    elif value.lstrip().startswith("{"):
        where, text = "--params", value
    else:
        raise InputError(f"--params {value}: no such file, and not JSON text (JSON starts with '{{')")
    data = parse_json(text, where) if text.strip() else {}
    if not isinstance(data, dict):
        raise InputError(f"{where}: parameters must be a JSON object, got {type(data).__name__}")
    return data


def _refuse_file_in_the_way(path: Path, option: str, *, inside: bool = False) -> None:
    """InputError when the nearest existing ancestor of ``path`` is a file: nothing can be
    made under it; or when nothing can be made where ``path``'s files go (``inside``: in the
    folder ``path`` when it exists, as render, matte, calibrate, demo and bench write; else
    beside it, as ``path`` is made or replaced there)."""
    parent = nearest_existing(path.parent)
    if parent is not None and not parent.is_dir():
        raise InputError(f"{option} {path}: {parent} is a file, not a folder")
    if inside and path.is_dir():
        _refuse_unwritable(path, path, option)
    elif parent is not None:
        _refuse_unwritable(path, parent, option)


def _refuse_unwritable(path: Path, parent: Path, option: str) -> None:
    """InputError when nothing can be made in ``parent``, the folder ``path`` itself or the
    nearest existing folder above it (a read-only mount, another user's folder): every output
    is written under a temporary name there first, and that write failed only after the
    work, as a bare OSError naming the temporary. A probe folder is made and removed (named
    as ``path``'s temporaries when ``parent`` is its folder, so a killed probe goes with
    them)."""
    probe = temp_sibling(parent / ("probe" if parent == path else path.name), "tmp")
    try:
        probe.mkdir()
    except OSError as exc:
        raise InputError(f"{option} {path}: cannot write in {parent} ({exc.strerror or exc})") from None
    probe.rmdir()


def check_out_folder(path, *, replaced: bool = False) -> Path:
    """``--out`` as a folder that exists or can be made, with a UTF-8 name (the images
    written there could not be otherwise), and where files can be made: in it when it exists
    (what is written goes there), beside it when it is new or ``replaced`` (run's bundle
    takes its place); InputError naming it otherwise."""
    from .imageio import utf8_name

    out = Path(path)
    utf8_name(out, "--out")
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: exists and is not a folder")
    _refuse_file_in_the_way(out, "--out", inside=not replaced)
    return out


def out_folder(path) -> Path:
    """The ``--out`` folder of render, matte and demo, made when missing (check_out_folder)."""
    out = check_out_folder(path)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"--out {out}: cannot make the folder ({exc.strerror or exc})") from exc
    return out


def check_bundle_target(input_path: Path, out: Path) -> None:
    """Refuse an ``--out`` whose replacement would delete the input or anything not a bundle.

    Both paths absolute; raises InputError naming the folder."""
    from .bundle import is_bundle

    if out == input_path or out in input_path.parents:
        raise InputError(f"--out {out}: it holds the input {input_path}; write the bundle "
                         "to a folder of its own")
    check_out_folder(out, replaced=True)
    if out.is_dir() and any(out.iterdir()) and not is_bundle(out):
        raise InputError(f"--out {out}: exists and is not a treecore bundle (it would be "
                         "replaced); choose a new folder or remove it first")


def run_pipeline(input_path: Path, out: Path, params, *, keep_work: bool = False,
                 quiet: bool = False) -> list:
    """Run every stage in-process on a photo folder; the bundle ends up in ``out``."""
    from . import stages

    input_path = Path(input_path).resolve()
    if not input_path.exists():
        raise InputError(f"{input_path}: no such folder (give the folder that holds the photos)")
    if not input_path.is_dir():
        raise InputError(f"{input_path}: a file, not a photo folder (give the folder that holds "
                         "the photos)")
    from .bundle import is_bundle

    if is_bundle(input_path):
        raise InputError(f"{input_path}: a treecore bundle, not a photo set (render, export or "
                         "view it; run takes the folder of the photos it was made from)")
    out = Path(out).resolve()
    check_bundle_target(input_path, out)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_work(out)  # what a killed run left beside --out
    # a kept folder is named so that no later run's clean-up takes it
    with work_dir(out, "kept" if keep_work else "work", keep=keep_work) as job:
        # checked once this run's own folder is locked, so of two started at once neither
        # misses the other: the later to finish would replace the other's bundle unseen
        busy = live_work(out)
        if busy:
            if keep_work:  # nothing in it yet worth keeping
                shutil.rmtree(job, ignore_errors=True)
            raise InputError(f"--out {out}: another treecore run is writing it (work folder "
                             f"{busy[0].name}); wait for it to finish or choose another --out")
        try:
            results = _run_stages(job, input_path, params, quiet)
            bundle = stages.finalise_bundle(job)
            if keep_work:
                bundle = Path(shutil.copytree(bundle, job / "published"))
            replace_dir(bundle, out)
            return results
        finally:
            if keep_work:
                print(f"work directory kept: {job}", file=sys.stderr)


def _run_stages(job: Path, input_path: Path, params, quiet: bool) -> list:
    """Every stage on ``job`` (whose ``input`` becomes a link to ``input_path``), in order,
    each recorded; errors name ``input_path``, not the link."""
    from . import stages

    (job / "input").symlink_to(input_path, target_is_directory=True)
    bar = ProgressLine()
    results = []
    names = _user_names(job, input_path)
    with _logged_as(names):
        for name in stages.STAGES:
            bar.begin(name)
            try:
                result = stages.run(name, job, params, None if quiet else (lambda d, t, n=name: bar(n, d, t)))
            except TreecoreError as exc:
                raise type(exc)(_renamed(str(exc), names)) from None
            stages.record(job, result)
            results.append(result)
            if not quiet:
                bar.stage_done(result)
    return results


def _user_names(job: Path, input_path: Path) -> dict[str, str]:
    """{how the stages name the input folder: how the user gave it}: by the job's link
    ``input``, and, once calibrated, by the path from ``calibrate/`` that a frame's
    ``file_path`` holds (``calibration._path_from``: ``calibrate/../../photos``). Both are
    gone when the run ends."""
    calibrate = job / "calibrate"
    try:
        via_calibrate = os.path.relpath(os.path.realpath(input_path), os.path.realpath(calibrate))
    except ValueError:  # another drive: file_path is absolute, the user's own path
        via_calibrate = None
    names = {str(job / "input"): str(input_path)}
    if via_calibrate is not None:
        names[str(calibrate / via_calibrate)] = str(input_path)
    return names


def _renamed(text: str, names: dict[str, str]) -> str:
    """``text`` with each key of ``names`` written as its value, the longest first."""
    for seen in sorted(names, key=len, reverse=True):
        text = text.replace(seen, names[seen])
    return text


class _Renamed(logging.Filter):
    """Rewrites the keys of ``names`` as their values in every record a handler emits."""

    def __init__(self, names: dict[str, str]):
        super().__init__()
        self.names = names

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:  # a malformed call: the handler reports it, as without the filter
            return True
        renamed = _renamed(message, self.names)
        if renamed != message:
            record.msg, record.args = renamed, None
        return True


@contextmanager
def _logged_as(names: dict[str, str]):
    """While the stages run, their warnings name the photos as the user gave them, not by
    the job folder's paths to them (``_user_names``), which are gone when the run ends."""
    renamed = _Renamed(names)
    handlers = list(logging.getLogger().handlers)
    for handler in handlers:
        handler.addFilter(renamed)
    try:
        yield
    finally:
        for handler in handlers:
            handler.removeFilter(renamed)


def _glb_path(name: str) -> Path:
    """The --glb file, checked before any work: a binary glTF under any other suffix would
    mislead the engine that opens it."""
    from .imageio import utf8_name

    path = Path(name)
    utf8_name(path, "--glb")
    if path.is_dir():
        raise InputError(f"--glb {path}: is a folder; give a file name ending in .glb")
    if path.suffix.lower() != ".glb":
        raise TreecoreError(f"--glb {path}: the file name must end in .glb")
    _refuse_file_in_the_way(path, "--glb")
    return path


def _figure(value, spec: str) -> str:
    """A figure of a summary line, or "n/a" where the run measured none (no solver iteration
    with ``max_iterations`` 0, no input view to re-render)."""
    return "n/a" if value is None else format(value, spec)


def cmd_run(args) -> int:
    params = _params(args)
    glb = _glb_path(args.glb) if args.glb else None
    if args.height is not None:
        from .export_gltf import check_height

        if glb is None:
            raise InputError("--height scales the --glb export: give --glb OUT.glb too")
        check_height(args.height)
    from .warmup import late_kernels_warming

    # on a first run the later stages' kernels compile beside it; a job done before them does
    # not wait (what finished is cached kernel by kernel, and the next run does the rest)
    with late_kernels_warming(wait_s=1.0):
        results = run_pipeline(Path(args.input), Path(args.out), params, keep_work=args.keep_work)
    rec = next(r for r in results if r.name == "reconstruct")
    fit = next(r for r in results if r.name == "preview").info.get("input_view_fit") or {}
    print(f"bundle written to {args.out}: {rec.info.get('cells')} cells, "
          f"training fit error {_figure(rec.info.get('fit_error'), '.4f')}; the bundle re-rendered "
          f"from {len(fit.get('views', []))} input views: alpha MAE {_figure(fit.get('alpha_mae'), '.4f')}, "
          f"RGB PSNR over white {_figure(fit.get('psnr_over_white_db'), '.2f')} dB")
    if glb is not None:
        from .export_gltf import export_glb

        info = export_glb(Path(args.out), glb, height=args.height)
        print(f"{glb}: glTF 2.0 of the bundle, {info['cells']} cells as {info['quads']} billboard quads, "
              f"{info['bytes']} bytes; the tree stands on the origin, {_glb_height(info)}")
    report = Path(args.out) / "report"
    if report.is_dir():
        print(f"report: {', '.join(str(p) for p in sorted(report.glob('*.png')))}")
    return 0


MAX_RENDER_SIDE = 8192
MAX_RENDER_PIXELS = MAX_RENDER_SIDE ** 2
"""The largest frame ``treecore render`` makes (an 8K frame is 33 Mpx; this one's float
RGBA buffer alone takes 1 GiB)."""


def cmd_render(args) -> int:
    from .bundle import load_bundle
    from .imageio import write_image
    from .photoset import load_transforms
    from .render import render_bundle
    from .render.guide import GUIDE, check_guide

    guide = GUIDE if args.guide is None else check_guide(args.guide)
    size = _parse_size(args.size) if args.size else None
    bundle = load_bundle(args.bundle)
    tpath = Path(args.transforms)
    photoset = load_transforms(tpath, size=size, require_images=False)
    for cam in photoset.cameras:
        if cam.width * cam.height > MAX_RENDER_PIXELS:
            raise InputError(f"{tpath}: frame {cam.name!r} is {cam.width}x{cam.height} pixels, more "
                             f"than {MAX_RENDER_PIXELS} ({MAX_RENDER_SIDE}x{MAX_RENDER_SIDE}); give "
                             "its w/h, or --size, smaller")
    out, bundle_dir = Path(args.out).resolve(), Path(args.bundle).resolve()
    if out == bundle_dir or bundle_dir in out.parents:
        raise InputError(f"--out {args.out}: inside the bundle {args.bundle}, whose files the "
                         "frames could replace; render to a folder of its own")
    # the folder entries the frames name (a linked photo is replaced by the render, not its target)
    images = {v.image_path.parent.resolve() / v.image_path.name for v in photoset.views
              if v.image_path is not None}
    for cam in photoset.cameras:
        if out / f"{cam.name}.png" in images:  # the photo the renders are scored against
            raise InputError(f"--out {args.out}: the render of frame {cam.name!r} would replace the "
                             f"image {out / f'{cam.name}.png'} that {tpath} names; render to a "
                             "folder of its own")
    names = list(dict.fromkeys(cam.name for cam in photoset.cameras))
    for name in names:  # a folder where a frame goes would stop the moves half way
        target = out / f"{name}.png"
        if target.is_dir() and not target.is_symlink():
            raise InputError(f"--out {args.out}: {target.name} is a folder, where the render of frame "
                             f"{name!r} goes; move it or render to another folder")
    mode = args.mode or ("billboards" if "textures" in bundle.manifest else "volume")
    made = [p for p in (out, *out.parents) if not p.exists()]   # to remove again if the render fails
    out = out_folder(args.out)
    bar = ProgressLine()
    bar.begin("render")
    errors = []
    try:
        # every frame rendered and scored in a hidden folder of --out, then moved in: a failure
        # (a bundle's textures unreadable, a frame's image corrupt) leaves --out as it was
        remove_stale_work(out / "frames", "render")
        with work_dir(out / "frames", "render") as tmp:
            for k, view in enumerate(photoset.views):
                cam = view.camera  # its size: the frame's w/h, else its image's, else --size
                rgba = render_bundle(bundle, cam, mode=mode, lod=args.lod, guide=guide)
                write_image(tmp / f"{cam.name}.png", rgba)
                errors.append(_frame_error(view, rgba))
                bar("render", k + 1, len(photoset.views))
            for name in names:
                os.replace(tmp / f"{name}.png", out / f"{name}.png")
    except BaseException:
        for folder in made:  # --out, then the parents it was made with, while they are empty
            try:
                folder.rmdir()
            except OSError:
                break
        raise
    print(f"{len(photoset.views)} frames rendered ({mode}) to {out}")
    scored = [e for e in errors if e is not None]
    if scored:
        mae, psnr = (sum(v) / len(scored) for v in zip(*scored))
        print(f"against the {len(scored)} frames' own images: alpha MAE {mae:.4f}, "
              f"RGB PSNR over white {psnr:.2f} dB")
    return 0


def _frame_error(view, rgba):
    """(alpha MAE, PSNR) of a render against the frame's own RGBA image, when it has one."""
    from .imageio import is_matte
    from .metrics import alpha_mae, psnr_over_white
    from .photoset import read_rgba

    if view.image_path is None:
        return None
    rgb, alpha = read_rgba(view)
    if not is_matte(alpha) or alpha.shape != rgba.shape[:2]:  # an opaque alpha is no reference
        return None
    import numpy as np

    ref = np.concatenate([rgb, alpha[:, :, None]], axis=2)
    return alpha_mae(rgba, ref), psnr_over_white(rgba, ref)


def cmd_demo(args) -> int:
    from .demo import run_demo

    summary = run_demo(check_out_folder(args.out), size=args.size, level=args.level)
    print(summary)
    return 0


def cmd_bench(args) -> int:
    from .bench import run_bench

    lego = Path(args.lego) if args.lego else _default_lego()
    bar = ProgressLine()
    bar.begin("bench")
    rows = run_bench(check_out_folder(args.out), quick=args.quick, lego=lego,
                     progress=lambda d, t: bar("bench", d, t))
    print(f"{len(rows)} points: {Path(args.out) / 'bench.md'}, bench.csv, bench.png")
    return 0


def _default_lego() -> Path | None:
    """lego-25 from the shared third-party data beside the checkout, when present."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        cand = base.parent / "shared" / "data" / "lego-25"
        if (cand / "transforms_train.json").is_file():
            return cand
    return None


def cmd_calibrate(args) -> int:
    from .calibration import calibrate_folder
    from .params import CalibrateParams

    out = check_out_folder(args.out)  # calibrate_folder replaces its own files there, works in .calibrate.work-*
    bar = ProgressLine()
    bar.begin("calibrate")
    info = calibrate_folder(Path(args.photos), out, CalibrateParams(),
                            progress=lambda d, t: bar("calibrate", d, t))
    print(f"{out / 'transforms.json'}: {info.get('registered')}/{info.get('total')} photos registered, "
          f"mean reprojection error {info.get('mean_reprojection_px', float('nan')):.2f} px")
    return 0


def cmd_matte(args) -> int:
    from .matting import matte_folder
    from .params import MatteParams
    from .photoset import is_trimap_name, list_photos, load_transforms, stem, TRANSFORMS_NAMES

    folder = Path(args.photos)
    if not folder.is_dir():
        raise InputError(f"{folder}: {'a file' if folder.exists() else 'no such folder'}; give "
                         "the folder that holds the photos")
    if Path(args.out).resolve() == folder.resolve():
        raise InputError(f"--out {args.out}: the photo folder itself; the mattes (*.alpha.png, "
                         "*.fg.png) would be taken for photos by the next run: give a folder "
                         "of their own")
    tfile = next((folder / n for n in TRANSFORMS_NAMES if (folder / n).is_file()), None)
    if tfile is not None:
        photos = [(v.camera.name, v.image_path) for v in load_transforms(tfile).views]
    else:
        photos = [(stem(p.name), p) for p in list_photos(folder) if not is_trimap_name(p.name)]
    if not photos:
        raise TreecoreError(f"{folder}: no photos to matte")
    bar = ProgressLine()
    out = check_out_folder(args.out)  # matte_folder makes it once every photo has been checked
    bar.begin("matte")
    info = matte_folder(photos, out, MatteParams(), progress=lambda d, t: bar("matte", d, t))
    skipped = info.get("skipped") or {}
    print(f"{len(photos) - len(skipped)} photos matted into {out}"
          + (f"; {len(skipped)} skipped ({', '.join(f'{k}: {v}' for k, v in list(skipped.items())[:3])})"
             if skipped else ""))
    return 0


def _glb_height(info: dict) -> str:
    """How tall ``export_glb``'s tree stands, for the summary line."""
    return (f"{info['height_m']:.2f} m tall" if info["height_m"] is not None else
            f"{info['height']:.3g} scene units tall (--height METRES scales it to metres)")


def cmd_export(args) -> int:
    from .export_gltf import export_glb

    info = export_glb(Path(args.bundle), _glb_path(args.glb), planes=args.planes,
                      view_dependent=args.view_dependent, height=args.height, lod=args.lod)
    tall = _glb_height(info)
    level = "" if info["lod"] == 0 else f"level of detail {info['lod']} (grid level {info['grid_level']}): "
    print(f"{args.glb}: plain glTF 2.0, {level}{info['cells']} cells as {info['quads']} billboard quads on "
          f"{info['faces']} faces, {info['pages']} mesh(es), {info['bytes']} bytes; the tree stands "
          f"on the origin, {tall}")
    return 0


def cmd_view(args) -> int:
    from .viewer import serve

    def ready(url: str) -> None:
        print(f"treecore viewer of {args.bundle}: {url}  (Ctrl-C stops it)", flush=True)

    serve(Path(args.bundle), port=args.port, host=args.host, lod=not args.no_lod, ready=ready)
    return 0


def _parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
        if w < 1 or h < 1:
            raise ValueError
        return w, h
    except ValueError:
        raise TreecoreError(f"--size {text!r}: expected WIDTHxHEIGHT, e.g. 800x600") from None


# ----------------------------------------------------------------------------- parser
def build_parser() -> argparse.ArgumentParser:
    from .demo import DEMO_SIZES
    from .params import MAX_LEVEL, PipelineParams

    defaults = PipelineParams()  # what a run without --params uses, for the help texts
    rec, grid = defaults.reconstruct, defaults.reconstruct.grid
    p = argparse.ArgumentParser(prog="treecore", description="Capture a tree from photographs "
                                "as a compact billboard asset (Reche, Martin & Drettakis 2004).")
    p.add_argument("-v", "--verbose", action="store_true", help="log every step")
    sub = p.add_subparsers(dest="command", required=True)

    d = sub.add_parser("demo", help="synthetic tree through the whole pipeline (no services)")
    d.add_argument("--out", required=True, help="output folder: photos/ (the synthetic photo set, to "
                   "upload or to treecore run), bundle/, renders/, side_by_side.png, summary.txt")
    d.add_argument("--size", type=int, default=512, help="photo size in pixels (square), "
                   "%d-%d (default 512)" % DEMO_SIZES)
    d.add_argument("--level", type=int, default=grid.level, help=f"grid level, 1..{MAX_LEVEL} (3**level "
                   f"cells per axis; default {grid.level})")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("run", help="whole pipeline in-process on a photo set")
    r.add_argument("input", help="photo folder (transforms.json, COLMAP model, or plain photos)")
    r.add_argument("--out", required=True, help="bundle folder to write")
    r.add_argument("--params", help="pipeline parameters: a JSON file or JSON text")
    r.add_argument("--level", type=int, help=f"grid level, 1..{MAX_LEVEL} (default {grid.level})")
    r.add_argument("--update", choices=["paper", "weighted"], help=f"solver update (default {rec.update})")
    r.add_argument("--cutoff", type=float, help=f"transparency cutoff (default {rec.cutoff})")
    r.add_argument("--texture-size", type=int, choices=[4, 8, 16],
                   help=f"billboard texture size M (default {defaults.textures.size})")
    r.add_argument("--keep-work", action="store_true",
                   help="keep the job directory (.<out>.kept-* beside --out; its path is printed)")
    r.add_argument("--glb", help="also export the bundle as glTF 2.0 binary to this .glb file")
    r.add_argument("--height", type=float, metavar="METRES",
                   help="with --glb: the tree's real height, to which the GLB is scaled (as export --height)")
    r.add_argument("--cutoff-strip", action="store_true",
                   help="add the Fig. 10 cutoff comparison (0.9, 0.94, 1.0) to the report")
    r.set_defaults(func=cmd_run)

    v = sub.add_parser("render", help="render a bundle for the cameras of a transforms file")
    v.add_argument("bundle", help="bundle folder (treecore run --out, or an unzipped download)")
    v.add_argument("--transforms", required=True, help="transforms.json naming the cameras")
    v.add_argument("--out", required=True, help="folder for one RGBA PNG per frame")
    v.add_argument("--size", help="WIDTHxHEIGHT of frames that give neither w/h nor an existing image")
    v.add_argument("--mode", choices=["billboards", "volume"],
                   help="default: billboards when the bundle has textures")
    v.add_argument("--lod", action="store_true",
                   help="levels of detail: coarser billboards where texels fall below a pixel")
    v.add_argument("--guide", type=float, metavar="SHARE",
                   help="share of the volume's coverage in the billboards midway between two photos, "
                        "none at a photo (default 0.5; 0: the billboards alone, as the glTF export draws them)")
    v.set_defaults(func=cmd_render)

    b = sub.add_parser("bench", help="run time against error table + plot")
    b.add_argument("--out", required=True, help="folder for bench.csv, bench.md and bench.png (and the "
                   "synthetic photo set it renders once, synthetic-<size>px/)")
    b.add_argument("--quick", action="store_true", help="256 px, fewer points (under 3 minutes)")
    b.add_argument("--lego", help="lego-25 folder (default: ../shared/data/lego-25 when present)")
    b.set_defaults(func=cmd_bench)

    e = sub.add_parser("export", help="glTF 2.0 binary (.glb) of a bundle for engines")
    e.add_argument("bundle", help="bundle folder (treecore run --out, or an unzipped download)")
    e.add_argument("--glb", required=True, help="the .glb file to write")
    e.add_argument("--planes", type=int, default=2,
                   help="planes of quads per cell, crossed about the up axis, each with a quad for either "
                        "side (default 2: front, back, left, right; 1: front and back only, slivers "
                        "from the side)")
    e.add_argument("--height", type=float, metavar="METRES",
                   help="the tree's real height: the GLB's root node scales it to metres (glTF's "
                        "unit; without it the scene's units, about 2 across for a calibrated tree)")
    e.add_argument("--view-dependent", action="store_true",
                   help="also carry every input view's textures and the packing table in the extras, "
                        "for a renderer of our own (about 3x the file; engines do not read them)")
    e.add_argument("--lod", type=int, default=0, metavar="K",
                   help="the level of detail to export (default 0: the bundle's cells; K: the K-th "
                        "coarser level, 3**K times the cell edge, about 10**K times fewer quads); "
                        "every level stands and scales as level 0, so one file per level makes an "
                        "engine's LOD group")
    e.set_defaults(func=cmd_export)

    w = sub.add_parser("view", help="serve the interactive WebGL viewer of a bundle")
    w.add_argument("bundle", help="bundle folder (treecore run --out, or an unzipped download)")
    w.add_argument("--port", type=int, default=8000, help="port (0: any free one; default 8000)")
    w.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    w.add_argument("--no-lod", action="store_true", help="finest cells only (no levels of detail)")
    w.set_defaults(func=cmd_view)

    c = sub.add_parser("calibrate", help="structure from motion -> OUT/transforms.json")
    c.add_argument("photos", help="folder of photos")
    c.add_argument("--out", required=True, help="folder for transforms.json, sparse/0 and manifest.json "
                   "(may be the photo folder itself)")
    c.set_defaults(func=cmd_calibrate)

    m = sub.add_parser("matte", help="alpha + pure foreground per photo")
    m.add_argument("photos", help="folder of photos (a <name>.trimap.png beside one overrides the "
                   "automatic trimap)")
    m.add_argument("--out", required=True, help="folder for <name>.alpha.png and <name>.fg.png per "
                   "photo (not the photo folder)")
    m.set_defaults(func=cmd_matte)
    return p


class Terminated(KeyboardInterrupt):
    """SIGTERM (``kill``, a container or service manager stopping the command), raised in the
    main thread so that it unwinds as Ctrl-C does: work folders and temporaries go, ``--out``
    keeps the last whole bundle."""


class _StopWhenSafe:
    """Stops (SIGTERM as ``Terminated``, SIGINT as KeyboardInterrupt) raised in the main
    thread at once, or, while it holds numba's compiler lock (compiling, loading or saving a
    kernel), as soon as it lets go. Raised inside numba's compiler a stop left it half-way:
    "RuntimeError: no compiled object yet" and a traceback instead of "terminated" (1 of 16
    stops of a run on an empty numba cache), or LLVM objects whose ``__del__`` failed."""

    def __init__(self):
        self.depth = 0          # the main thread's nested holds of the compiler lock
        self.pending = None     # the stop to raise when it lets go
        self.listening = False

    def install(self) -> None:
        """In the main thread: the signal handlers, and (once) numba's lock listener."""
        if not self.listening:
            from numba.core import event

            stops = self

            class CompilerLock(event.Listener):
                def on_start(self, _event):
                    stops.held(+1)

                def on_end(self, _event):
                    stops.held(-1)

            event.register("numba:compiler_lock", CompilerLock())
            self.listening = True
        signal.signal(signal.SIGTERM, self.stop)
        signal.signal(signal.SIGINT, self.stop)

    def stop(self, signum, frame) -> None:
        stop = Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        if self.depth:
            self.pending = stop
            return
        raise stop()

    def held(self, change: int) -> None:
        """numba's compiler lock taken (+1) or let go (-1), in any thread."""
        if threading.current_thread() is not threading.main_thread():
            return
        self.depth += change
        if self.depth == 0 and self.pending is not None:
            stop, self.pending = self.pending, None
            raise stop()


_stops = _StopWhenSafe()


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if threading.current_thread() is threading.main_thread():
        _stops.install()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except TreecoreError as exc:
        print(f"treecore {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except (OSError, json.JSONDecodeError) as exc:
        print(f"treecore {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except MemoryError as exc:
        print(f"treecore {args.command}: error: out of memory ({one_line(str(exc)) or 'MemoryError'}): "
              "the photos, the grid level or the frames are too large for this machine", file=sys.stderr)
        return 1
    except Terminated:
        print(f"treecore {args.command}: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print(f"treecore {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
