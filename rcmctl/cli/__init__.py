"""`rcmctl` command-line entry point.

Exit codes: 0 success, 2 bad input (the message names the bad value), 3 a well-formed
problem with no feasible result, 130 interrupted (Ctrl-C; what was completed is kept),
1 an internal error (a defect: one line, the traceback with RCMCTL_DEBUG=1).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from rcmctl.errors import InfeasibleProblem, RcmctlError

EXIT_OK, EXIT_INTERNAL, EXIT_BAD_INPUT, EXIT_INFEASIBLE, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


# command -> (module in rcmctl.cli, help, description); a module has add_arguments(p) and
# run(args), and imports its heavy dependencies inside run, so `rcmctl --help` stays fast
COMMANDS = {
    "info": ("info", "kinematic summary of a problem at q0", None),
    "solve-init": (
        "solve_init",
        "redundancy-aware initial configuration (what `make demo` runs)",
        "Maximise the rotation score over the self-motion of the scope pose at q0.",
    ),
    "perceive": (
        "perceive",
        "run the SurgLAT perception adapter on a video and write (x, y, D) targets",
        "Stream a video through the SurgLAT tracker (and depth branch) and "
        "write one target per frame as JSON lines.",
    ),
    "bench": ("bench", "benchmarks printing median and worst times", None),
    "compare": (
        "compare",
        "pinv vs hqp vs PlaCo on identical MuJoCo closed-loop scenarios",
        "Writes summary.json, summary.md, PNG plots and the episode logs to --out.",
    ),
    "track": (
        "track",
        "one MuJoCo closed-loop run recorded as a laparoscope video",
        "Renders the laparoscope view with the target and the image centre drawn.",
    ),
    "sim-dataset": (
        "sim_dataset",
        "render closed-loop episodes as SurgLAT training data (SurgAtt layout)",
        "Randomised scenes and scenarios, one video per seed, labels at the working tip.",
    ),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rcmctl", description="Laparoscope control under the trocar's RCM constraint."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module, help_text, description) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=description or help_text)
        mod = importlib.import_module(f"rcmctl.cli.{module}")
        mod.add_arguments(p)
        p.set_defaults(func=mod.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)  # a bad flag value: argparse's message and exit 2
    try:
        return args.func(args)
    except InfeasibleProblem as exc:
        print(f"rcmctl: infeasible: {exc}", file=sys.stderr)
        return EXIT_INFEASIBLE
    except RcmctlError as exc:
        print(f"rcmctl: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("rcmctl: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # output piped into `head` and the like: not an error
        sys.stderr.close()
        return EXIT_OK
    except OSError as exc:  # a file the library opened: disk full, permissions
        where = f" {exc.filename!r}" if exc.filename else ""
        print(f"rcmctl: error: cannot access{where}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except Exception as exc:
        # a defect, not a user error: one line, and the traceback on request
        if os.environ.get("RCMCTL_DEBUG"):
            raise
        print(
            f"rcmctl: internal error ({type(exc).__name__}: {exc}); please report it, "
            "with RCMCTL_DEBUG=1 set for the traceback",
            file=sys.stderr,
        )
        return EXIT_INTERNAL


if __name__ == "__main__":
    sys.exit(main())
