"""torchfluid: reconstruct a 3D fluid volume from a monocular video of water.

Each subcommand parses its arguments here and calls one entry point of the package. Errors the user
can cause (:class:`~torchfluid.errors.UserError`) end with one line on stderr and exit code 2;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import signal
import sys
import threading
from pathlib import Path

from torchfluid import __version__
from torchfluid.errors import ConfigError, UnknownConfigKey, UserError, error_line, out_of_memory


class _Parser(argparse.ArgumentParser):
    """argparse whose usage errors are user errors (one line, exit 2)."""

    def error(self, message: str) -> None:  # type: ignore[override]
        # the line starts "torchfluid: error: " already; a subcommand's parser names it
        command = self.prog.removeprefix("torchfluid").strip()
        raise UserError(f"{command}: {message}" if command else message)


def _common_options(defaults: bool) -> argparse.ArgumentParser:
    """The options every command takes, before or after its name (``defaults=False``: the
    subcommands' copy, which must not overwrite what was given before the name)."""
    p = argparse.ArgumentParser(add_help=False)
    keep = {} if defaults else {"default": argparse.SUPPRESS}
    p.add_argument("--debug", action="store_true", help="show the traceback of an error", **keep)
    p.add_argument("-q", "--quiet", action="store_true",
                   help="no progress bars, no notes: warnings and errors only", **keep)
    p.add_argument("-v", "--verbose", action="store_true", help="also debug messages", **keep)
    return p


def _add_config_args(p: argparse.ArgumentParser, video: bool = True) -> None:
    p.add_argument("config", help="YAML config file (see configs/)")
    if video:
        p.add_argument("--video", help="video file or image folder replacing the config's scene")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override config 'device'")
    p.add_argument(
        "--set",
        dest="overrides",
        action="extend",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value, e.g. --set sph.cfl=0.3 (repeatable, several per --set)",
    )


def _add_threads_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--threads", type=int, metavar="N",
        help="CPU threads (overrides config 'threads'; default auto: one for small fluids, more "
        "for large ones when cores are free)",
    )


def _add_memory_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--max-memory", metavar="SIZE",
        help="memory the run may use, e.g. 8G (default: what the device has available); a plan "
        "estimated above it stops before it allocates",
    )


def _max_memory(args: argparse.Namespace) -> int | None:
    from torchfluid.memory import parse_size

    return None if args.max_memory is None else parse_size(args.max_memory)


def _add_engine_args(p: argparse.ArgumentParser) -> None:
    """``--engine`` and the options that place its runs (sweep, batch)."""
    p.add_argument(
        "--engine", choices=("local", "ray"), default="local",
        help="local: one run after another in this process (default); ray: each run a Ray task "
        "(needs the ray extra)",
    )
    p.add_argument(
        "--address", metavar="ADDR",
        help="ray: the cluster's head node HOST:PORT, or 'auto' (default: RAY_ADDRESS, a Ray "
        "started on this machine, else a new local instance)",
    )
    p.add_argument(
        "--cpus-per-run", type=int, metavar="N",
        help="CPUs each run takes and the threads it uses (ray default: 1; local default: as set)",
    )
    p.add_argument(
        "--gpus-per-run", type=float, metavar="F",
        help="ray: GPUs each run takes (a fraction shares one; default 0)",
    )


def _engine(args: argparse.Namespace):
    from torchfluid.points import EngineOptions

    return EngineOptions(args.engine, args.address, args.cpus_per_run, args.gpus_per_run)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="torchfluid", description=__doc__.splitlines()[0], parents=[_common_options(True)]
    )
    parser.add_argument("--version", action="version", version=f"torchfluid {__version__}")
    common = [_common_options(False)]
    sub = parser.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")

    def add(name: str, help: str) -> argparse.ArgumentParser:
        return sub.add_parser(name, help=help, parents=common)

    p = add("config", help="print the fully resolved config")
    _add_config_args(p)

    p = add("synth", help="write a synthetic scene's video and ground truth")
    _add_config_args(p, video=False)
    p.add_argument("--out", required=True, help="output directory")

    p = add("reconstruct", help="reconstruct the fluid volume from the input")
    _add_config_args(p)
    _add_memory_arg(p)
    _add_threads_arg(p)
    p.add_argument("--out", help="run directory (default runs/<name>/<timestamp>/)")
    p.add_argument(
        "--resume",
        metavar="RUN_DIR",
        help="continue RUN_DIR from its newest checkpoint, in place (CONFIG and --set must give "
        "RUN_DIR/config.yaml)",
    )

    p = add("heights", help="run the height-field stage alone")
    _add_config_args(p)
    _add_memory_arg(p)
    _add_threads_arg(p)
    p.add_argument("--out", help="run directory (default runs/<name>/<timestamp>/)")

    p = add("train", help="train the learned height-field stage")
    p.add_argument("config", help="training YAML config (see configs/train/)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override config 'device'")
    p.add_argument(
        "--set", dest="overrides", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
        help="override a training config value, e.g. --set optim.steps=100",
    )
    p.add_argument("--out", help="run directory (default runs/<name>/<timestamp>/)")
    p.add_argument(
        "--resume", metavar="RUN_DIR",
        help="continue RUN_DIR from its newest checkpoint, in place (CONFIG and --set must give "
        "RUN_DIR/config.yaml)",
    )

    p = add("validate", help="physics validations against references")
    p.add_argument("name", help="validation name, or 'list'")
    p.add_argument("--json", help="write the result to this JSON file")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--quick", action="store_true", help="the small size the tests run")

    p = add("bench", help="throughput benchmarks")
    p.add_argument("name", help="benchmark name, or 'list'")
    p.add_argument("--json", help="write the result to this JSON file")
    p.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    p.add_argument("--quick", action="store_true", help="small sizes (a smoke run)")

    p = add("sweep", help="speed against accuracy over a grid of settings")
    p.add_argument("config", help="YAML config file every point starts from")
    p.add_argument(
        "--grid", action="append", required=True, metavar="KEY=V1,V2,...",
        help="a config key and its values; repeat for a product grid",
    )
    p.add_argument("--out", required=True, help="sweep directory (tables, chart, points/)")
    p.add_argument(
        "--set", dest="overrides", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
        help="override a config value at every point (repeatable, several per --set)",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override config 'device'")
    p.add_argument("--resume", action="store_true", help="continue the sweep in --out")
    _add_engine_args(p)

    p = add("batch", help="one reconstruction per video and a summary table of all of them")
    p.add_argument("config", help="YAML config file every run starts from")
    p.add_argument(
        "--videos", action="extend", nargs="+", required=True, metavar="GLOB|PATH",
        help="video files or image folders, or glob patterns of them (quoted: 'clips/*.mp4')",
    )
    p.add_argument("--out", required=True, help="batch directory (tables, runs/)")
    p.add_argument(
        "--set", dest="overrides", action="extend", nargs="+", default=[], metavar="KEY=VALUE",
        help="override a config value in every run (repeatable, several per --set)",
    )
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), help="override config 'device'")
    p.add_argument("--resume", action="store_true", help="continue the batch in --out")
    _add_engine_args(p)
    return parser


def _load(args: argparse.Namespace):
    from torchfluid.config import load_config

    overrides = list(args.overrides)
    if getattr(args, "video", None):
        overrides.append(f"video.path={args.video}")
    if args.device:
        overrides.append(f"device={args.device}")
    if getattr(args, "threads", None) is not None:
        if args.threads < 1:
            raise UserError(f"--threads must be >= 1, got {args.threads}")
        overrides.append(f"threads={args.threads}")
    with _naming_the_other_kind(args.config, "train"):
        return load_config(args.config, overrides)


@contextlib.contextmanager
def _naming_the_other_kind(path: str | None, other: str):
    """Turn an unknown top-level key of ``path`` into "PATH is a ... config" where the file
    loads as the other kind (an experiment's config given to ``train``, or a training config
    given to ``reconstruct`` and the like)."""
    try:
        yield
    except UnknownConfigKey as exc:
        if path is None or "." in exc.key:  # a nested key is a typo, not the other kind
            raise
        from torchfluid.config import load_config
        from torchfluid.train import load_train_config

        try:
            (load_train_config if other == "train" else load_config)(path)
        except UserError:
            raise exc from None
        kind = "a training config" if other == "train" else "an experiment config"
        command = "train" if other == "train" else "reconstruct (and config, synth, heights)"
        raise ConfigError(f"{path} is {kind}: torchfluid {command} reads it") from None


def _run_check(kind: str, args: argparse.Namespace) -> int:
    from torchfluid import checks
    from torchfluid.runtime import check_file_target, resolve_device, write_json

    checks.load_all()
    table = checks.VALIDATIONS if kind == "validate" else checks.BENCHMARKS
    if args.name == "list":
        print("\n".join(sorted(table)))
        return 0
    if args.name not in table:
        names = ", ".join(sorted(table))
        raise UserError(f"unknown {kind} name {args.name!r}; choose one of: {names}")
    if args.json:
        check_file_target(args.json)  # before the work, not after it
    result = table[args.name](args.quick, resolve_device(args.device))
    result = {"name": args.name, **result}
    if args.json:
        write_json(args.json, result)
    import json

    print(json.dumps(result, indent=2, default=str))
    if kind == "validate" and not result.get("passed", False):
        return 1
    return 0


def run(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    for name in ("config", "video", "out", "resume", "json"):
        if getattr(args, name, None) == "":  # an unset shell variable: not "here", not "none"
            raise UserError(f"{'--' if name != 'config' else ''}{name} is empty; give a path")
    # imports torch (seconds): here, inside main's try, a Ctrl-C meanwhile exits 130 in one line
    from torchfluid.runtime import configure_messages

    configure_messages(
        logging.DEBUG if args.verbose else logging.WARNING if args.quiet else logging.INFO
    )
    if args.command == "config":
        from torchfluid.config import dump_yaml

        print(dump_yaml(_load(args)), end="")
        return 0
    if args.command == "synth":
        from torchfluid.scenes import write_scene

        print(write_scene(_load(args), Path(args.out), progress=not args.quiet))
        return 0
    if args.command == "reconstruct":
        from torchfluid.run import RunInterrupted, reconstruct

        if args.resume and args.out and Path(args.out).resolve() != Path(args.resume).resolve():
            raise UserError("--resume continues RUN_DIR in place; drop --out or give the same dir")
        try:
            run_dir = reconstruct(
                _load(args), args.resume or args.out, progress=not args.quiet,
                resume=bool(args.resume), max_memory=_max_memory(args),
            )
        except RunInterrupted as exc:
            print(f"torchfluid: {exc}; continue with --resume {exc.run_dir}", file=sys.stderr)
            return exc.exit_code
        print(run_dir)
        return 0
    if args.command == "heights":
        from torchfluid.run import run_heights

        print(run_heights(_load(args), args.out, progress=not args.quiet,
                          max_memory=_max_memory(args)))
        return 0
    if args.command == "train":
        from torchfluid.run import RunInterrupted
        from torchfluid.train import load_train_config, train

        if args.resume and args.out and Path(args.out).resolve() != Path(args.resume).resolve():
            raise UserError("--resume continues RUN_DIR in place; drop --out or give the same dir")
        overrides = list(args.overrides)
        if args.device:
            overrides.append(f"device={args.device}")
        try:
            with _naming_the_other_kind(args.config, "reconstruct"):
                cfg = load_train_config(args.config, overrides)
            run_dir = train(cfg, args.resume or args.out,
                            resume=bool(args.resume), progress=not args.quiet)
        except RunInterrupted as exc:
            print(f"torchfluid: {exc}; continue with --resume {exc.run_dir}", file=sys.stderr)
            return exc.exit_code
        if run_dir is not None:
            print(run_dir)
        return 0
    if args.command == "sweep":
        from torchfluid.sweep import run_sweep

        engine = _engine(args)
        result = run_sweep(args.config, args.grid, args.out, args.overrides, args.device,
                           resume=args.resume, progress=not args.quiet, engine=engine)
        print(result.out / "sweep.csv")
        return 0
    if args.command == "batch":
        from torchfluid.batch import run_batch

        engine = _engine(args)
        batch = run_batch(args.config, args.videos, args.out, args.overrides, args.device,
                          resume=args.resume, progress=not args.quiet, engine=engine)
        print(batch.out / "batch.csv")
        return 0
    if args.command in ("validate", "bench"):
        return _run_check(args.command, args)
    raise AssertionError(args.command)  # pragma: no cover


class Terminated(BaseException):
    """SIGTERM where the command has no handling of its own (before a run's frames): raised so
    that what the command made is cleaned up on the way out."""


def _terminate(signum: int, frame: object) -> None:
    raise Terminated


def main(argv: list[str] | None = None) -> int:
    """The ``torchfluid`` command; returns its exit code.

    A user error (:class:`~torchfluid.errors.UserError`), a file system error (a path under a
    file, a read-only or full disk) and running out of memory end with one line on stderr and
    exit code 2; ``--debug`` shows the traceback instead. Ctrl-C exits 130, SIGTERM 143 (a run's
    frame loop first finishes its frame: docs/errors.md).
    """
    argv = sys.argv[1:] if argv is None else argv
    debug = "--debug" in argv
    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        return run(argv)
    except (UserError, OSError, MemoryError, RuntimeError) as exc:
        bug = isinstance(exc, RuntimeError) and not isinstance(exc, UserError)
        if debug or (bug and not out_of_memory(exc)):
            raise
        print(f"torchfluid: error: {error_line(exc)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("torchfluid: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print("torchfluid: terminated", file=sys.stderr)
        return 128 + signal.SIGTERM
    finally:
        if main_thread:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
