"""The ``torchrig`` command: convert an asset, re-evaluate a run, inspect an asset, convert a roster, view a run.

    torchrig convert ASSET [--config FILE] [key=value ...]   convert a .glb/.gltf/.npz/.blend/.fbx (no config needed)
    torchrig evaluate RUN_DIR [--json]                       re-evaluate a run from its files, rebuild report/
    torchrig inspect ASSET [--json]                          what an asset holds (meshes, skins, joints, clips)
    torchrig batch ROSTER [--scheduler tcp://host:8786]      convert a roster of jobs in parallel (Dask)
    torchrig view RUN_DIR [--port N]                         serve the run directory for report/viewer.html

Errors torchrig raises on purpose (:class:`torchrig.errors.TorchrigError`: bad config, bad file, a run that
cannot start) print ``error: ...`` and exit with status 2; anything else is a bug and shows its traceback.
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import logging
import os
import sys
import urllib.parse
from collections.abc import Callable, Sequence
from pathlib import Path

from torchrig.configtools import ConfigError
from torchrig.convert_args import convert_config
from torchrig.errors import RunError, TorchrigError
from torchrig.messages import collect_warnings
from torchrig.safepath import printable, printable_lines, refuse_links

__all__ = ["main", "convert_config"]  # convert_config: torchrig.convert_args, re-exported


def _cmd_convert(args: argparse.Namespace) -> int:
    from torchrig.pipeline import convert  # lazy: `torchrig --help` must not import torch

    items = list(args.items)
    asset = None
    if items and "=" not in items[0]:
        asset = items.pop(0)
    bad = [o for o in items if "=" not in o]
    if bad:
        raise ConfigError(f"torchrig convert: expected key=value overrides after ASSET, got {bad}")
    cfg = convert_config(asset, args.config, items)
    run_dir = convert(cfg)
    print(f"done: {run_dir}")
    print(f"report: {run_dir / 'report' / 'index.html'}")
    if (run_dir / "report" / "viewer.html").is_file():
        print(f"viewer: torchrig view {run_dir}")
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    # lazy: `torchrig --help` must not import torch
    from torchrig.evaluate import format_table
    from torchrig.pipeline import report_from_run

    metrics, index = report_from_run(args.run_dir)
    if args.json:
        print(json.dumps(metrics, indent=2))
    else:
        print(printable_lines(format_table(metrics, title=f"{args.run_dir} (runtime path: rig.glb + controller.onnx)")))
        print(f"report: {index}")
    return 0


def _cmd_inspect(args: argparse.Namespace) -> int:
    from torchrig.report.inspect import (  # lazy: `torchrig --help` needs no torch
        format_inspection,
        inspect_asset,
        unreadable_reason,
    )

    info = inspect_asset(args.asset, fps=args.fps)
    print(json.dumps(info, indent=2) if args.json else format_inspection(info))
    unreadable = unreadable_reason(info)
    if unreadable:  # what could be read is printed above; the status says the asset cannot be converted as is
        raise RunError(f"{args.asset}: {unreadable}")
    return 0


#: files ``torchrig view`` serves from the installed package, never from the run: the viewer's code
_PACKAGE_FILES = {
    "/report/viewer.html": "viewer.html",
    "/report/vendor/three-viewer.min.js": "vendor/three-viewer.min.js",
    "/report/vendor/LICENSE-three.txt": "vendor/LICENSE-three.txt",
}


class _RunFileHandler(http.server.SimpleHTTPRequestHandler):
    """Serves the regular files of one run directory (no listing, no symbolic link) and the package's viewer,
    to requests whose ``Host`` is this server on the loopback (a page elsewhere cannot rebind a name to it)."""

    hosts: frozenset[str] = frozenset()

    def send_head(self):  # noqa: ANN201 - SimpleHTTPRequestHandler's signature
        if self.headers.get("Host", "").lower() not in self.hosts:
            self.send_error(403, "Host not allowed (open the address torchrig view printed)")
            return None
        url = urllib.parse.urlsplit(self.path).path
        package = _PACKAGE_FILES.get(url)
        if package is not None:
            path = str(Path(__file__).resolve().parent / "report" / package)
        else:
            path = self.translate_path(self.path)  # percent-decoded, '..' and empty segments dropped
            root = Path(self.directory)
            rel = Path(path).relative_to(root) if Path(path).is_relative_to(root) else None
            parts = rel.parts if rel is not None else ()
            links = [root.joinpath(*parts[: i + 1]) for i in range(len(parts))]
            if not parts or any(p.is_symlink() for p in links) or not Path(path).is_file():
                self.send_error(404, "Not a file of this run")
                return None
        try:
            f = open(path, "rb")  # noqa: SIM115 - SimpleHTTPRequestHandler closes it
        except OSError:
            self.send_error(404, "File not found")
            return None
        self.send_response(200)
        self.send_header("Content-Type", self.guess_type(path))
        self.send_header("Content-Length", str(os.fstat(f.fileno()).st_size))
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        return f

    def list_directory(self, path):  # noqa: ANN001, ANN201 - never reached (send_head refuses folders); no listing
        self.send_error(404, "No listing")
        return None


def _cmd_batch(args: argparse.Namespace) -> int:
    from torchrig.batch import run_roster  # lazy: `torchrig --help` must not import torch (or dask)

    summary = run_roster(args.roster, scheduler=args.scheduler, workers=args.workers, threads=args.threads)
    jobs = summary["jobs"]
    failed = [j for j in jobs if j["status"] == "failed"]
    for j in jobs:
        rmse = j.get("test_rmse_pct")
        said = f"test RMSE {rmse:.3f}% of bbox, {j.get('helpers')} helpers" if rmse is not None else j.get("error")
        print(f"{j['name']}: {j['status']}: {said}")
    print(f"summary: {summary['index']} ({len(jobs) - len(failed)} of {len(jobs)} jobs done)")
    return 1 if failed else 0


def _cmd_view(args: argparse.Namespace) -> int:
    run_dir = Path(args.run_dir)
    if not (run_dir / "report" / "viewer" / "index.json").is_file():
        raise RunError(f"{run_dir}: no report/viewer/index.json (a run with animation clips has one; rebuild it "
                       f"with torchrig evaluate {run_dir})")  # fmt: skip
    refuse_links(run_dir, "run directory", RunError)
    handler = functools.partial(_RunFileHandler, directory=str(run_dir.resolve()))
    with http.server.ThreadingHTTPServer((args.host, args.port), handler) as httpd:
        port = httpd.server_address[1]
        names = {"localhost", "127.0.0.1", "[::1]", args.host.lower()}
        _RunFileHandler.hosts = frozenset(f"{n}:{port}" for n in names)
        print(f"viewer: http://{args.host}:{port}/report/viewer.html (Ctrl-C to stop)")
        try:
            httpd.serve_forever()
        except KeyboardInterrupt:
            pass
    return 0


_RUN_DIR = (("run_dir",), {"metavar": "RUN_DIR"})

#: each subcommand: ``(function, one-line help, description, arguments)``, an argument ``(names, add_argument kwargs)``
_COMMANDS: dict[str, tuple[Callable[[argparse.Namespace], int], str, str, list[tuple[tuple[str, ...], dict]]]] = {
    "convert": (
        _cmd_convert,
        "convert an asset into LBS + helper bones + an ONNX controller",
        "Convert ASSET (.glb/.gltf: source.kind=gltf; .npz baked samples: source.kind=npz; .blend/.fbx evaluated "
        "by Blender: source.kind=blender, the extra torchrig[blender]) into "
        "runs/<asset stem>/ (run.name=..., run.dir=... to choose). Overrides are section.key=value as in the "
        "config files, e.g. sampling.rom=clips fit.max_helpers=4 source.deformer=lbs; every key is documented "
        "in torchrig/config.py. --config FILE starts from a config file instead of the defaults.",
        [
            (("items",), {"nargs": "*", "metavar": "ASSET [key=value ...]", "help": "the asset, then overrides"}),
            (("--config",), {"help": "YAML config file (optional; ASSET and overrides take precedence)"}),
        ],
    ),
    "evaluate": (
        _cmd_evaluate,
        "re-evaluate a finished run from its files and rebuild its report",
        "Evaluate RUN_DIR through its exported files (rig.glb + controller.onnx) against the source "
        "recorded in its config.yaml (the copy in RUN_DIR/source/, checked by SHA-256) on the held-out poses, "
        "every clip and evaluate.poses; print the table and rebuild RUN_DIR/report/ (plots, index.html, viewer).",
        [_RUN_DIR, (("--json",), {"action": "store_true", "help": "print the metrics as JSON"})],
    ),
    "inspect": (
        _cmd_inspect,
        "show what an asset holds",
        "Show ASSET's skinned meshes, skins, the joint tree, animation clips with durations, vertex "
        "and distinct-position counts, whether the bind pose equals the rest pose, and how far each joint moves "
        "in the clips (max swing, twist range, degrees, about the joint's twist axis).",
        [
            (("asset",), {"metavar": "ASSET"}),
            (("--json",), {"action": "store_true", "help": "print JSON"}),
            (("--fps",), {"type": float, "default": 30.0, "help": "clip sampling rate for the range of motion (30)"}),
        ],
    ),
    "batch": (
        _cmd_batch,
        "convert a roster of assets in parallel (Dask), one run directory each",
        "Convert every job of ROSTER (a YAML list of assets or config files with overrides; format in "
        "torchrig/batch.py) in parallel on Dask workers: a LocalCluster on this machine by default, or the "
        "cluster of --scheduler. A failing job does not stop the others; running the roster again skips the "
        "finished jobs and resumes the interrupted ones. Writes <dir>/index.html and <dir>/roster.json (every job's "
        "status, error, helpers, errors, seconds, a link to its report). Exit status 1 when a job failed. Needs "
        "the extra torchrig[batch].",
        [
            (("roster",), {"metavar": "ROSTER"}),
            (("--scheduler",), {"help": "address of an existing Dask scheduler, e.g. tcp://host:8786"}),
            (("--workers",), {"type": int, "help": "LocalCluster worker processes (default: one per job, <= CPUs)"}),
            (("--threads",), {"type": int, "help": "torch threads per job (default: CPUs / workers)"}),
        ],
    ),
    "view": (
        _cmd_view,
        "serve a run directory for its viewer",
        "Serve RUN_DIR over http (browsers block the viewer's file loads from file://) and print "
        "the address of report/viewer.html.",
        [
            _RUN_DIR,
            (("--port",), {"type": int, "default": 8000, "help": "port (8000; 0 = any free port)"}),
            (("--host",), {"default": "127.0.0.1", "help": "address to bind (127.0.0.1)"}),
        ],
    ),
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``torchrig`` (one subcommand each, each with ``--help``)."""
    p = argparse.ArgumentParser(
        prog="torchrig", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--log", metavar="FILE", help="append every warning, each in full, to FILE (the console shows "
                   "one line per kind of warning, with a count and the worst value; a conversion also writes them "
                   "to its run directory's convert.log)")  # fmt: skip
    sub = p.add_subparsers(dest="command", required=True, metavar="{" + ",".join(_COMMANDS) + "}")
    for name, (fn, help_, description, arguments) in _COMMANDS.items():
        c = sub.add_parser(name, help=help_, description=description)
        for names, kwargs in arguments:
            c.add_argument(*names, **kwargs)
        c.set_defaults(fn=fn)
    return p


class _EscapingFormatter(logging.Formatter):
    """Log lines with control characters escaped: a log message may carry a name from an asset."""

    def format(self, record: logging.LogRecord) -> str:
        return printable_lines(super().format(record))


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``torchrig`` console script; returns the exit status."""
    parser = build_parser()
    args, rest = parser.parse_known_args(None if argv is None else list(argv))
    # overrides may follow --config (argparse ends a positional list at the first option)
    if rest and (args.command != "convert" or any(r.startswith("-") for r in rest)):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    if rest:
        args.items = [*args.items, *rest]
    handler = logging.StreamHandler()
    handler.setFormatter(_EscapingFormatter("%(asctime)s %(levelname)s %(message)s", datefmt="%H:%M:%S"))
    logging.basicConfig(level=logging.WARNING, handlers=[handler])
    logging.getLogger("torchrig").setLevel(logging.INFO)
    try:
        with collect_warnings(args.log):  # one console line per kind of warning; each one in --log FILE
            return int(args.fn(args) or 0)
    except TorchrigError as e:
        print(f"error: {printable(e, limit=4000)}", file=sys.stderr)  # names from a file: control characters escaped
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
