"""The `bimlabel` command line (see CONTRACT.md). Heavy modules are imported inside each command."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

EXIT_OK, EXIT_PARTIAL, EXIT_BAD_INPUT = 0, 1, 2


def build_parser() -> argparse.ArgumentParser:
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
    label.add_argument("--backend", default="numba", help="renderer: numba (default), opengl, reference")
    label.add_argument("--seed", type=int, default=0, help="seed of the train/val/test split")
    label.add_argument("--quiet", action="store_true", help="no progress output")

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

    demo = commands.add_parser("demo", help="make the sample site, run SfM, label, validate")
    demo.add_argument("--out", type=Path, default=Path("out"), help="output root (default: ./out)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handler = {"inspect": _inspect, "label": _label, "validate": _validate, "demo": _demo}[args.command]
    try:
        return handler(args)
    except ValueError as exc:
        print(f"bimlabel {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _inspect(args: argparse.Namespace) -> int:
    from bimlabel_core.cache import load_model
    from bimlabel_core.ifc_model import IngestSettings
    from bimlabel_core.model_summary import format_summary, summarise_model

    _quiet_ifcopenshell()
    settings = IngestSettings(duplicate_priority=tuple(args.prefer))
    model = load_model([str(p) for p in args.ifc], settings, args.cache)
    summary = summarise_model(model)
    print(json.dumps(summary, indent=2, sort_keys=True) if args.json else format_summary(summary))
    return EXIT_OK


def _label(args: argparse.Namespace) -> int:
    raise ValueError("the labelling flow is not available in this version")


def _validate(args: argparse.Namespace) -> int:
    raise ValueError("validation is not available in this version")


def _demo(args: argparse.Namespace) -> int:
    raise ValueError("the demo is not available in this version")


def _quiet_ifcopenshell() -> None:
    """ifcopenshell logs every unsupported-entity note at WARNING; keep them out of the CLI's output."""
    import logging

    logging.getLogger("ifcopenshell").setLevel(logging.ERROR)


if __name__ == "__main__":
    sys.exit(main())
