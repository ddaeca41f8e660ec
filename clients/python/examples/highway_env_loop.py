#!/usr/bin/env python3
"""highway-env drives lanet: every 0.1 s step of a highway-env episode becomes one scene on one
`Predict` stream, and every forecast is scored against what the simulator then did.

    ./target/release/lanet serve &                     # the shipped model, gRPC on :50051
    pip install './clients/python[highway]'
    python clients/python/examples/highway_env_loop.py --steps 300 --seed 1

It prints minADE6 / minFDE6 / miss rate of the forecasts (K = 6) and minFDE of the most probable
mode, beside a constant-velocity extrapolation, over the vehicles that drove on for the 6 s after
each forecast. ``--json-out FILE`` writes the same numbers for scripts.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)

import lanet_client
from lanet_client.adapters import highway_env as adapter


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--addr", default="127.0.0.1:50051", help="lanet serve's gRPC address")
    parser.add_argument("--env", default="highway-v0", help="highway-env environment id")
    parser.add_argument("--steps", type=int, default=300, help="forecasts to make (0.1 s each)")
    parser.add_argument("--seed", type=int, default=1, help="seed of the first episode")
    parser.add_argument("--vehicles", type=int, default=20, help="vehicles_count of the road")
    parser.add_argument("--lanes", type=int, default=4, help="lanes_count of the road")
    parser.add_argument(
        "--speed-scale",
        type=float,
        default=1.0,
        help="multiply every vehicle's speed by this (0.5: urban speeds, 10-15 m/s)",
    )
    parser.add_argument("--json-out", metavar="FILE", help="also write the scores to this file")
    args = parser.parse_args()

    env = gym.make(
        args.env,
        config=adapter.config(
            lanes_count=args.lanes, vehicles_count=args.vehicles, duration=10_000
        ),
    )
    started = time.monotonic()
    with lanet_client.Client(args.addr, timeout=30) as client:
        info = client.model_info()
        print(
            f"{args.addr}: {info.model_id} (K = {info.num_modes}); {args.env}, seed {args.seed},"
            f" {args.vehicles} vehicles on {args.lanes} lanes, speeds x{args.speed_scale}"
        )

        def progress(i: int, forecast: lanet_client.Forecast) -> None:
            if i % 50 == 0:
                t = forecast.timings
                print(
                    f"  step {i:5d}: {len(forecast)} vehicles, server {t.total_seconds * 1e3:.0f} ms"
                    f" (map cache {'hit' if t.map_cache_hit else 'miss'})",
                    file=sys.stderr,
                )

        def slow(env: gym.Env) -> None:
            adapter.scale_speeds(env, args.speed_scale)

        with client.stream() as session:
            scores, _ = adapter.run_episode(
                env,
                session,
                steps=args.steps,
                seed=args.seed,
                on_reset=slow if args.speed_scale != 1.0 else None,
                on_step=progress,
            )
    wall = time.monotonic() - started
    s = scores
    print(f"{s.count} forecasts scored (vehicles with 6 s of future), {wall:.0f} s wall")
    print(f"  lanet              minADE6 {s.min_ade6:6.2f} m  minFDE6 {s.min_fde6:6.2f} m"
          f"  MR6 {s.miss_rate6:5.3f}  minFDE1 {s.min_fde1:6.2f} m")
    print(f"  constant velocity   ADE    {s.cv_ade:6.2f} m   FDE    {s.cv_fde:6.2f} m"
          f"  MR  {s.cv_miss_rate:5.3f}")
    if args.json_out:
        with open(args.json_out, "w") as out:
            json.dump({"model_id": info.model_id, "args": vars(args), "wall_s": wall, **s.as_dict()},
                      out, indent=2)
    return 0 if s.count else 1


if __name__ == "__main__":
    sys.exit(main())
