"""The `bimlabel` command line (see CONTRACT.md). Heavy modules are imported inside each command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK, EXIT_PARTIAL, EXIT_BAD_INPUT = 0, 1, 2
EXIT_INTERNAL = 3
"""An unexpected error (a bug): one line on stderr, the traceback in a log file (flows.run_log)."""
EXIT_INTERRUPTED = 130


def build_parser() -> argparse.ArgumentParser:
    from bimlabel_core.config.site import RENDER_BACKENDS, RenderSettings, SplitSettings
    from flows.task_runners import DASK_WORKERS, RUNNERS

    parser = argparse.ArgumentParser(
        prog="bimlabel",
        description="Label construction-site photos from a 4D BIM model and SfM camera poses.",
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    label = commands.add_parser("label", help="run the labelling flow for a site file")
    label.add_argument("site", type=Path, help="site file (TOML)")
    label.add_argument("--out", type=Path, default=Path("out"), help="output root (default: ./out)")
    label.add_argument("--date", action="append", default=[], metavar="YYYY-MM-DD",
                       help="only this observation date (repeatable)")
    label.add_argument("--backend", default=None, metavar="NAME",
                       help=f"renderer: {', '.join(RENDER_BACKENDS)}; overrides the site file's [render] backend "
                            f"(default {RenderSettings.backend})")
    label.add_argument("--seed", type=int, default=None,
                       help=f"seed of the split (default: the site file's, {SplitSettings.seed})")
    label.add_argument("--batch-size", type=int, default=None,
                       help=f"photos per render task (default: the site file's, {RenderSettings.batch_size})")
    label.add_argument("--quiet", action="store_true", help="only warnings and the final summary")
    label.add_argument("--no-wait", action="store_true",
                       help="when another run is writing the same OUT/<name>, exit 2 at once instead of waiting")
    label.add_argument("--dry-run", action="store_true",
                       help="check the site file, model, reconstructions and photos; render nothing")
    label.add_argument("--runner", choices=RUNNERS, default="threads",
                       help="where photo batches run: threads in this process (default) or a Dask cluster")
    label.add_argument("--dask-address", default=None, metavar="tcp://HOST:PORT",
                       help="scheduler of a running Dask cluster (--runner dask; default: a temporary local one)")
    label.add_argument("--dask-workers", type=int, default=None, metavar="N",
                       help=f"worker processes of the temporary local Dask cluster (default {DASK_WORKERS})")

    validate = commands.add_parser("validate", help="compare auto labels with manual COCO labels")
    validate.add_argument("auto", type=Path, help="COCO json of the automatic labels")
    validate.add_argument("manual", type=Path, help="COCO json of the manual labels")
    validate.add_argument("--json", action="store_true", help="print one JSON object")

    inspect = commands.add_parser("inspect", help="summarise an IFC model (several files federate)")
    inspect.add_argument("ifc", type=Path, nargs="+", help=".ifc or .ifczip files of one model")
    inspect.add_argument("--json", action="store_true", help="print one JSON object")
    inspect.add_argument("--cache", type=Path, default=None, help="cache folder for the triangulated model")
    inspect.add_argument("--prefer", action="append", default=[], metavar="FILE",
                         help="file that wins for a GlobalId two files model differently (repeatable)")

    server = commands.add_parser("server", help="a local Prefect server in the background that runs reuse")
    server.add_argument("action", choices=["start", "stop", "status"])
    server.add_argument("--port", type=int, default=4200,
                        help="port on 127.0.0.1 (default 4200; start refuses a busy one)")
    server.add_argument("--auth", action="store_true",
                        help="start: ask every API request for basic auth, user:password from the environment "
                             "variable PREFECT_SERVER_API_AUTH_STRING")

    demo = commands.add_parser("demo", help="make the sample site, run SfM, label, validate")
    demo.add_argument("--out", type=Path, default=Path("out"), help="output root (default: ./out)")
    demo.add_argument("--realistic", action="store_true",
                      help="photograph the site as built instead: elements a few cm off, a wall at part height, "
                           "missing elements, a crane, vehicles, workers, a fence and trees the model does not "
                           "hold, a real camera's blur, exposure and noise (OUT/demo_realistic)")
    return parser


def main(argv: list[str] | None = None) -> int:
    """The command line; argv None: this process is the `bimlabel` program (sys.argv)."""
    args = build_parser().parse_args(argv)
    handler = {"inspect": _inspect, "label": _label, "validate": _validate, "demo": _demo,
               "server": _server}[args.command]
    process = None
    if argv is None and args.command in ("label", "demo"):  # this process is the command's
        from flows import label_process as process

        process.prepare_label_process()
    from flows.run_log import RunLog, one_line

    args.run_log = RunLog(args.command)
    try:
        code = handler(args)
    except (ValueError, OSError) as exc:  # bad input, or a file or folder that cannot be read or written
        message = _os_error_line(exc) if isinstance(exc, OSError) else one_line(exc)
        print(f"bimlabel {args.command}: error: {message}{args.run_log.hint()}", file=sys.stderr)
        code = EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"bimlabel {args.command}: interrupted", file=sys.stderr)
        code = EXIT_INTERRUPTED
    except Exception as exc:  # a bug: one line here, the traceback in the log file
        path = args.run_log.write_traceback(exc)
        print(f"bimlabel {args.command}: internal error: {type(exc).__name__}: {one_line(exc)} "
              f"(traceback in {path})", file=sys.stderr)
        code = EXIT_INTERNAL
    if process is not None:
        process.record_exit_code(code)
    return code


def _os_error_line(exc: OSError) -> str:
    """'PATH: reason' for an OSError with a file name, its one line otherwise."""
    from flows.run_log import one_line

    if exc.filename is not None and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    return one_line(exc)


def _inspect(args: argparse.Namespace) -> int:
    from bimlabel_core.bim.ifc_model import IngestSettings
    from bimlabel_core.bim.model_cache import load_model
    from bimlabel_core.bim.model_summary import format_summary, summarise_model

    _quiet_ifcopenshell()
    settings = IngestSettings(duplicate_priority=tuple(args.prefer))
    model = load_model([str(p) for p in args.ifc], settings, args.cache)
    summary = summarise_model(model)
    print(json.dumps(summary, indent=2, sort_keys=True) if args.json else format_summary(summary))
    return EXIT_OK


def _label(args: argparse.Namespace) -> int:
    from flows.runtime import check_site_inputs, start_prefect
    from flows.task_runners import DASK_WORKERS, check_dask_scheduler, check_runner_options, check_workers_reach_api

    prefect_ready = None if args.dry_run else start_prefect(quiet=args.quiet)  # starts while inputs are checked
    site = check_site_inputs(args.site, args.date or None, args.backend, out=args.out)
    check_runner_options(args.runner, args.dask_address, args.dask_workers)
    worker_hosts = check_dask_scheduler(args.dask_address) if args.dask_address else ()
    if args.dry_run:
        from flows.runtime import dry_run

        print(dry_run(site, args.date or None))
        return EXIT_OK
    prefect_ready(first_run=not (args.out / site.name / "cache").exists())
    args.run_log.divert_run_errors()  # failed task and flow runs: their tracebacks to the log file
    if worker_hosts:
        check_workers_reach_api(args.dask_address, worker_hosts)
    from flows.label_site import label_site

    report = label_site(str(site.path), out=str(args.out.absolute()), dates=args.date or None,
                        backend=args.backend, seed=args.seed, batch_size=args.batch_size, runner=args.runner,
                        dask_address=args.dask_address, dask_workers=args.dask_workers or DASK_WORKERS,
                        wait_for_lock=not args.no_wait, preflight=False)
    return _print_report(report, args.out / site.name)


def _print_report(report: dict, site_out: Path) -> int:
    failed = [(obs["date"], name, reason) for obs in report["observations"] for name, reason in obs["failed"]]
    photos = sum(obs["labelled_photos"] for obs in report["observations"])
    labels = sum(obs["labels"] for obs in report["observations"])
    print(f"{report['site']}: {photos} photos labelled, {labels} labels, {len(failed)} failed -> {site_out}")
    for obs in report["observations"]:
        if obs.get("unscheduled_elements"):
            print(f"  {obs['date']}: {obs['unscheduled_elements']} elements are not in the schedule "
                  "(they occlude, they are not labelled)")
    for date, name, reason in failed:
        print(f"  failed {date} {name}: {reason}")
    return EXIT_PARTIAL if failed else EXIT_OK


def _validate(args: argparse.Namespace) -> int:
    from bimlabel_core.validation.report import run_validate

    text, code = run_validate(args.auto, args.manual, args.json)
    print(text)
    return code


def _demo(args: argparse.Namespace) -> int:
    from flows.runtime import configure_prefect

    configure_prefect(quiet=True)
    args.run_log.divert_run_errors()
    from flows.demo import run_demo

    report, summary = run_demo(args.out, realistic=args.realistic)
    code = _print_report(report, args.out / report["site"])
    print(f"validation against the true poses: {summary['count']} labels, p_o mean {summary['p_o_mean']:.4f} "
          f"(min {summary['p_o_min']:.4f}), IoU mean {summary['iou_mean']:.4f}, precision mean "
          + ("-" if summary["precision_mean"] is None else f"{summary['precision_mean']:.4f}"))
    print(f"written: {args.out / report['site'] / 'report' / 'validation.json'}")
    return code


def _server(args: argparse.Namespace) -> int:
    from flows import server

    if args.action == "start":
        url = server.start(args.port, auth=args.auth)
        print(f"Prefect server at {url}{' with basic auth' if args.auth else ''} (bimlabel label runs use it; "
              "`bimlabel server stop` ends it)")
    elif args.action == "stop":
        print({"stopped": "stopped", "not running": "no server was running",
               "stale": "no server was running: the recorded process had exited or its pid now names another "
                        "process, so nothing was signalled; its state file is removed"}[server.stop()])
    else:
        print("\n".join(server.status_lines(args.port)))
    return EXIT_OK


def _quiet_ifcopenshell() -> None:
    """ifcopenshell logs every unsupported-entity note at WARNING; keep them out of the CLI's output."""
    import logging

    logging.getLogger("ifcopenshell").setLevel(logging.ERROR)


if __name__ == "__main__":
    sys.exit(main())
