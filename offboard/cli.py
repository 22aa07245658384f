"""``offboard`` command line: evaluate, bench (more subcommands follow the MAVLink app).

Exit codes: 0 success, 2 bad input (a message names the file, key or option), 1 other
failures.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from offboard.config import ConfigError
from offboard.control.cascade import CONTROLLERS


def _seeds(text: str) -> list[int]:
    """``3`` -> seeds 0, 1, 2; ``4,7`` -> seeds 4 and 7."""
    try:
        if "," in text:
            return [int(s) for s in text.split(",") if s]
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--seeds takes a count or a comma list, got {text!r}") from None
    if not 1 <= n <= 1000:
        raise argparse.ArgumentTypeError(f"--seeds {n} is out of range (1 .. 1000)")
    return list(range(n))


def _controllers(text: str) -> list[str]:
    names = [c.strip() for c in text.split(",") if c.strip()]
    bad = [c for c in names if c not in CONTROLLERS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"--controllers: unknown {', '.join(bad) or '(empty)'} (allowed: "
            f"{', '.join(CONTROLLERS)})")
    return names


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="offboard", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    ev = sub.add_parser("evaluate", help="reproduce Table I / Figs. 4-7 in closed-loop simulation")
    ev.add_argument("--profile", default="mission_profiles/aggressive_circle.toml")
    ev.add_argument("--seeds", type=_seeds, default=[0, 1, 2],
                    help="number of seeds (0..N-1) or a comma list (default 3)")
    ev.add_argument("--controllers", type=_controllers, default=list(CONTROLLERS),
                    help=f"comma list of {', '.join(CONTROLLERS)}")
    ev.add_argument("--json", metavar="OUT", help="write the summary JSON here")
    ev.add_argument("--plots", metavar="DIR", help="write the figures (PNG) here (first seed)")

    be = sub.add_parser("bench", help="benchmark the per-tick paths (JSON out)")
    be.add_argument("--json", metavar="OUT", help="write the results JSON here")
    be.add_argument("--repeat", type=int, default=2000, help="samples per micro-benchmark")
    be.add_argument("--sim-seconds", type=float, default=5.0,
                    help="simulated seconds for the real-time-factor measurement")
    return parser


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from offboard.evaluate import evaluate, format_table, write_json
    from offboard.plots import write_plots

    first_seed = args.seeds[0]
    traces = {}

    def keep(run) -> None:
        if run.seed == first_seed:
            traces[run.controller] = run.trace

    summary, _ = evaluate(args.profile, args.seeds, args.controllers, on_run=keep)
    print(format_table(summary))
    if args.json:
        write_json(summary, args.json)
        print(f"\nwrote {args.json}")
    if args.plots:
        paths = write_plots(traces, args.plots, f"({summary['profile']}, seed {first_seed})")
        print(f"wrote {len(paths)} figures to {args.plots}")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from offboard.bench import format_bench, run_bench
    from offboard.evaluate import write_json

    if args.repeat < 10:
        print("offboard bench: --repeat must be >= 10", file=sys.stderr)
        return 2
    result = run_bench(repeat=args.repeat, sim_seconds=args.sim_seconds)
    print(format_bench(result))
    if args.json:
        write_json(result, args.json)
        print(f"wrote {args.json}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "evaluate":
            return _cmd_evaluate(args)
        if args.command == "bench":
            return _cmd_bench(args)
    except ConfigError as exc:
        print(f"offboard {args.command}: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"offboard {args.command}: interrupted", file=sys.stderr)
        return 130
    return 1


if __name__ == "__main__":
    sys.exit(main())
