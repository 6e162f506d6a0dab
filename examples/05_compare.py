"""05 - pinv against hqp (and PlaCo) on identical MuJoCo closed-loop episodes.

The same scenario (seeded target motion, oracle perception with noise and dropouts) is
run once per method on the MuJoCo testbed, physics and control at 1 kHz; the summary has
RCM error, centring, smoothness, limit violations and tick times per method. Needs
`MUJOCO_GL=egl` (or another GL) only for rendering, which this example does not do.

    python examples/05_compare.py [--scenario target_reaching] [--duration 2] [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile

from rcmctl import Problem
from rcmctl.sim.compare import CompareSettings, run_compare, summary_table


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--problem", default="panda")
    ap.add_argument("--scenario", default="target_reaching")
    ap.add_argument("--methods", default="pinv,hqp", help="any of pinv, hqp, placo")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds")
    ap.add_argument("--out", default=None, help="output folder (default: a temporary one)")
    args = ap.parse_args()

    settings = CompareSettings(
        scenarios=(args.scenario,),
        methods=tuple(args.methods.split(",")),
        duration=args.duration,
    )
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_compare(Problem.load(args.problem), settings, args.out or tmp)
    print(summary_table(summary), end="")
    for method, row in summary["results"][args.scenario].items():
        if row["stopped_ticks"] or not row["rcm_max_mm"] < 1.0:
            raise SystemExit(
                f"{method}: RCM max {row['rcm_max_mm']} mm, {row['stopped_ticks']} stops"
            )


if __name__ == "__main__":
    main()
