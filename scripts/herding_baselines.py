"""Measure the herding baselines: stay, uniformly random, and the NAM-only hand policy (1,000 trials each).

    python scripts/herding_baselines.py [--trials 1000] [--option KEY=VALUE ...] [--replay FILE.gif]

Trial t uses world seed 10_000 + t, and the policies' coin flips come from one RNG seeded 0.
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

from launch.tools.replay import recording, render
from world_server.domains import herding_policies as policies


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--trials", type=int, default=1000)
    parser.add_argument(
        "--option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="HerdingWorld option, e.g. --option sheep_model=\"'flee'\"",
    )
    parser.add_argument(
        "--replay", default=None, metavar="FILE", help="also render the hand policy's first trial (GIF, or PNG strip)"
    )
    args = parser.parse_args()
    options = {k: ast.literal_eval(v) for k, v in (o.split("=", 1) for o in args.option)}
    for name in ("stay_policy", "random_policy", "nam_policy"):
        frames: list[str] = []
        counts = policies.measure(getattr(policies, name), args.trials, frames=frames, **options)
        if args.replay and name == "nam_policy":
            render(recording("herding", 10_000, 0, frames, "hand-written NAM policy"), Path(args.replay))
        print(f"{name:14s} success {counts['success'] / args.trials:.3f}  {dict(counts)}")


if __name__ == "__main__":
    main()
